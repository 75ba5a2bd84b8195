//! The 3DGS pipeline in CubeCL (f32): `project_forward` → inclusive scan of tile counts →
//! `emit_intersections` → bitonic sort by (tile, depth, id) → `tile_ranges` → `rasterize`;
//! backward: `rasterize_backward` (native float atomics or a compare-and-swap loop) →
//! `project_backward` (dense, one thread per Gaussian) → `reduce_pose` (tree reduction of the
//! per-Gaussian pose contributions, no global atomic).
//!
//! The camera block `cam` holds, in order: fx fy cx cy width height near far, R (9, row-major),
//! t (3), camera centre in the object frame (3), projection clamp limits (4), background (3).

use cubecl::prelude::*;

use super::{ALPHA_MAX, ALPHA_MIN, LOW_PASS, SH_C0, SH_C1, SH_C2, SH_C3, T_MIN, TILE};

/// Floats per projected splat: x y, conic a b c, colour r g b, opacity, depth, radius.
pub const PROJ: usize = 11;
/// Floats per splat gradient: x y, conic a b c, colour r g b, opacity, depth.
pub const SGRAD: usize = 10;
/// Floats in the camera block.
pub const CAM: usize = 30;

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

/// The 2D projection of one Gaussian and what its backward needs.
#[derive(CubeType, Clone, Copy)]
pub struct ProjState {
    pub ok: bool,
    pub mcx: f32,
    pub mcy: f32,
    pub mcz: f32,
    pub tx: f32,
    pub ty: f32,
    pub clamp_x: bool,
    pub clamp_y: bool,
    // camera-space covariance (symmetric)
    pub c00: f32,
    pub c01: f32,
    pub c02: f32,
    pub c11: f32,
    pub c12: f32,
    pub c22: f32,
    // J entries: [[j00, 0, j02], [0, j11, j12]]
    pub j00: f32,
    pub j02: f32,
    pub j11: f32,
    pub j12: f32,
    // 2D covariance with the low-pass
    pub s00: f32,
    pub s01: f32,
    pub s11: f32,
    // normalised quaternion and scales
    pub qw: f32,
    pub qx: f32,
    pub qy: f32,
    pub qz: f32,
    pub qn: f32,
    pub sx: f32,
    pub sy: f32,
    pub sz: f32,
}

#[cube]
fn rot(q: &ProjState, i: u32, j: u32) -> f32 {
    let (w, x, y, z) = (q.qw, q.qx, q.qy, q.qz);
    let mut r = 1.0 - 2.0 * (x * x + y * y);
    if i == 0 {
        if j == 0 {
            r = 1.0 - 2.0 * (y * y + z * z);
        } else if j == 1 {
            r = 2.0 * (x * y - w * z);
        } else {
            r = 2.0 * (x * z + w * y);
        }
    } else if i == 1 {
        if j == 0 {
            r = 2.0 * (x * y + w * z);
        } else if j == 1 {
            r = 1.0 - 2.0 * (x * x + z * z);
        } else {
            r = 2.0 * (y * z - w * x);
        }
    } else if j == 0 {
        r = 2.0 * (x * z - w * y);
    } else if j == 1 {
        r = 2.0 * (y * z + w * x);
    }
    r
}

/// Camera rotation entry `R[i][j]` from the camera block.
#[cube]
fn cam_r(cam: &Array<f32>, i: u32, j: u32) -> f32 {
    cam[(8 + i * 3 + j) as usize]
}

