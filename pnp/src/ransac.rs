//! RANSAC over P3P hypotheses: MSAC scoring, adaptive termination, local optimisation and
//! the final Levenberg–Marquardt polish.

use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use x0_core::rng::Rng;

use crate::p3p::p3p;

/// RANSAC settings.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RansacConfig {
    /// Inlier threshold on the reprojection error, pixels.
    pub threshold_px: f64,
    /// Stop when the chance of having missed an all-inlier sample is below 1 − confidence.
    pub confidence: f64,
    pub min_iterations: usize,
    pub max_iterations: usize,
    /// Levenberg–Marquardt iterations of the final polish.
    pub polish_iterations: usize,
    /// Scale (px) of the Cauchy loss of the final polish (None: least squares). It weighs
    /// down the inliers near the threshold, where an outlier that landed close hides.
    pub polish_cauchy_px: Option<f64>,
    pub seed: u64,
}

impl Default for RansacConfig {
    fn default() -> Self {
        RansacConfig {
            threshold_px: 4.0,
            confidence: 0.9999,
            min_iterations: 20,
            max_iterations: 10_000,
            polish_iterations: 25,
            polish_cauchy_px: Some(2.0),
            seed: 0,
        }
    }
}

/// A pose with what supports it.
#[derive(Clone, Debug, PartialEq)]
pub struct PnpResult {
    pub r: Matrix3<f64>,
    pub t: Vector3<f64>,
    pub inliers: Vec<bool>,
    pub num_inliers: usize,
    /// RMS reprojection error over the inliers, pixels.
    pub rms_px: f64,
    pub iterations: usize,
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

fn exp_so3(w: &Vector3<f64>) -> Matrix3<f64> {
    let th = w.norm();
    let k = skew(w);
    if th < 1e-10 {
        return Matrix3::identity() + k;
    }
    Matrix3::identity() + k * (th.sin() / th) + k * k * ((1.0 - th.cos()) / (th * th))
}

/// Camera-frame normalised coordinates of the 2D points and the focal scale for thresholds.
struct Problem<'a> {
    x: &'a [Vector3<f64>],
    /// Normalised image coordinates (K⁻¹ applied), z = 1.
    m: Vec<[f64; 2]>,
    /// Mean focal length: pixel errors = normalised errors × f.
    f: f64,
}

impl Problem<'_> {
    #[inline]
    fn sq_err(&self, r: &Matrix3<f64>, t: &Vector3<f64>, i: usize) -> f64 {
        let p = r * self.x[i] + t;
        if p.z <= 0.0 {
            return f64::INFINITY;
        }
        let iz = 1.0 / p.z;
        let (du, dv) = (p.x * iz - self.m[i][0], p.y * iz - self.m[i][1]);
        (du * du + dv * dv) * self.f * self.f
    }

    /// MSAC score (lower is better) and inlier count.
    fn score(&self, r: &Matrix3<f64>, t: &Vector3<f64>, thr2: f64) -> (f64, usize) {
        let mut s = 0.0;
        let mut n = 0;
        for i in 0..self.x.len() {
            let e = self.sq_err(r, t, i);
            if e < thr2 {
                s += e;
                n += 1;
            } else {
                s += thr2;
            }
        }
        (s, n)
    }

    /// Levenberg–Marquardt on the (truncated) reprojection error of `idx`, left-multiplied
    /// se(3) updates.
    fn refine(
        &self,
        mut r: Matrix3<f64>,
        mut t: Vector3<f64>,
        idx: &[usize],
        iters: usize,
        cauchy_px: Option<f64>,
    ) -> (Matrix3<f64>, Vector3<f64>) {
        // Least squares, or the Cauchy loss s² log(1 + e²/s²) by reweighting.
        let rho = |e2: f64| match cauchy_px {
            Some(s) => s * s * (e2 / (s * s)).ln_1p(),
            None => e2,
        };
        let cost = |r: &Matrix3<f64>, t: &Vector3<f64>| -> f64 {
            idx.iter().map(|&i| rho(self.sq_err(r, t, i))).sum()
        };
        let mut c = cost(&r, &t);
        let mut lambda = 1e-3;
        for _ in 0..iters {
            let mut jtj = Matrix6::<f64>::zeros();
            let mut jtr = Vector6::<f64>::zeros();
            for &i in idx {
                let p = r * self.x[i] + t;
                if p.z <= 0.0 {
                    continue;
                }
                let iz = 1.0 / p.z;
                let (u, v) = (p.x * iz, p.y * iz);
                let (ru, rv) = (u - self.m[i][0], v - self.m[i][1]);
                // d(u, v)/dp, then dp/dξ = [I | −p^] for p ← exp(ξ^) p.
                let du = Vector3::new(iz, 0.0, -u * iz);
                let dv = Vector3::new(0.0, iz, -v * iz);
                let ju = Vector6::new(
                    du.x,
                    du.y,
                    du.z,
                    p.y * du.z - p.z * du.y,
                    p.z * du.x - p.x * du.z,
                    p.x * du.y - p.y * du.x,
                );
                let jv = Vector6::new(
                    dv.x,
                    dv.y,
                    dv.z,
                    p.y * dv.z - p.z * dv.y,
                    p.z * dv.x - p.x * dv.z,
                    p.x * dv.y - p.y * dv.x,
                );
                let w = match cauchy_px {
                    Some(s) => 1.0 / (1.0 + (ru * ru + rv * rv) * self.f * self.f / (s * s)),
                    None => 1.0,
                };
                jtj += w * (ju * ju.transpose() + jv * jv.transpose());
                jtr += w * (ju * ru + jv * rv);
            }
            let mut improved = false;
            for _ in 0..6 {
                let mut a = jtj;
                for k in 0..6 {
                    a[(k, k)] *= 1.0 + lambda;
                    a[(k, k)] += 1e-12;
                }
                let Some(step) = a.cholesky().map(|ch| ch.solve(&(-jtr))) else {
                    lambda *= 10.0;
                    continue;
                };
                let dr = exp_so3(&Vector3::new(step[3], step[4], step[5]));
                let nr = dr * r;
                let nt = dr * t + Vector3::new(step[0], step[1], step[2]);
                let nc = cost(&nr, &nt);
                if nc < c {
                    (r, t, c) = (nr, nt, nc);
                    lambda = (lambda * 0.1).max(1e-9);
                    improved = true;
                    if step.norm() < 1e-12 {
                        return (r, t);
                    }
                    break;
                }
                lambda *= 10.0;
            }
            if !improved {
                break;
            }
        }
        (r, t)
    }
}

