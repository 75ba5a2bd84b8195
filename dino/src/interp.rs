//! The positional embedding resized to a crop's patch grid: bicubic interpolation with the
//! semantics of PyTorch's `interpolate(mode="bicubic", align_corners=False)`, plain or
//! antialiased, as the official release and `transformers` use it (see [`PosInterp`]). Done on the host: the grid is small (37 × 37 × width) and each crop size
//! needs it once.

use crate::config::PosInterp;

/// The cubic convolution kernel with constant `a` (PyTorch: −0.75 plain, −0.5 antialiased).
fn cubic(a: f64, x: f64) -> f64 {
    let x = x.abs();
    if x < 1.0 {
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a
    } else {
        0.0
    }
}

/// One output position's taps: (source index, weight).
type Taps = Vec<(usize, f64)>;

/// Plain bicubic: four taps around the source coordinate, clamped at the edges (the edge
/// value repeats), with `scale` input units per output unit.
fn plain_taps(out: usize, len: usize, scale: f64) -> Taps {
    // Not clamped at 0: PyTorch leaves the cubic source coordinate as it is.
    let src = (out as f64 + 0.5) * scale - 0.5;
    let base = src.floor();
    let t = src - base;
    let last = len as i64 - 1;
    (0..4)
        .map(|k| {
            let i = (base as i64 - 1 + k).clamp(0, last) as usize;
            (i, cubic(-0.75, t + 1.0 - k as f64))
        })
        .collect()
}

/// Antialiased bicubic (PIL's, which PyTorch follows): the kernel stretched by the scale when
/// shrinking, cut at the edges and renormalised instead of repeating the edge value.
fn antialiased_taps(out: usize, len: usize, scale: f64) -> Taps {
    let support = 2.0 * scale.max(1.0);
    let inv = if scale >= 1.0 { 1.0 / scale } else { 1.0 };
    let centre = scale * (out as f64 + 0.5);
    // Truncation toward zero, then the window cut to the input.
    let lo = ((centre - support + 0.5) as i64).max(0) as usize;
    let hi = ((centre + support + 0.5) as i64)
        .min(len as i64)
        .max(lo as i64) as usize;
    let mut taps: Taps = (lo..hi)
        .map(|j| (j, cubic(-0.5, (j as f64 - centre + 0.5) * inv)))
        .collect();
    let total: f64 = taps.iter().map(|t| t.1).sum();
    if total != 0.0 {
        taps.iter_mut().for_each(|t| t.1 /= total);
    }
    taps
}

/// The taps of every output position along an axis resized from `len` to `out`.
fn axis_taps(len: usize, out: usize, interp: PosInterp) -> Vec<Taps> {
    (0..out)
        .map(|o| match interp {
            PosInterp::Size => plain_taps(o, len, len as f64 / out as f64),
            PosInterp::OffsetScale => plain_taps(o, len, len as f64 / (out as f64 + 0.1)),
            PosInterp::SizeAntialias => antialiased_taps(o, len, len as f64 / out as f64),
        })
        .collect()
}

/// `grid` (`side × side` positions of `dim` values, row-major) resized to `rows × cols`.
pub fn resize(
    grid: &[f32],
    side: usize,
    dim: usize,
    rows: usize,
    cols: usize,
    interp: PosInterp,
) -> Vec<f32> {
    debug_assert_eq!(grid.len(), side * side * dim);
    let row_taps = axis_taps(side, rows, interp);
    let col_taps = axis_taps(side, cols, interp);
    let mut out = vec![0f32; rows * cols * dim];
    let mut acc = vec![0f64; dim];
    for (r, rt) in row_taps.iter().enumerate() {
        for (c, ct) in col_taps.iter().enumerate() {
            acc.iter_mut().for_each(|a| *a = 0.0);
            for &(iy, wy) in rt {
                for &(ix, wx) in ct {
                    let w = wy * wx;
                    let src = &grid[(iy * side + ix) * dim..][..dim];
                    acc.iter_mut()
                        .zip(src)
                        .for_each(|(a, &v)| *a += w * v as f64);
                }
            }
            let dst = &mut out[(r * cols + c) * dim..][..dim];
            dst.iter_mut().zip(&acc).for_each(|(d, &a)| *d = a as f32);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_same_size_by_size_is_the_identity() {
        let grid: Vec<f32> = (0..4 * 4 * 3).map(|i| (i as f32 * 0.37).sin()).collect();
        let out = resize(&grid, 4, 3, 4, 4, PosInterp::Size);
        for (a, b) in grid.iter().zip(&out) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
    }

    #[test]
    fn weights_sum_to_one_and_a_constant_stays_constant() {
        for interp in [
            PosInterp::Size,
            PosInterp::OffsetScale,
            PosInterp::SizeAntialias,
        ] {
            let grid = vec![0.25f32; 5 * 5 * 2];
            let out = resize(&grid, 5, 2, 7, 3, interp);
            assert_eq!(out.len(), 7 * 3 * 2);
            assert!(out.iter().all(|v| (v - 0.25).abs() < 1e-6), "{interp:?}");
        }
    }

    #[test]
    fn the_antialiased_kernel_reproduces_a_linear_ramp_inside_the_grid() {
        // With a = −0.5 (and, upsampling, the plain four taps) cubic convolution reproduces
        // linear functions where no tap is cut; a = −0.75 does not, and PyTorch's exact
        // numbers for both are checked against its own output in `tests/reference.rs`.
        let side = 8;
        let grid: Vec<f32> = (0..side * side)
            .map(|i| (i % side) as f32 * 2.0 + (i / side) as f32)
            .collect();
        let out = resize(&grid, side, 1, 16, 16, PosInterp::SizeAntialias);
        // Output (r, c) samples the input at ((r + 0.5) / 2 − 0.5, (c + 0.5) / 2 − 0.5).
        for r in 4..12 {
            for c in 4..12 {
                let (y, x) = ((r as f64 + 0.5) / 2.0 - 0.5, (c as f64 + 0.5) / 2.0 - 0.5);
                let want = x * 2.0 + y;
                let got = out[r * 16 + c] as f64;
                assert!((got - want).abs() < 1e-5, "({r},{c}): {got} vs {want}");
            }
        }
    }
}