#[cube]
fn project_state(
    means: &Array<f32>,
    log_scales: &Array<f32>,
    quats: &Array<f32>,
    opac: &Array<f32>,
    cam: &Array<f32>,
    i: usize,
) -> ProjState {
    let mx = means[i * 3];
    let my = means[i * 3 + 1];
    let mz = means[i * 3 + 2];
    let mcx = cam_r(cam, 0, 0) * mx + cam_r(cam, 0, 1) * my + cam_r(cam, 0, 2) * mz + cam[17];
    let mcy = cam_r(cam, 1, 0) * mx + cam_r(cam, 1, 1) * my + cam_r(cam, 1, 2) * mz + cam[18];
    let mcz = cam_r(cam, 2, 0) * mx + cam_r(cam, 2, 1) * my + cam_r(cam, 2, 2) * mz + cam[19];
    let qw0 = quats[i * 4];
    let qx0 = quats[i * 4 + 1];
    let qy0 = quats[i * 4 + 2];
    let qz0 = quats[i * 4 + 3];
    let qn2 = qw0 * qw0 + qx0 * qx0 + qy0 * qy0 + qz0 * qz0;
    let lsx = log_scales[i * 3];
    let lsy = log_scales[i * 3 + 1];
    let lsz = log_scales[i * 3 + 2];
    let o = opac[i];
    let finite = !(mx.is_nan()
        || my.is_nan()
        || mz.is_nan()
        || mx.is_inf()
        || my.is_inf()
        || mz.is_inf()
        || lsx.is_nan()
        || lsy.is_nan()
        || lsz.is_nan()
        || lsx.is_inf()
        || lsy.is_inf()
        || lsz.is_inf()
        || qn2.is_nan()
        || qn2.is_inf()
        || o.is_nan()
        || o.is_inf());
    let qn = qn2.sqrt();
    let mut s = ProjState {
        ok: mcz > cam[6] && mcz < cam[7] && qn2 > 0.0 && finite,
        mcx,
        mcy,
        mcz,
        tx: 0.0,
        ty: 0.0,
        clamp_x: false,
        clamp_y: false,
        c00: 0.0,
        c01: 0.0,
        c02: 0.0,
        c11: 0.0,
        c12: 0.0,
        c22: 0.0,
        j00: 0.0,
        j02: 0.0,
        j11: 0.0,
        j12: 0.0,
        s00: 0.0,
        s01: 0.0,
        s11: 0.0,
        qw: qw0 / qn,
        qx: qx0 / qn,
        qy: qy0 / qn,
        qz: qz0 / qn,
        qn,
        sx: lsx.exp(),
        sy: lsy.exp(),
        sz: lsz.exp(),
    };
    if s.ok {
        // M = Rq S; Σ = M Mᵀ; W = R_cam Rq S; Σc = W Wᵀ.
        let mut w = Array::<f32>::new(9usize);
        for a in 0..3u32 {
            for b in 0..3u32 {
                let mut acc = 0.0f32;
                for c in 0..3u32 {
                    acc += cam_r(cam, a, c) * rot(&s, c, b);
                }
                let mut sc = s.sx;
                if b == 1 {
                    sc = s.sy;
                } else if b == 2 {
                    sc = s.sz;
                }
                w[(a * 3 + b) as usize] = acc * sc;
            }
        }
        s.c00 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
        s.c01 = w[0] * w[3] + w[1] * w[4] + w[2] * w[5];
        s.c02 = w[0] * w[6] + w[1] * w[7] + w[2] * w[8];
        s.c11 = w[3] * w[3] + w[4] * w[4] + w[5] * w[5];
        s.c12 = w[3] * w[6] + w[4] * w[7] + w[5] * w[8];
        s.c22 = w[6] * w[6] + w[7] * w[7] + w[8] * w[8];
        let fx = cam[0];
        let fy = cam[1];
        let xz = mcx / mcz;
        let yz = mcy / mcz;
        let mut cxz = xz;
        if xz < cam[23] {
            cxz = cam[23];
        }
        if xz > cam[24] {
            cxz = cam[24];
        }
        let mut cyz = yz;
        if yz < cam[25] {
            cyz = cam[25];
        }
        if yz > cam[26] {
            cyz = cam[26];
        }
        s.clamp_x = xz < cam[23] || xz > cam[24];
        s.clamp_y = yz < cam[25] || yz > cam[26];
        s.tx = mcz * cxz;
        s.ty = mcz * cyz;
        s.j00 = fx / mcz;
        s.j02 = -fx * s.tx / (mcz * mcz);
        s.j11 = fy / mcz;
        s.j12 = -fy * s.ty / (mcz * mcz);
        // Σ₂ = J Σc Jᵀ
        let a0 = s.j00 * s.c00 + s.j02 * s.c02;
        let a1 = s.j00 * s.c01 + s.j02 * s.c12;
        let a2 = s.j00 * s.c02 + s.j02 * s.c22;
        let b1 = s.j11 * s.c11 + s.j12 * s.c12;
        let b2 = s.j11 * s.c12 + s.j12 * s.c22;
        s.s00 = a0 * s.j00 + a2 * s.j02 + LOW_PASS as f32;
        s.s01 = a1 * s.j11 + a2 * s.j12;
        s.s11 = b1 * s.j11 + b2 * s.j12 + LOW_PASS as f32;
    }
    s
}

/// SH basis function `k` at the unit direction (x, y, z).
#[cube]
fn sh_basis(k: u32, x: f32, y: f32, z: f32) -> f32 {
    let xx = x * x;
    let yy = y * y;
    let zz = z * z;
    let mut b = f32::new(SH_C0 as f32);
    if k == 1 {
        b = -(SH_C1 as f32) * y;
    } else if k == 2 {
        b = SH_C1 as f32 * z;
    } else if k == 3 {
        b = -(SH_C1 as f32) * x;
    } else if k == 4 {
        b = SH_C2[0] as f32 * x * y;
    } else if k == 5 {
        b = SH_C2[1] as f32 * y * z;
    } else if k == 6 {
        b = SH_C2[2] as f32 * (2.0 * zz - xx - yy);
    } else if k == 7 {
        b = SH_C2[3] as f32 * x * z;
    } else if k == 8 {
        b = SH_C2[4] as f32 * (xx - yy);
    } else if k == 9 {
        b = SH_C3[0] as f32 * y * (3.0 * xx - yy);
    } else if k == 10 {
        b = SH_C3[1] as f32 * x * y * z;
    } else if k == 11 {
        b = SH_C3[2] as f32 * y * (4.0 * zz - xx - yy);
    } else if k == 12 {
        b = SH_C3[3] as f32 * z * (2.0 * zz - 3.0 * xx - 3.0 * yy);
    } else if k == 13 {
        b = SH_C3[4] as f32 * x * (4.0 * zz - xx - yy);
    } else if k == 14 {
        b = SH_C3[5] as f32 * z * (xx - yy);
    } else if k == 15 {
        b = SH_C3[6] as f32 * x * (xx - 3.0 * yy);
    }
    b
}

