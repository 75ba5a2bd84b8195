//! Inclusive prefix sum of the tile counts (Hillis–Steele steps).

use cubecl::prelude::*;

use super::*;

/// One Hillis–Steele step of an inclusive prefix sum: `out[i] = inp[i] + inp[i - offset]`.
#[cube(launch)]
pub fn scan_step(inp: &Array<u32>, out: &mut Array<u32>, offset: u32, n: u32) {
    let i = linear_id();
    if i < n as usize {
        let mut v = inp[i];
        if i >= offset as usize {
            v += inp[i - offset as usize];
        }
        out[i] = v;
    }
}
