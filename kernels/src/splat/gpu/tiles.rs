//! Tile binning: each Gaussian's (tile, depth, id) keys at its scan offset, and each tile's
//! range in the sorted keys.

use cubecl::prelude::*;

use super::*;

#[cube]
pub(crate) fn clamp_i(v: i32, hi: i32) -> i32 {
    let mut r = v;
    if r < 0 {
        r = 0;
    }
    if r > hi {
        r = hi;
    }
    r
}

/// One thread per (pose, Gaussian) item: writes its (tile, depth bits, id) keys at its scan
/// offset, the tile numbered across the batch (`pose · ntiles + tile`), so that one sort
/// orders every view's splats and each view keeps its own tiles.
#[cube(launch)]
#[allow(clippy::too_many_arguments)]
pub fn emit_intersections(
    proj: &Array<f32>,
    rect: &Array<u32>,
    offsets: &Array<u32>,
    key_tile: &mut Array<u32>,
    key_depth: &mut Array<u32>,
    key_gid: &mut Array<u32>,
    n: u32,
    per_pose: u32,
    ntiles: u32,
    tiles_x: u32,
) {
    let i = linear_id();
    if i < n as usize {
        let first = (i as u32 / per_pose) * ntiles;
        let x0 = rect[i * 4];
        let y0 = rect[i * 4 + 1];
        let x1 = rect[i * 4 + 2];
        let y1 = rect[i * 4 + 3];
        let count = (x1 - x0) * (y1 - y0);
        let mut at = offsets[i] - count;
        let depth_bits = u32::reinterpret(proj[i * PROJ + 9]);
        for ty in y0..y1 {
            for tx in x0..x1 {
                key_tile[at as usize] = first + ty * tiles_x + tx;
                key_depth[at as usize] = depth_bits;
                key_gid[at as usize] = i as u32;
                at += 1;
            }
        }
    }
}

/// Marks where each tile's run of sorted keys starts and ends.
#[cube(launch)]
pub fn tile_ranges(key_tile: &Array<u32>, ranges: &mut Array<u32>, m: u32) {
    let i = linear_id() as u32;
    if i < m {
        let t = key_tile[i as usize];
        if i == 0 {
            ranges[(t * 2) as usize] = 0;
        } else if key_tile[(i - 1) as usize] != t {
            ranges[(t * 2) as usize] = i;
        }
        if i == m - 1 {
            ranges[(t * 2 + 1) as usize] = m;
        } else if key_tile[(i + 1) as usize] != t {
            ranges[(t * 2 + 1) as usize] = i + 1;
        }
    }
}