/// Gradient of SH basis function `k` w.r.t. the unit direction, component `a` (0 x, 1 y, 2 z).
#[cube]
fn sh_basis_grad(k: u32, a: u32, x: f32, y: f32, z: f32) -> f32 {
    let xx = x * x;
    let yy = y * y;
    let zz = z * z;
    // (gx, gy, gz) of basis k
    let mut gx = 0.0f32;
    let mut gy = 0.0f32;
    let mut gz = 0.0f32;
    let c1 = SH_C1 as f32;
    if k == 1 {
        gy = -c1;
    } else if k == 2 {
        gz = c1;
    } else if k == 3 {
        gx = -c1;
    } else if k == 4 {
        gx = SH_C2[0] as f32 * y;
        gy = SH_C2[0] as f32 * x;
    } else if k == 5 {
        gy = SH_C2[1] as f32 * z;
        gz = SH_C2[1] as f32 * y;
    } else if k == 6 {
        gx = -2.0 * SH_C2[2] as f32 * x;
        gy = -2.0 * SH_C2[2] as f32 * y;
        gz = 4.0 * SH_C2[2] as f32 * z;
    } else if k == 7 {
        gx = SH_C2[3] as f32 * z;
        gz = SH_C2[3] as f32 * x;
    } else if k == 8 {
        gx = 2.0 * SH_C2[4] as f32 * x;
        gy = -2.0 * SH_C2[4] as f32 * y;
    } else if k == 9 {
        gx = SH_C3[0] as f32 * 6.0 * x * y;
        gy = SH_C3[0] as f32 * (3.0 * xx - 3.0 * yy);
    } else if k == 10 {
        gx = SH_C3[1] as f32 * y * z;
        gy = SH_C3[1] as f32 * x * z;
        gz = SH_C3[1] as f32 * x * y;
    } else if k == 11 {
        gx = -2.0 * SH_C3[2] as f32 * x * y;
        gy = SH_C3[2] as f32 * (4.0 * zz - xx - 3.0 * yy);
        gz = 8.0 * SH_C3[2] as f32 * y * z;
    } else if k == 12 {
        gx = -6.0 * SH_C3[3] as f32 * x * z;
        gy = -6.0 * SH_C3[3] as f32 * y * z;
        gz = SH_C3[3] as f32 * (6.0 * zz - 3.0 * xx - 3.0 * yy);
    } else if k == 13 {
        gx = SH_C3[4] as f32 * (4.0 * zz - 3.0 * xx - yy);
        gy = -2.0 * SH_C3[4] as f32 * x * y;
        gz = 8.0 * SH_C3[4] as f32 * x * z;
    } else if k == 14 {
        gx = 2.0 * SH_C3[5] as f32 * x * z;
        gy = -2.0 * SH_C3[5] as f32 * y * z;
        gz = SH_C3[5] as f32 * (xx - yy);
    } else if k == 15 {
        gx = SH_C3[6] as f32 * (3.0 * xx - 3.0 * yy);
        gy = -6.0 * SH_C3[6] as f32 * x * y;
    }
    let mut r = gx;
    if a == 1 {
        r = gy;
    } else if a == 2 {
        r = gz;
    }
    r
}

/// The SH colour of Gaussian `i` seen from the camera (before the clamp at 0) and its unit
/// view direction `d = μ − c_o` in the object frame.
#[derive(CubeType, Clone, Copy)]
pub struct ShColor {
    pub ux: f32,
    pub uy: f32,
    pub uz: f32,
    /// |d| before normalisation.
    pub dn: f32,
    pub r: f32,
    pub g: f32,
    pub b: f32,
}

#[cube]
fn sh_color(
    means: &Array<f32>,
    sh_r: &Array<f32>,
    sh_g: &Array<f32>,
    sh_b: &Array<f32>,
    cam: &Array<f32>,
    i: usize,
    k: u32,
) -> ShColor {
    let dx = means[i * 3] - cam[20];
    let dy = means[i * 3 + 1] - cam[21];
    let dz = means[i * 3 + 2] - cam[22];
    let dn = (dx * dx + dy * dy + dz * dz).sqrt();
    let mut ux = 0.0f32;
    let mut uy = 0.0f32;
    let mut uz = 1.0f32;
    if dn > 0.0 {
        ux = dx / dn;
        uy = dy / dn;
        uz = dz / dn;
    }
    let mut r = 0.5f32;
    let mut g = 0.5f32;
    let mut b = 0.5f32;
    for kk in 0..k {
        let basis = sh_basis(kk, ux, uy, uz);
        let idx = i * k as usize + kk as usize;
        r += basis * sh_r[idx];
        g += basis * sh_g[idx];
        b += basis * sh_b[idx];
    }
    ShColor {
        ux,
        uy,
        uz,
        dn,
        r,
        g,
        b,
    }
}

