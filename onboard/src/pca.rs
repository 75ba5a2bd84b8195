//! Principal components of an object's template descriptors: fitted once when its bank is built,
//! stored in the bank, and applied to the templates and to every crop described against it, so
//! that a wide learned descriptor (384 to 1536 values) is matched in a few dozen.

use nalgebra::{DMatrix, SymmetricEigen};
use x0_kernels::features::DenseDescriptors;

use crate::bank::BankError;

/// The fitted projection: `k` orthonormal directions of the `dim`-wide descriptors, largest
/// variance first, about their mean.
#[derive(Clone, Debug, PartialEq)]
pub struct Pca {
    /// Width of the descriptors projected.
    pub dim: usize,
    /// `dim` values: the mean the directions are about.
    pub mean: Vec<f32>,
    /// `k · dim`, row-major: one direction per row.
    pub basis: Vec<f32>,
}

impl Pca {
    /// The directions kept.
    pub fn k(&self) -> usize {
        self.basis.len() / self.dim.max(1)
    }

    /// The `k` leading components of `rows` (`n · dim`, n ≥ 2). Each direction's sign is set so
    /// that its largest entry is positive, so the same rows always give the same bits.
    pub fn fit(rows: &[f32], dim: usize, k: usize) -> Result<Pca, BankError> {
        let n = rows.len() / dim.max(1);
        if k == 0 || k > dim {
            return Err(BankError::Extract(format!(
                "--pca {k}: expected 1 to {dim} (the descriptor's width)"
            )));
        }
        if n < 2 {
            return Err(BankError::Empty(format!(
                "{n} descriptors: too few to fit {k} principal components"
            )));
        }
        let mut mean = vec![0f64; dim];
        for r in rows.chunks_exact(dim) {
            mean.iter_mut().zip(r).for_each(|(m, &v)| *m += v as f64);
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        // The centred rows as one matrix, so the covariance is one blocked product.
        let x = DMatrix::<f64>::from_fn(n, dim, |i, j| rows[i * dim + j] as f64 - mean[j]);
        let cov = x.tr_mul(&x) / (n - 1) as f64;
        let eig = SymmetricEigen::new(cov);
        let mut order: Vec<usize> = (0..dim).collect();
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        let mut basis = Vec::with_capacity(k * dim);
        for &j in &order[..k] {
            let col = eig.eigenvectors.column(j);
            let top = col
                .iter()
                .fold(0f64, |a, &v| if v.abs() > a.abs() { v } else { a });
            let sign = if top < 0.0 { -1.0 } else { 1.0 };
            basis.extend(col.iter().map(|&v| (v * sign) as f32));
        }
        Ok(Pca {
            dim,
            mean: mean.into_iter().map(|m| m as f32).collect(),
            basis,
        })
    }

    /// One descriptor projected and normalised to unit length (zero stays zero).
    pub fn project_row(&self, row: &[f32], out: &mut [f32]) {
        for (o, b) in out.iter_mut().zip(self.basis.chunks_exact(self.dim)) {
            *o = b
                .iter()
                .zip(row.iter().zip(&self.mean))
                .map(|(b, (v, m))| b * (v - m))
                .sum();
        }
        let norm = out.iter().map(|v| v * v).sum::<f32>().sqrt();
        if norm > 0.0 {
            out.iter_mut().for_each(|v| *v /= norm);
        }
    }

    /// `d`'s valid descriptors projected (unit length, `k` wide); invalid ones are zero.
    pub fn project(&self, d: &DenseDescriptors) -> DenseDescriptors {
        let k = self.k();
        let mut desc = vec![0f32; d.valid.len() * k];
        for (i, _) in d.valid.iter().enumerate().filter(|(_, v)| **v) {
            let row = &d.desc[i * self.dim..(i + 1) * self.dim];
            self.project_row(row, &mut desc[i * k..(i + 1) * k]);
        }
        DenseDescriptors {
            grid_w: d.grid_w,
            grid_h: d.grid_h,
            stride: d.stride,
            desc,
            valid: d.valid.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rows spread mostly along (1, 1, 0, 0)/√2, less along (0, 0, 1, 0), hardly at all on the
    /// rest, about the mean (2, 0, 0, 0.25).
    fn rows() -> Vec<f32> {
        let mut rng = x0_core::rng::Rng::new(7);
        let mut out = Vec::new();
        for _ in 0..2000 {
            let (a, b, c) = (
                rng.normal() * 3.0,
                rng.normal() * 1.0,
                rng.normal() as f32 * 0.01,
            );
            let a = a as f32 / 2f32.sqrt();
            out.extend([2.0 + a + c, a - c, b as f32, 0.25 + c]);
        }
        out
    }

    #[test]
    fn the_leading_directions_come_first_with_a_fixed_sign() {
        let p = Pca::fit(&rows(), 4, 2).unwrap();
        assert_eq!((p.dim, p.k()), (4, 2));
        let h = 1.0 / 2f32.sqrt();
        for (got, want) in p.basis.iter().zip([h, h, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]) {
            assert!((got - want).abs() < 0.03, "{:?}", p.basis);
        }
        for (got, want) in p.mean.iter().zip([2.0, 0.0, 0.0, 0.25]) {
            assert!((got - want).abs() < 0.3, "{:?}", p.mean);
        }
        assert_eq!(
            p,
            Pca::fit(&rows(), 4, 2).unwrap(),
            "the same bits every time"
        );
    }

    #[test]
    fn projected_descriptors_are_unit_and_invalid_ones_stay_zero() {
        let p = Pca::fit(&rows(), 4, 2).unwrap();
        let d = DenseDescriptors {
            grid_w: 3,
            grid_h: 1,
            stride: 7,
            desc: vec![
                5.0, 3.0, 0.0, 0.25, 9.0, 9.0, 9.0, 9.0, 2.0, 0.0, -2.0, 0.25,
            ],
            valid: vec![true, false, true],
        };
        let q = p.project(&d);
        assert_eq!(
            (q.grid_w, q.stride, q.valid.clone()),
            (3, 7, d.valid.clone())
        );
        assert_eq!(q.desc.len(), 6);
        // (5, 3, 0, .25) − mean lies along the first direction; (2, 0, −2, .25) − mean
        // along minus the second (without the mean, 0.58 of it would be along the first).
        assert!(
            (q.desc[0] - 1.0).abs() < 0.01 && q.desc[1].abs() < 0.05,
            "{q:?}"
        );
        assert_eq!(&q.desc[2..4], &[0.0, 0.0]);
        assert!(
            q.desc[4].abs() < 0.1 && (q.desc[5] + 1.0).abs() < 0.01,
            "{q:?}"
        );
    }

    #[test]
    fn a_width_out_of_range_or_too_few_rows_is_an_error() {
        let e = Pca::fit(&rows(), 4, 5).unwrap_err().to_string();
        assert!(e.contains("1 to 4"), "{e}");
        assert!(Pca::fit(&rows(), 4, 0).is_err());
        assert!(Pca::fit(&[1.0, 2.0, 3.0, 4.0], 4, 2).is_err());
    }
}
