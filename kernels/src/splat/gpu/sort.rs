//! The bitonic sort of the intersection keys by (tile, depth bits, id).

use cubecl::prelude::*;

use super::*;

/// One compare-exchange stage of a bitonic sort on (tile, depth bits, id), ascending.
#[cube(launch)]
pub fn bitonic_step(
    key_tile: &mut Array<u32>,
    key_depth: &mut Array<u32>,
    key_gid: &mut Array<u32>,
    j: u32,
    k: u32,
    n: u32,
) {
    let i = linear_id() as u32;
    if i < n {
        let l = i ^ j;
        if l > i {
            let ti = key_tile[i as usize];
            let tl = key_tile[l as usize];
            let di = key_depth[i as usize];
            let dl = key_depth[l as usize];
            let gi = key_gid[i as usize];
            let gl = key_gid[l as usize];
            let greater = ti > tl || (ti == tl && (di > dl || (di == dl && gi > gl)));
            let ascending = (i & k) == 0;
            if greater == ascending {
                key_tile[i as usize] = tl;
                key_tile[l as usize] = ti;
                key_depth[i as usize] = dl;
                key_depth[l as usize] = di;
                key_gid[i as usize] = gl;
                key_gid[l as usize] = gi;
            }
        }
    }
}