/// RANSAC PnP over 2D–3D correspondences. `None` when no pose has at least 4 inliers.
pub fn solve_ransac(
    k: &[f64; 9],
    points3d: &[Vector3<f64>],
    points2d: &[[f64; 2]],
    cfg: &RansacConfig,
) -> Option<PnpResult> {
    let n = points3d.len();
    if n < 4 || points2d.len() != n || k[0] <= 0.0 || k[4] <= 0.0 {
        return None;
    }
    let (fx, fy, cx, cy, skew_k) = (k[0], k[4], k[2], k[5], k[1]);
    let m: Vec<[f64; 2]> = points2d
        .iter()
        .map(|p| {
            let v = (p[1] - cy) / fy;
            [(p[0] - cx - skew_k * v) / fx, v]
        })
        .collect();
    let bearings: Vec<Vector3<f64>> = m
        .iter()
        .map(|p| Vector3::new(p[0], p[1], 1.0).normalize())
        .collect();
    let prob = Problem {
        x: points3d,
        m,
        f: 0.5 * (fx + fy),
    };
    let thr2 = cfg.threshold_px * cfg.threshold_px;
    let mut rng = Rng::new(cfg.seed ^ 0x7e57);
    let mut best: Option<(f64, usize, Matrix3<f64>, Vector3<f64>)> = None;
    let mut needed = cfg.max_iterations;
    let mut it = 0;
    let log_fail = (1.0 - cfg.confidence).max(1e-12).ln();
    while it < needed.max(cfg.min_iterations).min(cfg.max_iterations) {
        it += 1;
        let i0 = (rng.next_u64() % n as u64) as usize;
        let mut i1 = (rng.next_u64() % n as u64) as usize;
        while i1 == i0 {
            i1 = (rng.next_u64() % n as u64) as usize;
        }
        let mut i2 = (rng.next_u64() % n as u64) as usize;
        while i2 == i0 || i2 == i1 {
            i2 = (rng.next_u64() % n as u64) as usize;
        }
        let ys = [bearings[i0], bearings[i1], bearings[i2]];
        let xs = [points3d[i0], points3d[i1], points3d[i2]];
        for (r, t) in p3p(&ys, &xs) {
            let (s, ni) = prob.score(&r, &t, thr2);
            if best.as_ref().is_none_or(|b| s < b.0) {
                // Local optimisation: refine on the inliers, keep it if it scores better.
                let (mut r, mut t, mut s, mut ni) = (r, t, s, ni);
                if ni >= 6 {
                    let idx: Vec<usize> =
                        (0..n).filter(|&i| prob.sq_err(&r, &t, i) < thr2).collect();
                    let (r2, t2) = prob.refine(r, t, &idx, 4, None);
                    let (s2, n2) = prob.score(&r2, &t2, thr2);
                    if s2 < s {
                        (r, t, s, ni) = (r2, t2, s2, n2);
                    }
                }
                best = Some((s, ni, r, t));
                let w = ni as f64 / n as f64;
                let p_good = w * w * w;
                needed = if p_good >= 1.0 - 1e-12 {
                    0
                } else if p_good <= 0.0 {
                    cfg.max_iterations
                } else {
                    ((log_fail / (1.0 - p_good).ln()).ceil() as usize).min(cfg.max_iterations)
                };
            }
        }
    }
    let (_, _, mut r, mut t) = best?;
    // Final polish on the inliers, twice (inliers re-selected after the first).
    for _ in 0..2 {
        let idx: Vec<usize> = (0..n).filter(|&i| prob.sq_err(&r, &t, i) < thr2).collect();
        if idx.len() < 4 {
            return None;
        }
        (r, t) = prob.refine(r, t, &idx, cfg.polish_iterations, cfg.polish_cauchy_px);
    }
    let inliers: Vec<bool> = (0..n).map(|i| prob.sq_err(&r, &t, i) < thr2).collect();
    let num_inliers = inliers.iter().filter(|&&b| b).count();
    if num_inliers < 4 || !r.iter().chain(t.iter()).all(|v| v.is_finite()) {
        return None;
    }
    let rms_px = ((0..n)
        .filter(|&i| inliers[i])
        .map(|i| prob.sq_err(&r, &t, i))
        .sum::<f64>()
        / num_inliers as f64)
        .sqrt();
    Some(PnpResult {
        r,
        t,
        inliers,
        num_inliers,
        rms_px,
        iterations: it,
    })
}