/// One thread per Gaussian: projection, culling, SH colour, tile rectangle and tile count.
#[cube(launch)]
#[allow(clippy::too_many_arguments)]
pub fn project_forward(
    means: &Array<f32>,
    log_scales: &Array<f32>,
    quats: &Array<f32>,
    opac: &Array<f32>,
    sh_r: &Array<f32>,
    sh_g: &Array<f32>,
    sh_b: &Array<f32>,
    cam: &Array<f32>,
    proj: &mut Array<f32>,
    rect: &mut Array<u32>,
    counts: &mut Array<u32>,
    n: u32,
    k: u32,
    tiles_x: u32,
    tiles_y: u32,
) {
    let i = linear_id();
    if i < n as usize {
        let s = project_state(means, log_scales, quats, opac, cam, i);
        let det = s.s00 * s.s11 - s.s01 * s.s01;
        let mut count = 0u32;
        for c in 0..PROJ {
            proj[i * PROJ + c] = 0.0;
        }
        for c in 0..4usize {
            rect[i * 4 + c] = 0;
        }
        if s.ok && det > 0.0 {
            let mid = 0.5 * (s.s00 + s.s11);
            let mut disc = mid * mid - det;
            if disc < 0.1 {
                disc = 0.1;
            }
            let lambda = mid + disc.sqrt();
            let radius = (3.0 * lambda.sqrt()).ceil();
            let u = cam[0] * s.mcx / s.mcz + cam[2];
            let v = cam[1] * s.mcy / s.mcz + cam[3];
            let t = TILE as f32;
            let mut x0 = i32::cast_from((u - radius) / t);
            let mut y0 = i32::cast_from((v - radius) / t);
            let mut x1 = i32::cast_from((u + radius + t - 1.0) / t);
            let mut y1 = i32::cast_from((v + radius + t - 1.0) / t);
            let txm = tiles_x as i32;
            let tym = tiles_y as i32;
            x0 = clamp_i(x0, txm);
            y0 = clamp_i(y0, tym);
            x1 = clamp_i(x1, txm);
            y1 = clamp_i(y1, tym);
            if radius > 0.0 && x0 < x1 && y0 < y1 {
                count = ((x1 - x0) * (y1 - y0)) as u32;
                rect[i * 4] = x0 as u32;
                rect[i * 4 + 1] = y0 as u32;
                rect[i * 4 + 2] = x1 as u32;
                rect[i * 4 + 3] = y1 as u32;
                let col = sh_color(means, sh_r, sh_g, sh_b, cam, i, k);
                proj[i * PROJ] = u;
                proj[i * PROJ + 1] = v;
                proj[i * PROJ + 2] = s.s11 / det;
                proj[i * PROJ + 3] = -s.s01 / det;
                proj[i * PROJ + 4] = s.s00 / det;
                proj[i * PROJ + 5] = col.r.max(0.0);
                proj[i * PROJ + 6] = col.g.max(0.0);
                proj[i * PROJ + 7] = col.b.max(0.0);
                proj[i * PROJ + 8] = 1.0 / (1.0 + (-opac[i]).exp());
                proj[i * PROJ + 9] = s.mcz;
                proj[i * PROJ + 10] = radius;
            }
        }
        counts[i] = count;
    }
}

#[cube]
fn clamp_i(v: i32, hi: i32) -> i32 {
    let mut r = v;
    if r < 0 {
        r = 0;
    }
    if r > hi {
        r = hi;
    }
    r
}

/// One thread per Gaussian: writes its (tile, depth bits, id) keys at its scan offset.
#[cube(launch)]
pub fn emit_intersections(
    proj: &Array<f32>,
    rect: &Array<u32>,
    offsets: &Array<u32>,
    key_tile: &mut Array<u32>,
    key_depth: &mut Array<u32>,
    key_gid: &mut Array<u32>,
    n: u32,
    tiles_x: u32,
) {
    let i = linear_id();
    if i < n as usize {
        let x0 = rect[i * 4];
        let y0 = rect[i * 4 + 1];
        let x1 = rect[i * 4 + 2];
        let y1 = rect[i * 4 + 3];
        let count = (x1 - x0) * (y1 - y0);
        let mut at = offsets[i] - count;
        let depth_bits = u32::reinterpret(proj[i * PROJ + 9]);
        for ty in y0..y1 {
            for tx in x0..x1 {
                key_tile[at as usize] = ty * tiles_x + tx;
                key_depth[at as usize] = depth_bits;
                key_gid[at as usize] = i as u32;
                at += 1;
            }
        }
    }
}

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

