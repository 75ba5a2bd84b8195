//! The weight-free dense descriptor: per patch of a regular grid, rectified directional
//! derivatives of the luminance (DAISY's oriented gradient maps, 8 directions) pooled over a
//! 2×2 grid of cells at two scales, plus the mean colour of the four small cells; both parts
//! L2-normalised (the gradient part clipped at 0.2 and renormalised, as SIFT does), the colour
//! part weighted by [`COLOUR_WEIGHT`], the whole vector unit length.
//!
//! Layout of one descriptor ([`DIM`] floats): `[(scale·4 + cell)·8 + direction]` for the 64
//! gradient values (scale 0: cells of 8 px, scale 1: cells of 16 px; cell = row·2 + column),
//! then `64 + cell·3 + channel` for the colour. Patch (gx, gy) is centred on pixel
//! (gx·stride + stride/2, gy·stride + stride/2); only masked pixels contribute, and a patch
//! whose centre is off the mask is invalid (all zeros).
//!
//! [`describe_cpu`] is the reference; [`describe_gpu`] runs `luma_gradients` then
//! `dense_descriptors`.

use cubecl::prelude::*;

use crate::gpu::{Gpu, GpuError, arg};
use crate::splat::gpu::{grid, linear_id};

pub const DIM: usize = 76;
pub const GRAD_DIM: usize = 64;
pub const COLOUR_WEIGHT: f32 = 0.5;
/// Cell edge at scale 0, pixels (scale 1 doubles it).
pub const CELL: u32 = 8;
const CLIP: f32 = 0.2;

/// Dense descriptors of one image.
#[derive(Clone, Debug, PartialEq)]
pub struct DenseDescriptors {
    pub grid_w: u32,
    pub grid_h: u32,
    pub stride: u32,
    /// `grid_w · grid_h · DIM`, row-major over patches.
    pub desc: Vec<f32>,
    pub valid: Vec<bool>,
}

impl DenseDescriptors {
    /// Pixel (continuous, pixel centres at +0.5) at the centre of patch `i`.
    pub fn centre(&self, i: usize) -> (f64, f64) {
        let (gx, gy) = (i as u32 % self.grid_w, i as u32 / self.grid_w);
        (
            (gx * self.stride + self.stride / 2) as f64 + 0.5,
            (gy * self.stride + self.stride / 2) as f64 + 0.5,
        )
    }
}

pub fn grid_size(w: u32, h: u32, stride: u32) -> (u32, u32) {
    (w / stride.max(1), h / stride.max(1))
}

fn luma(rgb: &[f32], i: usize) -> f32 {
    (rgb[i * 3] + rgb[i * 3 + 1] + rgb[i * 3 + 2]) / 3.0
}

/// Central differences of the luminance (one-sided at the border); `(gx, gy)` interleaved.
pub fn gradients_cpu(rgb: &[f32], w: u32, h: u32) -> Vec<f32> {
    let (w, h) = (w as usize, h as usize);
    let mut g = vec![0f32; w * h * 2];
    for y in 0..h {
        for x in 0..w {
            let (xl, xr) = (x.saturating_sub(1), (x + 1).min(w - 1));
            let (yu, yd) = (y.saturating_sub(1), (y + 1).min(h - 1));
            let gx = (luma(rgb, y * w + xr) - luma(rgb, y * w + xl)) / (xr - xl).max(1) as f32;
            let gy = (luma(rgb, yd * w + x) - luma(rgb, yu * w + x)) / (yd - yu).max(1) as f32;
            g[(y * w + x) * 2] = gx;
            g[(y * w + x) * 2 + 1] = gy;
        }
    }
    g
}

fn direction(k: usize) -> (f32, f32) {
    let a = k as f32 * std::f32::consts::FRAC_PI_4;
    (a.cos(), a.sin())
}

