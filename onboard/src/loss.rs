//! Photometric losses for fitting and for render-and-compare: L1, D-SSIM (11-tap Gaussian
//! window, σ = 1.5, zero padding, as in the 3DGS reference) with exact gradients, and PSNR.
//! Images are `[H*W*C]` f32 in [0, 1], row-major, channels interleaved.

use rayon::prelude::*;

const C1: f64 = 0.01 * 0.01;
const C2: f64 = 0.03 * 0.03;
const RADIUS: usize = 5;

fn window() -> [f64; 2 * RADIUS + 1] {
    let mut w = [0.0; 2 * RADIUS + 1];
    for (i, v) in w.iter_mut().enumerate() {
        let d = i as f64 - RADIUS as f64;
        *v = (-d * d / (2.0 * 1.5 * 1.5)).exp();
    }
    let s: f64 = w.iter().sum();
    w.map(|v| v / s)
}

/// Separable Gaussian blur of one channel plane with zero padding ("same" size).
fn blur(x: &[f64], w: usize, h: usize) -> Vec<f64> {
    let g = window();
    let r = RADIUS as isize;
    let mut tmp = vec![0.0; w * h];
    tmp.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (xx, out) in row.iter_mut().enumerate() {
            let mut s = 0.0;
            for (k, gk) in g.iter().enumerate() {
                let sx = xx as isize + k as isize - r;
                if sx >= 0 && (sx as usize) < w {
                    s += gk * x[y * w + sx as usize];
                }
            }
            *out = s;
        }
    });
    let mut out = vec![0.0; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (xx, o) in row.iter_mut().enumerate() {
            let mut s = 0.0;
            for (k, gk) in g.iter().enumerate() {
                let sy = y as isize + k as isize - r;
                if sy >= 0 && (sy as usize) < h {
                    s += gk * tmp[sy as usize * w + xx];
                }
            }
            *o = s;
        }
    });
    out
}

/// Mean SSIM over pixels and channels, and its gradient w.r.t. `x` (the rendered image).
pub fn ssim_and_grad(x: &[f32], y: &[f32], w: usize, h: usize, channels: usize) -> (f64, Vec<f32>) {
    assert_eq!(x.len(), w * h * channels);
    assert_eq!(y.len(), x.len());
    let n = (w * h * channels) as f64;
    let mut total = 0.0;
    let mut grad = vec![0f32; x.len()];
    for c in 0..channels {
        let xs: Vec<f64> = (0..w * h).map(|i| x[i * channels + c] as f64).collect();
        let ys: Vec<f64> = (0..w * h).map(|i| y[i * channels + c] as f64).collect();
        let sq = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(p, q)| p * q).collect::<Vec<f64>>();
        let mx = blur(&xs, w, h);
        let my = blur(&ys, w, h);
        let exx = blur(&sq(&xs, &xs), w, h);
        let eyy = blur(&sq(&ys, &ys), w, h);
        let exy = blur(&sq(&xs, &ys), w, h);
        let mut dmu = vec![0.0; w * h];
        let mut dxx = vec![0.0; w * h];
        let mut dxy = vec![0.0; w * h];
        for p in 0..w * h {
            let (ux, uy) = (mx[p], my[p]);
            let a1 = 2.0 * ux * uy + C1;
            let a2 = 2.0 * (exy[p] - ux * uy) + C2;
            let b1 = ux * ux + uy * uy + C1;
            let b2 = (exx[p] - ux * ux) + (eyy[p] - uy * uy) + C2;
            let s = a1 * a2 / (b1 * b2);
            total += s;
            dmu[p] = s * (2.0 * uy / a1 - 2.0 * ux / b1 - 2.0 * uy / a2 + 2.0 * ux / b2);
            dxx[p] = -s / b2;
            dxy[p] = 2.0 * s / a2;
        }
        let gmu = blur(&dmu, w, h);
        let gxx = blur(&dxx, w, h);
        let gxy = blur(&dxy, w, h);
        for q in 0..w * h {
            grad[q * channels + c] = ((gmu[q] + 2.0 * xs[q] * gxx[q] + ys[q] * gxy[q]) / n) as f32;
        }
    }
    (total / n, grad)
}