/// One 16×16 cube per tile, one unit per pixel; splats are staged through shared memory in
/// batches of 256.
#[cube(launch)]
#[allow(clippy::too_many_arguments, clippy::manual_div_ceil)]
pub fn rasterize(
    ranges: &Array<u32>,
    key_gid: &Array<u32>,
    proj: &Array<f32>,
    cam: &Array<f32>,
    out_color: &mut Array<f32>,
    out_alpha: &mut Array<f32>,
    out_depth: &mut Array<f32>,
    out_final_t: &mut Array<f32>,
    out_last: &mut Array<u32>,
    width: u32,
    height: u32,
    tiles_x: u32,
) {
    let px = CUBE_POS_X * TILE + UNIT_POS_X;
    let py = CUBE_POS_Y * TILE + UNIT_POS_Y;
    let inside = px < width && py < height;
    let tile = CUBE_POS_Y * tiles_x + CUBE_POS_X;
    let start = ranges[(tile * 2) as usize];
    let end = ranges[(tile * 2 + 1) as usize];
    let mut stage = SharedMemory::<f32>::new(256usize * 10usize);
    let fx = f32::cast_from(px) + 0.5;
    let fy = f32::cast_from(py) + 0.5;
    let mut tr = 1.0f32;
    let mut r = 0.0f32;
    let mut g = 0.0f32;
    let mut b = 0.0f32;
    let mut d = 0.0f32;
    let mut last = 0u32;
    let mut done = !inside;
    let total = end - start;
    let batches = (total + 255) / 256;
    for batch in 0..batches {
        sync_cube();
        let idx = start + batch * 256 + UNIT_POS;
        if idx < end {
            let gid = key_gid[idx as usize] as usize;
            for c in 0..10usize {
                stage[UNIT_POS as usize * 10 + c] = proj[gid * PROJ + c];
            }
        }
        sync_cube();
        let mut cnt = total - batch * 256;
        if cnt > 256 {
            cnt = 256;
        }
        for jj in 0..cnt {
            if !done {
                let base = jj as usize * 10;
                let dx = fx - stage[base];
                let dy = fy - stage[base + 1];
                let power = -0.5 * (stage[base + 2] * dx * dx + stage[base + 4] * dy * dy)
                    - stage[base + 3] * dx * dy;
                if power <= 0.0 {
                    let mut alpha = stage[base + 8] * power.exp();
                    if alpha > ALPHA_MAX as f32 {
                        alpha = ALPHA_MAX as f32;
                    }
                    if alpha >= ALPHA_MIN as f32 {
                        let next = tr * (1.0 - alpha);
                        if next < T_MIN as f32 {
                            done = true;
                        } else {
                            let w = alpha * tr;
                            r += w * stage[base + 5];
                            g += w * stage[base + 6];
                            b += w * stage[base + 7];
                            d += w * stage[base + 9];
                            tr = next;
                            last = batch * 256 + jj + 1;
                        }
                    }
                }
            }
        }
    }
    if inside {
        let pix = (py * width + px) as usize;
        out_color[pix * 3] = r + tr * cam[27];
        out_color[pix * 3 + 1] = g + tr * cam[28];
        out_color[pix * 3 + 2] = b + tr * cam[29];
        out_alpha[pix] = 1.0 - tr;
        out_depth[pix] = d;
        out_final_t[pix] = tr;
        out_last[pix] = last;
    }
}

/// Float atomic add through native `Atomic<f32>`.
#[cube]
fn add_native(buf: &mut Array<Atomic<f32>>, i: usize, v: f32) {
    buf[i].fetch_add(v);
}

/// Float atomic add through a compare-and-swap loop on the bits (for devices without float
/// atomics).
#[cube]
fn add_cas(buf: &mut Array<Atomic<u32>>, i: usize, v: f32) {
    let mut old = buf[i].load();
    let mut go = true;
    while go {
        let new = u32::reinterpret(f32::reinterpret(old) + v);
        let prev = buf[i].compare_exchange_weak(old, new);
        if prev == old {
            go = false;
        } else {
            old = prev;
        }
    }
}

