//! The synthetic problems of `x0 bench pnp` and its success criterion.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use x0_core::rng::Rng;

/// A synthetic PnP problem as in the issue: 640x480, f ≈ 600, an object of 0.1–0.3 m at
/// 0.5–1.5 m, 1 px noise, a fraction of the correspondences replaced by uniform outliers.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SyntheticProblem {
    #[serde(rename = "K")]
    pub k: [f64; 9],
    pub points3d: Vec<[f64; 3]>,
    pub points2d: Vec<[f64; 2]>,
    #[serde(rename = "R_gt")]
    pub r_gt: [f64; 9],
    pub t_gt: [f64; 3],
    pub outlier_ratio: f64,
}

pub fn synthetic_problem(rng: &mut Rng, n: usize, outlier_ratio: f64) -> SyntheticProblem {
    let f = rng.range(570.0, 630.0);
    let (w, h) = (640.0, 480.0);
    let k = [f, 0.0, w / 2.0, 0.0, f, h / 2.0, 0.0, 0.0, 1.0];
    let size = rng.range(0.1, 0.3);
    let r = x0_core::geom::random_rotation(rng);
    loop {
        let depth = rng.range(0.5, 1.5);
        // Object centre somewhere its projection stays in the image.
        let margin = 0.5 * size * f / depth;
        let (u, v) = (rng.range(margin, w - margin), rng.range(margin, h - margin));
        let t = Vector3::new((u - w / 2.0) / f * depth, (v - h / 2.0) / f * depth, depth);
        let mut p3 = Vec::with_capacity(n);
        let mut p2 = Vec::with_capacity(n);
        let n_out = (outlier_ratio * n as f64).round() as usize;
        let mut ok = true;
        for i in 0..n {
            let x = Vector3::new(
                rng.range(-0.5, 0.5) * size,
                rng.range(-0.5, 0.5) * size,
                rng.range(-0.5, 0.5) * size,
            );
            let c = r * x + t;
            if c.z <= 0.05 {
                ok = false;
                break;
            }
            let (pu, pv) = if i < n_out {
                (rng.range(0.0, w), rng.range(0.0, h))
            } else {
                (
                    f * c.x / c.z + w / 2.0 + rng.normal(),
                    f * c.y / c.z + h / 2.0 + rng.normal(),
                )
            };
            p3.push([x.x, x.y, x.z]);
            p2.push([pu, pv]);
        }
        if !ok {
            continue;
        }
        // Shuffle so outliers are not the first rows.
        let mut idx: Vec<usize> = (0..n).collect();
        rng.shuffle(&mut idx);
        return SyntheticProblem {
            k,
            points3d: idx.iter().map(|&i| p3[i]).collect(),
            points2d: idx.iter().map(|&i| p2[i]).collect(),
            r_gt: x0_core::geom::Pose::new(r, t).r_row_major(),
            t_gt: [t.x, t.y, t.z],
            outlier_ratio,
        };
    }
}

/// The success criterion: rotation error < 2° and translation error < 1% of the depth.
pub fn success(p: &SyntheticProblem, r: &Matrix3<f64>, t: &Vector3<f64>) -> bool {
    let rg = Matrix3::from_row_slice(&p.r_gt);
    let tg = Vector3::from_row_slice(&p.t_gt);
    x0_core::geom::rotation_angle_between(r, &rg).to_degrees() < 2.0
        && (t - tg).norm() < 0.01 * tg.z
}
