//! The tree reduction of the per-Gaussian pose contributions (never one global atomic).

use cubecl::prelude::*;

use super::super::*;

/// Sums rows of `[n, 6]` in cubes of 256 rows: `out[cube, c] = Σ inp[row, c]` (shared-memory
/// tree reduction). Applied until one row is left.
#[cube(launch)]
pub fn reduce_pose(inp: &Array<f32>, out: &mut Array<f32>, n: u32) {
    let mut sm = SharedMemory::<f32>::new(256usize * 6usize);
    let row = linear_id();
    let u = UNIT_POS as usize;
    for c in 0..6usize {
        let mut v = 0.0f32;
        if row < n as usize {
            v = inp[row * 6 + c];
        }
        sm[u * 6 + c] = v;
    }
    sync_cube();
    let mut stride = 128u32;
    while stride > 0 {
        if UNIT_POS < stride {
            for c in 0..6usize {
                sm[u * 6 + c] += sm[(u + stride as usize) * 6 + c];
            }
        }
        sync_cube();
        stride /= 2;
    }
    if UNIT_POS == 0 {
        let cube = CUBE_POS_Y as usize * CUBE_COUNT_X as usize + CUBE_POS_X as usize;
        for c in 0..6usize {
            out[cube * 6 + c] = sm[c];
        }
    }
}