/// CPU reference: descriptors of an RGB image (floats in 0..1, interleaved) under `mask`.
pub fn describe_cpu(rgb: &[f32], mask: &[bool], w: u32, h: u32, stride: u32) -> DenseDescriptors {
    use rayon::prelude::*;
    let grad = gradients_cpu(rgb, w, h);
    let (gw, gh) = grid_size(w, h, stride);
    let n = (gw * gh) as usize;
    let mut desc = vec![0f32; n * DIM];
    let valid: Vec<bool> = desc
        .par_chunks_mut(DIM)
        .enumerate()
        .map(|(p, out)| {
            let (gx, gy) = (p as u32 % gw, p as u32 / gw);
            let (cx, cy) = (
                (gx * stride + stride / 2) as i64,
                (gy * stride + stride / 2) as i64,
            );
            if !mask[(cy * w as i64 + cx) as usize] {
                return false;
            }
            for s in 0..2u32 {
                let r = (CELL << s) as i64;
                for cell in 0..4usize {
                    let x0 = cx - r + (cell % 2) as i64 * r;
                    let y0 = cy - r + (cell / 2) as i64 * r;
                    let mut col = [0f32; 3];
                    let mut cnt = 0f32;
                    for y in y0..y0 + r {
                        for x in x0..x0 + r {
                            if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
                                continue;
                            }
                            let i = (y * w as i64 + x) as usize;
                            if !mask[i] {
                                continue;
                            }
                            let (ggx, ggy) = (grad[i * 2], grad[i * 2 + 1]);
                            for k in 0..8 {
                                let (c, sn) = direction(k);
                                out[(s as usize * 4 + cell) * 8 + k] +=
                                    (ggx * c + ggy * sn).max(0.0);
                            }
                            if s == 0 {
                                for ch in 0..3 {
                                    col[ch] += rgb[i * 3 + ch];
                                }
                                cnt += 1.0;
                            }
                        }
                    }
                    if s == 0 && cnt > 0.0 {
                        for ch in 0..3 {
                            out[GRAD_DIM + cell * 3 + ch] = col[ch] / cnt;
                        }
                    }
                }
            }
            normalise(out);
            true
        })
        .collect();
    DenseDescriptors {
        grid_w: gw,
        grid_h: gh,
        stride,
        desc,
        valid,
    }
}

fn normalise(out: &mut [f32]) {
    let (g, c) = out.split_at_mut(GRAD_DIM);
    let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
    let n = norm(g);
    if n > 1e-12 {
        g.iter_mut().for_each(|x| *x = (*x / n).min(CLIP));
        let n2 = norm(g);
        g.iter_mut().for_each(|x| *x /= n2.max(1e-12));
    }
    let nc = norm(c);
    if nc > 1e-12 {
        c.iter_mut().for_each(|x| *x *= COLOUR_WEIGHT / nc);
    }
    let total = norm(out);
    if total > 1e-12 {
        out.iter_mut().for_each(|x| *x /= total);
    }
}

#[cube(launch)]
pub fn luma_gradients(rgb: &Array<f32>, grad: &mut Array<f32>, w: u32, h: u32) {
    let i = linear_id();
    let n = (w * h) as usize;
    if i < n {
        let x = i as u32 % w;
        let y = i as u32 / w;
        let mut xl = x;
        if x > 0 {
            xl = x - 1;
        }
        let xr = (x + 1).min(w - 1);
        let mut yu = y;
        if y > 0 {
            yu = y - 1;
        }
        let yd = (y + 1).min(h - 1);
        let a = (y * w + xl) as usize * 3;
        let b = (y * w + xr) as usize * 3;
        let c = (yu * w + x) as usize * 3;
        let d = (yd * w + x) as usize * 3;
        let la = (rgb[a] + rgb[a + 1] + rgb[a + 2]) / 3.0;
        let lb = (rgb[b] + rgb[b + 1] + rgb[b + 2]) / 3.0;
        let lc = (rgb[c] + rgb[c + 1] + rgb[c + 2]) / 3.0;
        let ld = (rgb[d] + rgb[d + 1] + rgb[d + 2]) / 3.0;
        let dx = f32::cast_from((xr - xl).max(1));
        let dy = f32::cast_from((yd - yu).max(1));
        grad[i * 2] = (lb - la) / dx;
        grad[i * 2 + 1] = (ld - lc) / dy;
    }
}