/// The 3DGS photometric loss `(1 − λ)·L1 + λ·(1 − SSIM)` and its gradient w.r.t. `x`.
pub fn l1_dssim(
    x: &[f32],
    y: &[f32],
    w: usize,
    h: usize,
    channels: usize,
    lambda: f64,
) -> (f64, Vec<f32>) {
    let n = x.len() as f64;
    let (ssim, gs) = ssim_and_grad(x, y, w, h, channels);
    let mut l1 = 0.0;
    let grad = x
        .iter()
        .zip(y)
        .zip(&gs)
        .map(|((a, b), g)| {
            let d = (*a - *b) as f64;
            l1 += d.abs();
            ((1.0 - lambda) * d.signum() / n - lambda * *g as f64) as f32
        })
        .collect();
    ((1.0 - lambda) * l1 / n + lambda * (1.0 - ssim), grad)
}

/// Peak signal-to-noise ratio (dB) of values in [0, 1] over the pixels where `mask` is set (all
/// pixels when `mask` is `None`).
pub fn psnr(x: &[f32], y: &[f32], channels: usize, mask: Option<&[bool]>) -> f64 {
    let mut se = 0.0;
    let mut count = 0usize;
    for (i, (a, b)) in x.iter().zip(y).enumerate() {
        if mask.is_none_or(|m| m[i / channels]) {
            se += ((a - b) as f64).powi(2);
            count += 1;
        }
    }
    if count == 0 {
        return f64::NAN;
    }
    let mse = se / count as f64;
    if mse == 0.0 {
        f64::INFINITY
    } else {
        -10.0 * mse.log10()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use x0_kernels::splat::SplitMix;

    fn images(w: usize, h: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
        let mut r = SplitMix(seed);
        let y: Vec<f32> = (0..w * h * 3).map(|_| r.range(0.0, 1.0) as f32).collect();
        let x: Vec<f32> = y
            .iter()
            .map(|v| (v + r.range(-0.2, 0.2) as f32).clamp(0.0, 1.0))
            .collect();
        (x, y)
    }

    #[test]
    fn ssim_is_one_for_equal_images_and_lower_otherwise() {
        let (x, y) = images(20, 16, 1);
        assert!((ssim_and_grad(&y, &y, 20, 16, 3).0 - 1.0).abs() < 1e-9);
        let s = ssim_and_grad(&x, &y, 20, 16, 3).0;
        assert!(s < 0.95 && s > 0.0, "{s}");
    }

    #[test]
    fn loss_gradient_matches_finite_differences() {
        let (w, h) = (13, 11);
        let (x, y) = images(w, h, 2);
        let (_, g) = l1_dssim(&x, &y, w, h, 3, 0.2);
        let (_, gs) = ssim_and_grad(&x, &y, w, h, 3);
        let mut r = SplitMix(9);
        for _ in 0..40 {
            let i = (r.next_u64() % x.len() as u64) as usize;
            let eps = 1e-3f32;
            let mut a = x.clone();
            a[i] += eps;
            let mut b = x.clone();
            b[i] -= eps;
            let fd = (ssim_and_grad(&a, &y, w, h, 3).0 - ssim_and_grad(&b, &y, w, h, 3).0)
                / (2.0 * eps as f64);
            assert!(
                (fd - gs[i] as f64).abs() < 1e-4 * fd.abs().max(1e-3),
                "ssim grad {i}: {fd} vs {}",
                gs[i]
            );
            // L1 + D-SSIM: away from |x − y| = 0 the L1 part is linear.
            if (x[i] - y[i]).abs() > 2.0 * eps {
                let fd = (l1_dssim(&a, &y, w, h, 3, 0.2).0 - l1_dssim(&b, &y, w, h, 3, 0.2).0)
                    / (2.0 * eps as f64);
                assert!(
                    (fd - g[i] as f64).abs() < 1e-4 * fd.abs().max(1e-3),
                    "loss grad {i}: {fd} vs {}",
                    g[i]
                );
            }
        }
    }

    #[test]
    fn psnr_of_known_error() {
        let y = vec![0.5f32; 300];
        let x: Vec<f32> = y.iter().map(|v| v + 0.1).collect();
        assert!((psnr(&x, &y, 3, None) - 20.0).abs() < 1e-4);
        let mask = vec![false; 100];
        assert!(psnr(&x, &y, 3, Some(&mask)).is_nan());
        assert_eq!(psnr(&y, &y, 3, None), f64::INFINITY);
    }
}
