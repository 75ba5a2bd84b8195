//! The forward projection: each Gaussian's 2D splat (EWA with the low-pass), its SH colour
//! and its tile rectangle; [`ProjState`] is shared with the backward.

use cubecl::prelude::*;

use super::*;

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
pub(crate) fn rot(q: &ProjState, i: u32, j: u32) -> f32 {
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
pub(crate) fn cam_r(cam: &Array<f32>, i: u32, j: u32) -> f32 {
    cam[(CAM_R as u32 + i * 3 + j) as usize]
}

#[cube]
pub(crate) fn project_state(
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
    let mcx = cam_r(cam, 0, 0) * mx + cam_r(cam, 0, 1) * my + cam_r(cam, 0, 2) * mz + cam[CAM_T];
    let mcy =
        cam_r(cam, 1, 0) * mx + cam_r(cam, 1, 1) * my + cam_r(cam, 1, 2) * mz + cam[CAM_T + 1];
    let mcz =
        cam_r(cam, 2, 0) * mx + cam_r(cam, 2, 1) * my + cam_r(cam, 2, 2) * mz + cam[CAM_T + 2];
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
        ok: mcz > cam[CAM_NEAR] && mcz < cam[CAM_FAR] && qn2 > 0.0 && finite,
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
        let fx = cam[CAM_FX];
        let fy = cam[CAM_FY];
        let xz = mcx / mcz;
        let yz = mcy / mcz;
        let mut cxz = xz;
        if xz < cam[CAM_CLAMP] {
            cxz = cam[CAM_CLAMP];
        }
        if xz > cam[CAM_CLAMP + 1] {
            cxz = cam[CAM_CLAMP + 1];
        }
        let mut cyz = yz;
        if yz < cam[CAM_CLAMP + 2] {
            cyz = cam[CAM_CLAMP + 2];
        }
        if yz > cam[CAM_CLAMP + 3] {
            cyz = cam[CAM_CLAMP + 3];
        }
        s.clamp_x = xz < cam[CAM_CLAMP] || xz > cam[CAM_CLAMP + 1];
        s.clamp_y = yz < cam[CAM_CLAMP + 2] || yz > cam[CAM_CLAMP + 3];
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

/// One thread per (pose, Gaussian) item `i = pose · per_pose + gaussian` of a batch of
/// views (one camera block per pose in `cams`, `n` items in all): projection, culling, SH
/// colour, tile rectangle and tile count, written at `i`. A single view is a batch of one.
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
    cams: &Array<f32>,
    proj: &mut Array<f32>,
    rect: &mut Array<u32>,
    counts: &mut Array<u32>,
    n: u32,
    per_pose: u32,
    k: u32,
    tiles_x: u32,
    tiles_y: u32,
) {
    let at = linear_id();
    if at < n as usize {
        let pose = at / per_pose as usize;
        let i = at % per_pose as usize;
        // This item's camera block, copied out of the batch's.
        let mut cam = Array::<f32>::new(CAM);
        for c in 0..CAM {
            cam[c] = cams[pose * CAM + c];
        }
        let s = project_state(means, log_scales, quats, opac, &cam, i);
        let det = s.s00 * s.s11 - s.s01 * s.s01;
        let mut count = 0u32;
        for c in 0..PROJ {
            proj[at * PROJ + c] = 0.0;
        }
        for c in 0..4usize {
            rect[at * 4 + c] = 0;
        }
        if s.ok && det > 0.0 {
            let mid = 0.5 * (s.s00 + s.s11);
            let mut disc = mid * mid - det;
            if disc < 0.1 {
                disc = 0.1;
            }
            let lambda = mid + disc.sqrt();
            let radius = (3.0 * lambda.sqrt()).ceil();
            let u = cam[CAM_FX] * s.mcx / s.mcz + cam[CAM_CX];
            let v = cam[CAM_FY] * s.mcy / s.mcz + cam[CAM_CY];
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
                rect[at * 4] = x0 as u32;
                rect[at * 4 + 1] = y0 as u32;
                rect[at * 4 + 2] = x1 as u32;
                rect[at * 4 + 3] = y1 as u32;
                let col = sh_color(means, sh_r, sh_g, sh_b, &cam, i, k);
                proj[at * PROJ] = u;
                proj[at * PROJ + 1] = v;
                proj[at * PROJ + 2] = s.s11 / det;
                proj[at * PROJ + 3] = -s.s01 / det;
                proj[at * PROJ + 4] = s.s00 / det;
                proj[at * PROJ + 5] = col.r.max(0.0);
                proj[at * PROJ + 6] = col.g.max(0.0);
                proj[at * PROJ + 7] = col.b.max(0.0);
                proj[at * PROJ + 8] = 1.0 / (1.0 + (-opac[i]).exp());
                proj[at * PROJ + 9] = s.mcz;
                proj[at * PROJ + 10] = radius;
            }
        }
        counts[at] = count;
    }
}