/// One unit per patch; each unit owns its descriptor row (no atomics).
#[cube(launch)]
#[allow(clippy::too_many_arguments)]
pub fn dense_descriptors(
    rgb: &Array<f32>,
    mask: &Array<u32>,
    grad: &Array<f32>,
    desc: &mut Array<f32>,
    valid: &mut Array<u32>,
    w: u32,
    h: u32,
    stride: u32,
    grid_w: u32,
    n_patches: u32,
) {
    let p = linear_id();
    if p < n_patches as usize {
        let gx = p as u32 % grid_w;
        let gy = p as u32 / grid_w;
        let cx = i32::cast_from(gx * stride + stride / 2);
        let cy = i32::cast_from(gy * stride + stride / 2);
        let base = p * 76;
        for j in 0..76u32 {
            desc[base + j as usize] = 0.0;
        }
        let wi = i32::cast_from(w);
        let hi = i32::cast_from(h);
        if mask[(cy * wi + cx) as usize] == 0 {
            valid[p] = 0;
        } else {
            valid[p] = 1;
            for s in 0..2u32 {
                let r = i32::cast_from(8u32 << s);
                for cell in 0..4u32 {
                    let x0 = cx - r + i32::cast_from(cell % 2) * r;
                    let y0 = cy - r + i32::cast_from(cell / 2) * r;
                    let mut c0 = 0.0f32;
                    let mut c1 = 0.0f32;
                    let mut c2 = 0.0f32;
                    let mut cnt = 0.0f32;
                    for dy in 0..(8u32 << s) {
                        let y = y0 + i32::cast_from(dy);
                        for dx in 0..(8u32 << s) {
                            let x = x0 + i32::cast_from(dx);
                            if x >= 0 && y >= 0 && x < wi && y < hi {
                                let i = (y * wi + x) as usize;
                                if mask[i] != 0 {
                                    let ggx = grad[i * 2];
                                    let ggy = grad[i * 2 + 1];
                                    let o = base + ((s * 4 + cell) * 8) as usize;
                                    for k in 0..8u32 {
                                        let a = f32::cast_from(k)
                                            * f32::new(std::f32::consts::FRAC_PI_4);
                                        let v = ggx * a.cos() + ggy * a.sin();
                                        if v > 0.0 {
                                            desc[o + k as usize] += v;
                                        }
                                    }
                                    if s == 0 {
                                        c0 += rgb[i * 3];
                                        c1 += rgb[i * 3 + 1];
                                        c2 += rgb[i * 3 + 2];
                                        cnt += 1.0;
                                    }
                                }
                            }
                        }
                    }
                    if s == 0 && cnt > 0.0 {
                        let o = base + 64 + (cell * 3) as usize;
                        desc[o] = c0 / cnt;
                        desc[o + 1] = c1 / cnt;
                        desc[o + 2] = c2 / cnt;
                    }
                }
            }
            // Normalise: gradient part (clip 0.2, renormalise), colour part, whole vector.
            let mut ng = 0.0f32;
            for j in 0..64u32 {
                let v = desc[base + j as usize];
                ng += v * v;
            }
            ng = ng.sqrt();
            if ng > 1e-12 {
                let mut n2 = 0.0f32;
                for j in 0..64u32 {
                    let v = (desc[base + j as usize] / ng).min(0.2);
                    desc[base + j as usize] = v;
                    n2 += v * v;
                }
                n2 = n2.sqrt().max(1e-12);
                for j in 0..64u32 {
                    desc[base + j as usize] /= n2;
                }
            }
            let mut nc = 0.0f32;
            for j in 64..76u32 {
                let v = desc[base + j as usize];
                nc += v * v;
            }
            nc = nc.sqrt();
            if nc > 1e-12 {
                for j in 64..76u32 {
                    desc[base + j as usize] *= 0.5 / nc;
                }
            }
            let mut nt = 0.0f32;
            for j in 0..76u32 {
                let v = desc[base + j as usize];
                nt += v * v;
            }
            nt = nt.sqrt();
            if nt > 1e-12 {
                for j in 0..76u32 {
                    desc[base + j as usize] /= nt;
                }
            }
        }
    }
}

/// The kernels: gradients, then one unit per patch.
pub fn describe_gpu<R: Runtime>(
    gpu: &Gpu<R>,
    rgb: &[f32],
    mask: &[bool],
    w: u32,
    h: u32,
    stride: u32,
) -> Result<DenseDescriptors, GpuError> {
    let npx = (w * h) as usize;
    let (gw, gh) = grid_size(w, h, stride);
    let n = (gw * gh) as usize;
    gpu.check_size("descriptor image", npx * 3 * 4)?;
    gpu.check_size("descriptors", n * DIM * 4)?;
    let rgb_h = gpu.upload_f32(rgb);
    let mask_h = gpu.upload_u32(&mask.iter().map(|&m| m as u32).collect::<Vec<_>>());
    let grad_h = gpu.full_f32(npx * 2, 0.0);
    gpu.launched();
    luma_gradients::launch::<R>(
        &gpu.client,
        grid(npx, 256),
        CubeDim::new_1d(256),
        arg(&rgb_h, npx * 3),
        arg(&grad_h, npx * 2),
        w,
        h,
    );
    let desc_h = gpu.full_f32((n * DIM).max(1), 0.0);
    let valid_h = gpu.full_u32(n.max(1), 0);
    if n > 0 {
        gpu.launched();
        dense_descriptors::launch::<R>(
            &gpu.client,
            grid(n, 64),
            CubeDim::new_1d(64),
            arg(&rgb_h, npx * 3),
            arg(&mask_h, npx),
            arg(&grad_h, npx * 2),
            arg(&desc_h, n * DIM),
            arg(&valid_h, n),
            w,
            h,
            stride,
            gw,
            n as u32,
        );
    }
    Ok(DenseDescriptors {
        grid_w: gw,
        grid_h: gh,
        stride,
        desc: gpu.read_f32(&desc_h, n * DIM)?,
        valid: gpu
            .read_u32(&valid_h, n)?
            .into_iter()
            .map(|v| v != 0)
            .collect(),
    })
}
