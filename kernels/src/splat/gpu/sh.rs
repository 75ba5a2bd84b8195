//! Spherical harmonics (degree 0–3): the basis, its gradient, and a Gaussian's view-dependent
//! colour.

use cubecl::prelude::*;

use super::*;

/// SH basis function `k` at the unit direction (x, y, z).
#[cube]
pub(crate) fn sh_basis(k: u32, x: f32, y: f32, z: f32) -> f32 {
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
pub(crate) fn sh_basis_grad(k: u32, a: u32, x: f32, y: f32, z: f32) -> f32 {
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
pub(crate) fn sh_color(
    means: &Array<f32>,
    sh_r: &Array<f32>,
    sh_g: &Array<f32>,
    sh_b: &Array<f32>,
    cam: &Array<f32>,
    i: usize,
    k: u32,
) -> ShColor {
    let dx = means[i * 3] - cam[CAM_CENTRE];
    let dy = means[i * 3 + 1] - cam[CAM_CENTRE + 1];
    let dz = means[i * 3 + 2] - cam[CAM_CENTRE + 2];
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