#[cfg(test)]
mod tests {
    //! The pieces of RANSAC on their own: the rotation update, the reprojection error and its
    //! MSAC score, and the Levenberg–Marquardt refinement with and without the Cauchy loss.
    use super::*;
    use x0_core::geom::{axis_angle, rotation_angle_between};

    #[test]
    fn skew_is_the_cross_product_and_exp_the_rotation_about_the_axis() {
        let (v, u) = (Vector3::new(0.3, -1.2, 2.0), Vector3::new(-0.7, 0.4, 1.1));
        assert!((skew(&v) * u - v.cross(&u)).norm() < 1e-15);
        let axis = Vector3::new(1.0, 2.0, -2.0).normalize();
        for angle in [0.3, 1.2, 3.0] {
            let got = exp_so3(&(axis * angle));
            assert!(
                (got - axis_angle(axis, angle)).norm() < 1e-12,
                "angle {angle}"
            );
        }
        // Below 1e-10 rad, the first-order update.
        let w = Vector3::new(1e-12, -2e-12, 3e-12);
        assert_eq!(exp_so3(&w), Matrix3::identity() + skew(&w));
    }

    /// Eight points, a pose, and their exact normalised projections at f = 600.
    struct Fixture {
        x: Vec<Vector3<f64>>,
        r: Matrix3<f64>,
        t: Vector3<f64>,
        m: Vec<[f64; 2]>,
    }

    fn fixture() -> Fixture {
        let x: Vec<Vector3<f64>> = (0..8)
            .map(|i| {
                let a = i as f64;
                Vector3::new(
                    0.08 * (1.3 * a).sin(),
                    0.06 * (0.7 * a + 1.0).cos(),
                    0.05 * (2.1 * a).sin(),
                )
            })
            .collect();
        let r = axis_angle(Vector3::new(0.2, 1.0, -0.4), 0.7);
        let t = Vector3::new(0.04, -0.02, 0.9);
        let m = x
            .iter()
            .map(|p| {
                let c = r * p + t;
                [c.x / c.z, c.y / c.z]
            })
            .collect();
        Fixture { x, r, t, m }
    }

