//! The projection's backward: one thread per Gaussian, from its splat gradient to its
//! parameters' gradients and its contribution to the pose gradient.

use cubecl::prelude::*;

use super::super::*;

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
            let fxc = cam[CAM_FX];
            let fyc = cam[CAM_FY];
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