macro_rules! rasterize_backward_kernel {
    ($name:ident, $elem:ty, $add:ident) => {
        /// One unit per pixel, back to front over the pixel's contributors, accumulating each
        /// splat's screen-space gradient with float atomics.
        #[cube(launch)]
        #[allow(clippy::too_many_arguments)]
        pub fn $name(
            ranges: &Array<u32>,
            key_gid: &Array<u32>,
            proj: &Array<f32>,
            cam: &Array<f32>,
            final_t: &Array<f32>,
            last: &Array<u32>,
            dl_color: &Array<f32>,
            dl_alpha: &Array<f32>,
            dl_depth: &Array<f32>,
            sgrad: &mut Array<Atomic<$elem>>,
            width: u32,
            height: u32,
            tiles_x: u32,
        ) {
            let px = CUBE_POS_X * TILE + UNIT_POS_X;
            let py = CUBE_POS_Y * TILE + UNIT_POS_Y;
            if px < width && py < height {
                let tile = CUBE_POS_Y * tiles_x + CUBE_POS_X;
                let start = ranges[(tile * 2) as usize];
                let pix = (py * width + px) as usize;
                let fx = f32::cast_from(px) + 0.5;
                let fy = f32::cast_from(py) + 0.5;
                let dcr = dl_color[pix * 3];
                let dcg = dl_color[pix * 3 + 1];
                let dcb = dl_color[pix * 3 + 2];
                let da = dl_alpha[pix];
                let dd = dl_depth[pix];
                let mut bcr = cam[27];
                let mut bcg = cam[28];
                let mut bcb = cam[29];
                let mut ba = 0.0f32;
                let mut bd = 0.0f32;
                let mut t_after = final_t[pix];
                let n_last = last[pix];
                for jj in 0..n_last {
                    let idx = start + n_last - 1 - jj;
                    let gid = key_gid[idx as usize] as usize;
                    let base = gid * PROJ;
                    let dx = fx - proj[base];
                    let dy = fy - proj[base + 1];
                    let ca = proj[base + 2];
                    let cb = proj[base + 3];
                    let cc = proj[base + 4];
                    let power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy;
                    if power <= 0.0 {
                        let gauss = power.exp();
                        let op = proj[base + 8];
                        let raw = op * gauss;
                        let mut alpha = raw;
                        if alpha > ALPHA_MAX as f32 {
                            alpha = ALPHA_MAX as f32;
                        }
                        if alpha >= ALPHA_MIN as f32 {
                            let t_here = t_after / (1.0 - alpha);
                            let w = alpha * t_here;
                            let cr = proj[base + 5];
                            let cg = proj[base + 6];
                            let cbl = proj[base + 7];
                            let z = proj[base + 9];
                            let o = gid * SGRAD;
                            $add(sgrad, o + 5, w * dcr);
                            $add(sgrad, o + 6, w * dcg);
                            $add(sgrad, o + 7, w * dcb);
                            $add(sgrad, o + 9, w * dd);
                            let dalpha = t_here
                                * ((cr - bcr) * dcr
                                    + (cg - bcg) * dcg
                                    + (cbl - bcb) * dcb
                                    + (1.0 - ba) * da
                                    + (z - bd) * dd);
                            bcr = alpha * cr + (1.0 - alpha) * bcr;
                            bcg = alpha * cg + (1.0 - alpha) * bcg;
                            bcb = alpha * cbl + (1.0 - alpha) * bcb;
                            ba = alpha + (1.0 - alpha) * ba;
                            bd = alpha * z + (1.0 - alpha) * bd;
                            t_after = t_here;
                            if raw <= ALPHA_MAX as f32 {
                                let dg = dalpha * op * gauss;
                                $add(sgrad, o + 8, dalpha * gauss);
                                $add(sgrad, o, dg * (ca * dx + cb * dy));
                                $add(sgrad, o + 1, dg * (cc * dy + cb * dx));
                                $add(sgrad, o + 2, dg * (-0.5 * dx * dx));
                                $add(sgrad, o + 3, dg * (-dx * dy));
                                $add(sgrad, o + 4, dg * (-0.5 * dy * dy));
                            }
                        }
                    }
                }
            }
        }
    };
}

rasterize_backward_kernel!(rasterize_backward_native, f32, add_native);
rasterize_backward_kernel!(rasterize_backward_cas, u32, add_cas);