    fn problem(f: &Fixture) -> Problem<'_> {
        Problem {
            x: &f.x,
            m: f.m.clone(),
            f: 600.0,
        }
    }

    #[test]
    fn the_reprojection_error_is_in_squared_pixels_and_infinite_behind_the_camera() {
        let fx = fixture();
        let p = problem(&fx);
        for i in 0..8 {
            assert!(p.sq_err(&fx.r, &fx.t, i) < 1e-20);
            // A sideways shift δ moves point i by δ f / z pixels.
            let (dx, dy) = (0.002, -0.001);
            let z = (fx.r * fx.x[i] + fx.t).z;
            let want = (dx * dx + dy * dy) * 600.0 * 600.0 / (z * z);
            let got = p.sq_err(&fx.r, &(fx.t + Vector3::new(dx, 0.0, 0.0)), i)
                + p.sq_err(&fx.r, &(fx.t + Vector3::new(0.0, dy, 0.0)), i);
            assert!(
                (got - want).abs() < 1e-9 * want,
                "point {i}: {got} against {want}"
            );
        }
        let behind = Vector3::new(0.0, 0.0, -2.0);
        assert_eq!(p.sq_err(&fx.r, &behind, 0), f64::INFINITY);
    }

    #[test]
    fn the_msac_score_truncates_at_the_threshold() {
        let fx = fixture();
        let mut p = problem(&fx);
        // Points 0, 1, 2 off by 1, 3 and 5 px; the threshold 4 px (16 px²).
        for (i, px) in [(0, 1.0), (1, 3.0), (2, 5.0)] {
            p.m[i][0] += px / 600.0;
        }
        let (s, n) = p.score(&fx.r, &fx.t, 16.0);
        assert!((s - (1.0 + 9.0 + 16.0)).abs() < 1e-6, "score {s}");
        assert_eq!(n, 7);
        // An error just past the threshold is not an inlier.
        let (_, n9) = p.score(&fx.r, &fx.t, 9.0 - 1e-9);
        assert_eq!(n9, 6);
    }

    #[test]
    fn refinement_converges_as_gauss_newton_and_stops_at_the_minimum_of_its_loss() {
        let fx = fixture();
        let all: Vec<usize> = (0..8).collect();
        let start_r = axis_angle(Vector3::new(1.0, 0.0, 1.0), 0.02) * fx.r;
        let start_t = fx.t + Vector3::new(0.004, -0.003, 0.01);
        // Quadratic convergence, which only the exact Jacobian gives: the error 6e-3, 6e-4,
        // 5e-6 rad after one, two and three steps, and five reach the pose to 1e-12.
        let (r, t) = problem(&fx).refine(start_r, start_t, &all, 5, None);
        assert!(
            (r - fx.r).norm() < 1e-12,
            "rotation {:e}",
            (r - fx.r).norm()
        );
        assert!(
            (t - fx.t).norm() < 1e-12,
            "translation {:e}",
            (t - fx.t).norm()
        );
        // The Cauchy loss at 3 px, points a few pixels off and one outlier: where it stops, no
        // small move along any of the six directions lowers that loss.
        let mut q = problem(&fx);
        for (i, (du, dv)) in [(1.5, -0.8), (-2.0, 1.1), (0.7, 2.2), (25.0, -10.0)]
            .into_iter()
            .enumerate()
        {
            q.m[i][0] += du / 600.0;
            q.m[i][1] += dv / 600.0;
        }
        let cost = |r: &Matrix3<f64>, t: &Vector3<f64>| -> f64 {
            all.iter()
                .map(|&i| 9.0 * (q.sq_err(r, t, i) / 9.0).ln_1p())
                .sum()
        };
        let (r, t) = q.refine(start_r, start_t, &all, 50, Some(3.0));
        let c = cost(&r, &t);
        for k in 0..6 {
            for eps in [1e-6, -1e-6] {
                let mut e = Vector3::zeros();
                e[k % 3] = eps;
                let (rm, tm) = if k < 3 {
                    (exp_so3(&e) * r, t)
                } else {
                    (r, t + e)
                };
                let moved = cost(&rm, &tm);
                assert!(
                    moved > c - 1e-9 * c,
                    "direction {k} ({eps}): {moved} below {c}"
                );
            }
        }
    }

    #[test]
    fn refinement_reaches_the_pose_and_the_cauchy_loss_resists_an_outlier() {
        let fx = fixture();
        let start_r = axis_angle(Vector3::new(1.0, 0.0, 1.0), 0.05) * fx.r;
        let start_t = fx.t + Vector3::new(0.01, -0.008, 0.03);
        let all: Vec<usize> = (0..8).collect();
        let p = problem(&fx);
        for cauchy in [None, Some(2.0)] {
            let (r, t) = p.refine(start_r, start_t, &all, 25, cauchy);
            assert!(rotation_angle_between(&r, &fx.r) < 1e-7, "{cauchy:?}");
            assert!((t - fx.t).norm() < 1e-7, "{cauchy:?}");
        }
        // No iterations: the start comes back.
        assert_eq!(
            p.refine(start_r, start_t, &all, 0, None),
            (start_r, start_t)
        );
        // Point 3 moved 30 px: least squares spreads it over the pose, the Cauchy loss hardly.
        let mut q = problem(&fx);
        q.m[3][0] += 30.0 / 600.0;
        let err = |(r, t): (Matrix3<f64>, Vector3<f64>)| {
            rotation_angle_between(&r, &fx.r).to_degrees() + (t - fx.t).norm() * 1e3
        };
        let ls = err(q.refine(start_r, start_t, &all, 25, None));
        let cauchy = err(q.refine(start_r, start_t, &all, 25, Some(2.0)));
        assert!(
            cauchy < 0.2 * ls,
            "Cauchy {cauchy} against least squares {ls}"
        );
    }
}
