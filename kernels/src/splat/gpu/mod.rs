//! The 3DGS pipeline in CubeCL (f32): `project_forward` → inclusive scan of tile counts →
//! `emit_intersections` → bitonic sort by (tile, depth, id) → `tile_ranges` → `rasterize`;
//! backward: `rasterize_backward` (native float atomics or a compare-and-swap loop) →
//! `project_backward` (dense, one thread per Gaussian) → `reduce_pose` (tree reduction of the
//! per-Gaussian pose contributions, no global atomic).
//!
//! The camera block `cam` is laid out in [`camera`]: intrinsics, depth range, the pose, the
//! camera centre in the object frame, the projection clamp limits and the background.
//!
//! One kernel (or one family) per module: [`scan`], [`project`] (with [`sh`]), [`tiles`],
//! [`sort`], [`raster`], and the backward in [`bwd`].

use cubecl::prelude::*;

use crate::splat::{ALPHA_MAX, ALPHA_MIN, LOW_PASS, SH_C0, SH_C1, SH_C2, SH_C3, T_MIN, TILE};

pub mod bwd;
pub mod camera;
pub mod project;
pub mod raster;
pub mod scan;
pub mod sh;
pub mod sort;
pub mod tiles;

pub use bwd::project::*;
pub use bwd::rasterize::*;
pub use bwd::reduce::*;
pub use camera::*;
pub use project::*;
pub use raster::*;
pub use scan::*;
pub use sh::*;
pub use sort::*;
pub use tiles::*;

/// Floats per projected splat: x y, conic a b c, colour r g b, opacity, depth, radius.
pub const PROJ: usize = 11;
/// Floats per splat gradient: x y, conic a b c, colour r g b, opacity, depth.
pub const SGRAD: usize = 10;

/// Linear unit index over a 2D grid of 1D cubes (grids are 2D to stay under 65535 per axis).
#[cube]
pub fn linear_id() -> usize {
    (CUBE_POS_Y as usize * CUBE_COUNT_X as usize + CUBE_POS_X as usize) * CUBE_DIM_X as usize
        + UNIT_POS_X as usize
}

/// Launch grid for `n` units in cubes of `block`.
pub fn grid(n: usize, block: u32) -> CubeCount {
    let cubes = n.div_ceil(block as usize).max(1);
    let x = cubes.min(65535);
    let y = cubes.div_ceil(x);
    CubeCount::Static(x as u32, y as u32, 1)
}

#[cube(launch)]
pub fn fill_u32(out: &mut Array<u32>, value: u32, n: u32) {
    let i = linear_id();
    if i < n as usize {
        out[i] = value;
    }
}

#[cube(launch)]
pub fn fill_f32(out: &mut Array<f32>, value: f32, n: u32) {
    let i = linear_id();
    if i < n as usize {
        out[i] = value;
    }
}

/// Copies `src[at]` into `dst[0]` (to read one value without reading a whole buffer).
#[cube(launch)]
pub fn read_at(src: &Array<u32>, dst: &mut Array<u32>, at: u32) {
    if UNIT_POS == 0 {
        dst[0] = src[at as usize];
    }
}