/// One thread per Gaussian: chain rule from its splat gradient to its parameters, and its
/// contribution to the pose gradient (6 floats, reduced afterwards).
#[cube(launch)]
#[allow(clippy::too_many_arguments)]
pub fn project_backward(
    means: &Array<f32>,
    log_scales: &Array<f32>,
    quats: &Array<f32>,
    opac: &Array<f32>,
    sh_r: &Array<f32>,
    sh_g: &Array<f32>,
    sh_b: &Array<f32>,
    cam: &Array<f32>,
    proj: &Array<f32>,
    sgrad: &Array<f32>,
    g_means: &mut Array<f32>,
    g_scales: &mut Array<f32>,
    g_quats: &mut Array<f32>,
    g_opac: &mut Array<f32>,
    g_sh_r: &mut Array<f32>,
    g_sh_g: &mut Array<f32>,
    g_sh_b: &mut Array<f32>,
    g_pose: &mut Array<f32>,
    mean2d_norm: &mut Array<f32>,
    n: u32,
    k: u32,
) {
    let i = linear_id();
    if i < n as usize {
        for c in 0..3usize {
            g_means[i * 3 + c] = 0.0;
            g_scales[i * 3 + c] = 0.0;
        }
        for c in 0..4usize {
            g_quats[i * 4 + c] = 0.0;
        }
        for c in 0..6usize {
            g_pose[i * 6 + c] = 0.0;
        }
        g_opac[i] = 0.0;
        mean2d_norm[i] = 0.0;
        for c in 0..k as usize {
            g_sh_r[i * k as usize + c] = 0.0;
            g_sh_g[i * k as usize + c] = 0.0;
            g_sh_b[i * k as usize + c] = 0.0;
        }
        let radius = proj[i * PROJ + 10];
        if radius > 0.0 {
            let s = project_state(means, log_scales, quats, opac, cam, i);
            let o = i * SGRAD;
            let gx = sgrad[o];
            let gy = sgrad[o + 1];
            mean2d_norm[i] = (gx * gx + gy * gy).sqrt();
            let op = proj[i * PROJ + 8];
            g_opac[i] = sgrad[o + 8] * op * (1.0 - op);
            // Colour → SH coefficients and view direction; the raw (unclamped) colour decides
            // the clamp mask.
            let col = sh_color(means, sh_r, sh_g, sh_b, cam, i, k);
            let ux = col.ux;
            let uy = col.uy;
            let uz = col.uz;
            let dn = col.dn;
            let raw_r = col.r;
            let raw_g = col.g;
            let raw_b = col.b;
            let mut dcr = 0.0f32;
            let mut dcg = 0.0f32;
            let mut dcb = 0.0f32;
            if raw_r > 0.0 {
                dcr = sgrad[o + 5];
            }
            if raw_g > 0.0 {
                dcg = sgrad[o + 6];
            }
            if raw_b > 0.0 {
                dcb = sgrad[o + 7];
            }
            let mut dux = 0.0f32;
            let mut duy = 0.0f32;
            let mut duz = 0.0f32;
            for kk in 0..k {
                let basis = sh_basis(kk, ux, uy, uz);
                let idx = i * k as usize + kk as usize;
                g_sh_r[idx] = basis * dcr;
                g_sh_g[idx] = basis * dcg;
                g_sh_b[idx] = basis * dcb;
                let coef = sh_r[idx] * dcr + sh_g[idx] * dcg + sh_b[idx] * dcb;
                dux += coef * sh_basis_grad(kk, 0, ux, uy, uz);
                duy += coef * sh_basis_grad(kk, 1, ux, uy, uz);
                duz += coef * sh_basis_grad(kk, 2, ux, uy, uz);
            }
            let mut ddx = 0.0f32;
            let mut ddy = 0.0f32;
            let mut ddz = 0.0f32;
            if dn > 0.0 {
                let dot = dux * ux + duy * uy + duz * uz;
                ddx = (dux - ux * dot) / dn;
                ddy = (duy - uy * dot) / dn;
                ddz = (duz - uz * dot) / dn;
            }
            // Conic → Σ₂: G₂ = −C Gc C with C the conic matrix and Gc its symmetric gradient.
            let ca = proj[i * PROJ + 2];
            let cb = proj[i * PROJ + 3];
            let cc = proj[i * PROJ + 4];
            let ga = sgrad[o + 2];
            let gb = 0.5 * sgrad[o + 3];
            let gc = sgrad[o + 4];
            let t00 = ca * ga + cb * gb;
            let t01 = ca * gb + cb * gc;
            let t10 = cb * ga + cc * gb;
            let t11 = cb * gb + cc * gc;
            let g00 = -(t00 * ca + t01 * cb);
            let g01 = -(t00 * cb + t01 * cc);
            let g10 = -(t10 * ca + t11 * cb);
            let g11 = -(t10 * cb + t11 * cc);
            // Gc = Jᵀ G₂ J with J = [[j00, 0, j02], [0, j11, j12]].
            let mut jm = Array::<f32>::new(6usize);
            jm[0] = s.j00;
            jm[1] = 0.0;
            jm[2] = s.j02;
            jm[3] = 0.0;
            jm[4] = s.j11;
            jm[5] = s.j12;
            let mut g2 = Array::<f32>::new(4usize);
            g2[0] = g00;
            g2[1] = g01;
            g2[2] = g10;
            g2[3] = g11;
            let mut cov = Array::<f32>::new(9usize);
            cov[0] = s.c00;
            cov[1] = s.c01;
            cov[2] = s.c02;
            cov[3] = s.c01;
            cov[4] = s.c11;
            cov[5] = s.c12;
            cov[6] = s.c02;
            cov[7] = s.c12;
            cov[8] = s.c22;
            let mut gcm = Array::<f32>::new(9usize);
            for a in 0..3usize {
                for b2 in 0..3usize {
                    let mut v = 0.0f32;
                    for u in 0..2usize {
                        for w in 0..2usize {
                            v += jm[u * 3 + a] * g2[u * 2 + w] * jm[w * 3 + b2];
                        }
                    }
                    gcm[a * 3 + b2] = v;
                }
            }
            // dJ = 2 G₂ J Σc
            let mut djm = Array::<f32>::new(6usize);
            for a in 0..2usize {
                for b2 in 0..3usize {
                    let mut v = 0.0f32;
                    for u in 0..2usize {
                        for w in 0..3usize {
                            v += g2[a * 2 + u] * jm[u * 3 + w] * cov[w * 3 + b2];
                        }
                    }
                    djm[a * 3 + b2] = 2.0 * v;
                }
            }
            let fxc = cam[0];
            let fyc = cam[1];
            let x = s.mcx;
            let y = s.mcy;
            let z = s.mcz;
            let z2 = z * z;
            let z3 = z2 * z;
            let mut dmx = gx * fxc / z;
            let mut dmy = gy * fyc / z;
            let mut dmz = -gx * fxc * x / z2 - gy * fyc * y / z2 + sgrad[o + 9];
            dmz += -djm[0] * fxc / z2 - djm[4] * fyc / z2;
            if s.clamp_x {
                dmz += djm[2] * fxc * s.tx / z3;
            } else {
                dmx += -djm[2] * fxc / z2;
                dmz += djm[2] * 2.0 * fxc * s.tx / z3;
            }
            if s.clamp_y {
                dmz += djm[5] * fyc * s.ty / z3;
            } else {
                dmy += -djm[5] * fyc / z2;
                dmz += djm[5] * 2.0 * fyc * s.ty / z3;
            }
            // Object-frame mean and pose translation.
            for a in 0..3u32 {
                g_means[i * 3 + a as usize] =
                    cam_r(cam, 0, a) * dmx + cam_r(cam, 1, a) * dmy + cam_r(cam, 2, a) * dmz;
            }
            g_means[i * 3] += ddx;
            g_means[i * 3 + 1] += ddy;
            g_means[i * 3 + 2] += ddz;
            for a in 0..3u32 {
                g_pose[i * 6 + a as usize] = if a == 0 {
                    dmx
                } else if a == 1 {
                    dmy
                } else {
                    dmz
                } + cam_r(cam, a, 0) * ddx
                    + cam_r(cam, a, 1) * ddy
                    + cam_r(cam, a, 2) * ddz;
            }
            // Pose rotation: μc × dμc + 2·vee(Σc Gc − (Σc Gc)ᵀ)/2.
            let mut m = Array::<f32>::new(9usize);
            for a in 0..3usize {
                for b2 in 0..3usize {
                    let mut v = 0.0f32;
                    for c in 0..3usize {
                        v += cov[a * 3 + c] * gcm[c * 3 + b2];
                    }
                    m[a * 3 + b2] = v;
                }
            }
            g_pose[i * 6 + 3] = (y * dmz - z * dmy) + 2.0 * (m[5] - m[7]);
            g_pose[i * 6 + 4] = (z * dmx - x * dmz) + 2.0 * (m[6] - m[2]);
            g_pose[i * 6 + 5] = (x * dmy - y * dmx) + 2.0 * (m[1] - m[3]);
            // dΣ = Rᵀ Gc R (object frame); M = Rq S; dM = 2 dΣ M.
            let mut gs = Array::<f32>::new(9usize);
            for a in 0..3u32 {
                for b2 in 0..3u32 {
                    let mut v = 0.0f32;
                    for u in 0..3u32 {
                        for w in 0..3u32 {
                            v += cam_r(cam, u, a) * gcm[(u * 3 + w) as usize] * cam_r(cam, w, b2);
                        }
                    }
                    gs[(a * 3 + b2) as usize] = v;
                }
            }
            let mut dr = Array::<f32>::new(9usize);
            for b2 in 0..3u32 {
                let mut sc = s.sx;
                if b2 == 1 {
                    sc = s.sy;
                } else if b2 == 2 {
                    sc = s.sz;
                }
                let mut ds = 0.0f32;
                for a in 0..3u32 {
                    let mut dm = 0.0f32;
                    for c in 0..3u32 {
                        dm += gs[(a * 3 + c) as usize] * rot(&s, c, b2) * sc;
                    }
                    dm *= 2.0;
                    ds += rot(&s, a, b2) * dm;
                    dr[(a * 3 + b2) as usize] = dm * sc;
                }
                g_scales[i * 3 + b2 as usize] = ds * sc;
            }
            // Rotation matrix → normalised quaternion → raw quaternion.
            let w = s.qw;
            let qx = s.qx;
            let qy = s.qy;
            let qz = s.qz;
            let dw = 2.0
                * (-qz * dr[1] + qy * dr[2] + qz * dr[3] - qx * dr[5] - qy * dr[6] + qx * dr[7]);
            let dqx = 2.0
                * (qy * dr[1] + qz * dr[2] + qy * dr[3] - 2.0 * qx * dr[4] - w * dr[5]
                    + qz * dr[6]
                    + w * dr[7]
                    - 2.0 * qx * dr[8]);
            let dqy = 2.0
                * (-2.0 * qy * dr[0] + qx * dr[1] + w * dr[2] + qx * dr[3] + qz * dr[5]
                    - w * dr[6]
                    + qz * dr[7]
                    - 2.0 * qy * dr[8]);
            let dqz = 2.0
                * (-2.0 * qz * dr[0] - w * dr[1] + qx * dr[2] + w * dr[3] - 2.0 * qz * dr[4]
                    + qy * dr[5]
                    + qx * dr[6]
                    + qy * dr[7]);
            let dot = dw * w + dqx * qx + dqy * qy + dqz * qz;
            g_quats[i * 4] = (dw - w * dot) / s.qn;
            g_quats[i * 4 + 1] = (dqx - qx * dot) / s.qn;
            g_quats[i * 4 + 2] = (dqy - qy * dot) / s.qn;
            g_quats[i * 4 + 3] = (dqz - qz * dot) / s.qn;
        }
    }
}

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

/// Copies `src[at]` into `dst[0]` (to read one value without reading a whole buffer).
#[cube(launch)]
pub fn read_at(src: &Array<u32>, dst: &mut Array<u32>, at: u32) {
    if UNIT_POS == 0 {
        dst[0] = src[at as usize];
    }
}
