//! PnP + RANSAC without OpenCV: Lambda Twist P3P (Persson & Nordberg, ECCV 2018) as the
//! minimal solver, EPnP (Lepetit et al., IJCV 2009) for non-minimal fits, MSAC (truncated
//! quadratic) scoring, adaptive termination, local optimisation of every new best model and a
//! final Levenberg–Marquardt polish on the inliers.
//!
//! Conventions: `K` is row-major, pixel coordinates are the image's (pixel centres at +0.5 are
//! the caller's business: 2D points are used as given), poses are object-to-camera
//! `x_cam = R·X + t`. Degenerate or non-finite solutions are dropped, never returned.

use nalgebra::{Matrix3, Matrix6, SymmetricEigen, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use x0_core::rng::Rng;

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

/// Minimal solver: up to four poses from three bearing vectors (unit, camera frame) and their
/// object points.
pub fn p3p(y: &[Vector3<f64>; 3], x: &[Vector3<f64>; 3]) -> Vec<(Matrix3<f64>, Vector3<f64>)> {
    let b12 = -2.0 * y[0].dot(&y[1]);
    let b13 = -2.0 * y[0].dot(&y[2]);
    let b23 = -2.0 * y[1].dot(&y[2]);
    let d12 = x[0] - x[1];
    let d13 = x[0] - x[2];
    let d23 = x[1] - x[2];
    let (a12, a13, a23) = (d12.norm_squared(), d13.norm_squared(), d23.norm_squared());
    let cross = d12.cross(&d13);
    if cross.norm_squared() < 1e-18 * a12 * a13 || a12 < 1e-24 || a13 < 1e-24 || a23 < 1e-24 {
        return Vec::new(); // collinear or repeated points
    }
    let m12 = Matrix3::new(1.0, b12 / 2.0, 0.0, b12 / 2.0, 1.0, 0.0, 0.0, 0.0, 0.0);
    let m13 = Matrix3::new(1.0, 0.0, b13 / 2.0, 0.0, 0.0, 0.0, b13 / 2.0, 0.0, 1.0);
    let m23 = Matrix3::new(0.0, 0.0, 0.0, 0.0, 1.0, b23 / 2.0, 0.0, b23 / 2.0, 1.0);
    let d1 = m12 * a23 - m23 * a12;
    let d2 = m13 * a23 - m23 * a13;
    // det(D1 + γ D2) = c3 γ³ + c2 γ² + c1 γ + c0.
    let adj = |m: &Matrix3<f64>| -> Matrix3<f64> {
        Matrix3::from_fn(|i, j| {
            let (r0, r1) = ((j + 1) % 3, (j + 2) % 3);
            let (c0, c1) = ((i + 1) % 3, (i + 2) % 3);
            m[(r0, c0)] * m[(r1, c1)] - m[(r0, c1)] * m[(r1, c0)]
        })
    };
    let c3 = d2.determinant();
    let c2 = (d1 * adj(&d2)).trace();
    let c1 = (adj(&d1) * d2).trace();
    let c0 = d1.determinant();
    let mut roots = cubic_real_roots(c3, c2, c1, c0);
    roots.sort_by(|a, b| b.abs().total_cmp(&a.abs()));
    let mut out = Vec::new();
    for gamma in roots {
        let d0 = d1 + d2 * gamma;
        let eig = SymmetricEigen::new(d0);
        // The eigenvalue nearest zero is the null direction; the other two must differ in sign.
        let mut idx = [0usize, 1, 2];
        idx.sort_by(|&a, &b| {
            eig.eigenvalues[a]
                .abs()
                .total_cmp(&eig.eigenvalues[b].abs())
        });
        let (i1, i2) = (idx[2], idx[1]);
        let (s1, s2) = (eig.eigenvalues[i1], eig.eigenvalues[i2]);
        if s1 * s2 >= 0.0 {
            continue;
        }
        let (e1, e2) = (eig.eigenvectors.column(i1), eig.eigenvectors.column(i2));
        let s = (-s2 / s1).sqrt();
        for sign in [1.0, -1.0] {
            // σ1 (e1ᵀΛ)² + σ2 (e2ᵀΛ)² = 0 ⇒ e1ᵀΛ = ±s e2ᵀΛ: Λ lies on one of two planes.
            let n = e1 - e2 * (sign * s);
            let n = Vector3::new(n[0], n[1], n[2]);
            // λ1 = w0 λ2 + w1 λ3 (n[0] is the largest component for non-degenerate input).
            if n[0].abs() < 1e-12 {
                continue;
            }
            let (w0, w1) = (-n[1] / n[0], -n[2] / n[0]);
            // Λᵀ D2 Λ = 0 with Λ = (w0 τ + w1, τ, 1) λ3: a quadratic in τ = λ2 / λ3.
            let l = |tau: f64| Vector3::new(w0 * tau + w1, tau, 1.0);
            let f = |tau: f64| {
                let v = l(tau);
                (v.transpose() * d2 * v)[(0, 0)]
            };
            let (f0, f1, fm) = (f(0.0), f(1.0), f(-1.0));
            let qa = (f1 + fm) / 2.0 - f0;
            let qb = (f1 - fm) / 2.0;
            let qc = f0;
            for tau in quadratic_real_roots(qa, qb, qc) {
                if tau <= 0.0 {
                    continue;
                }
                let q = tau * tau + b23 * tau + 1.0;
                if q <= 0.0 {
                    continue;
                }
                let l3 = (a23 / q).sqrt();
                let l2 = tau * l3;
                let l1 = w0 * l2 + w1 * l3;
                if !(l1 > 0.0 && l2 > 0.0 && l3 > 0.0) {
                    continue;
                }
                let lam = refine_depths([l1, l2, l3], [a12, a13, a23], [b12, b13, b23]);
                if let Some(p) = pose_from_depths(y, x, lam) {
                    out.push(p);
                }
            }
        }
        if !out.is_empty() {
            break;
        }
    }
    out
}

/// Gauss–Newton on the three distance equations λi² + λj² + bij λi λj = aij.
fn refine_depths(mut l: [f64; 3], a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    for _ in 0..5 {
        let r = Vector3::new(
            l[0] * l[0] + l[1] * l[1] + b[0] * l[0] * l[1] - a[0],
            l[0] * l[0] + l[2] * l[2] + b[1] * l[0] * l[2] - a[1],
            l[1] * l[1] + l[2] * l[2] + b[2] * l[1] * l[2] - a[2],
        );
        if r.norm() < 1e-14 * (a[0] + a[1] + a[2]) {
            break;
        }
        let j = Matrix3::new(
            2.0 * l[0] + b[0] * l[1],
            2.0 * l[1] + b[0] * l[0],
            0.0,
            2.0 * l[0] + b[1] * l[2],
            0.0,
            2.0 * l[2] + b[1] * l[0],
            0.0,
            2.0 * l[1] + b[2] * l[2],
            2.0 * l[2] + b[2] * l[1],
        );
        let Some(inv) = j.try_inverse() else { break };
        let d = inv * r;
        let next = [l[0] - d[0], l[1] - d[1], l[2] - d[2]];
        if next.iter().any(|v| !v.is_finite() || *v <= 0.0) {
            break;
        }
        l = next;
    }
    l
}

fn pose_from_depths(
    y: &[Vector3<f64>; 3],
    x: &[Vector3<f64>; 3],
    l: [f64; 3],
) -> Option<(Matrix3<f64>, Vector3<f64>)> {
    let c = [y[0] * l[0], y[1] * l[1], y[2] * l[2]];
    let (dx1, dx2) = (x[0] - x[1], x[0] - x[2]);
    let (dc1, dc2) = (c[0] - c[1], c[0] - c[2]);
    let xm = Matrix3::from_columns(&[dx1, dx2, dx1.cross(&dx2)]);
    let cm = Matrix3::from_columns(&[dc1, dc2, dc1.cross(&dc2)]);
    let r = cm * xm.try_inverse()?;
    // Project onto SO(3) (noise makes the distances slightly inconsistent).
    let r = x0_core::geom::nearest_rotation(&r).0;
    let t = c[0] - r * x[0];
    (r.iter().chain(t.iter()).all(|v| v.is_finite()) && (r.determinant() - 1.0).abs() < 1e-6)
        .then_some((r, t))
}

fn quadratic_real_roots(a: f64, b: f64, c: f64) -> Vec<f64> {
    if a.abs() < 1e-14 * (b.abs() + c.abs()).max(1e-300) {
        return if b.abs() > 0.0 { vec![-c / b] } else { vec![] };
    }
    let disc = b * b - 4.0 * a * c;
    if disc < 0.0 {
        return vec![];
    }
    let s = disc.sqrt();
    // Numerically stable form.
    let q = -0.5 * (b + b.signum() * s);
    let mut v = vec![q / a];
    if q.abs() > 0.0 {
        v.push(c / q);
    }
    v
}

/// Real roots of c3 x³ + c2 x² + c1 x + c0 (each polished by Newton steps).
fn cubic_real_roots(c3: f64, c2: f64, c1: f64, c0: f64) -> Vec<f64> {
    let scale = c3.abs().max(c2.abs()).max(c1.abs()).max(c0.abs());
    if scale == 0.0 {
        return vec![];
    }
    if c3.abs() < 1e-12 * scale {
        return quadratic_real_roots(c2, c1, c0);
    }
    let (a, b, c) = (c2 / c3, c1 / c3, c0 / c3);
    let q = (a * a - 3.0 * b) / 9.0;
    let r = (2.0 * a * a * a - 9.0 * a * b + 27.0 * c) / 54.0;
    let mut roots = if r * r < q * q * q {
        let th = (r / (q * q * q).sqrt()).clamp(-1.0, 1.0).acos();
        let m = -2.0 * q.sqrt();
        vec![
            m * (th / 3.0).cos() - a / 3.0,
            m * ((th + std::f64::consts::TAU) / 3.0).cos() - a / 3.0,
            m * ((th - std::f64::consts::TAU) / 3.0).cos() - a / 3.0,
        ]
    } else {
        let big_a = -r.signum() * (r.abs() + (r * r - q * q * q).sqrt()).cbrt();
        let big_b = if big_a != 0.0 { q / big_a } else { 0.0 };
        vec![big_a + big_b - a / 3.0]
    };
    for x in &mut roots {
        for _ in 0..2 {
            let f = ((*x + a) * *x + b) * *x + c;
            let df = (3.0 * *x + 2.0 * a) * *x + b;
            if df.abs() > 1e-300 {
                *x -= f / df;
            }
        }
    }
    roots.retain(|x| x.is_finite());
    roots
}

/// EPnP on n ≥ 4 correspondences (bearing vectors need not be unit: `y = K⁻¹ [u v 1]`).
pub fn epnp(y: &[Vector3<f64>], x: &[Vector3<f64>]) -> Option<(Matrix3<f64>, Vector3<f64>)> {
    let n = x.len();
    if n < 4 || y.len() != n {
        return None;
    }
    // Control points: centroid + principal axes.
    let c0 = x.iter().sum::<Vector3<f64>>() / n as f64;
    let mut cov = Matrix3::zeros();
    for p in x {
        let d = p - c0;
        cov += d * d.transpose();
    }
    let eig = SymmetricEigen::new(cov / n as f64);
    let mut ctrl = [c0; 4];
    for k in 0..3 {
        let s = eig.eigenvalues[k].max(0.0).sqrt().max(1e-9);
        ctrl[k + 1] = c0 + eig.eigenvectors.column(k).into_owned() * s;
    }
    // Barycentric coordinates of every point.
    let basis = Matrix3::from_columns(&[ctrl[1] - c0, ctrl[2] - c0, ctrl[3] - c0]);
    let inv = basis.try_inverse()?;
    let alphas: Vec<[f64; 4]> = x
        .iter()
        .map(|p| {
            let a = inv * (p - c0);
            [1.0 - a[0] - a[1] - a[2], a[0], a[1], a[2]]
        })
        .collect();
    // M v = 0 with v the 12 camera-frame control point coordinates; MᵀM accumulated directly.
    let mut mtm = nalgebra::SMatrix::<f64, 12, 12>::zeros();
    for (i, a) in alphas.iter().enumerate() {
        let (u, v) = (y[i][0] / y[i][2], y[i][1] / y[i][2]);
        let mut r1 = nalgebra::SVector::<f64, 12>::zeros();
        let mut r2 = nalgebra::SVector::<f64, 12>::zeros();
        for j in 0..4 {
            r1[3 * j] = a[j];
            r1[3 * j + 2] = -a[j] * u;
            r2[3 * j + 1] = a[j];
            r2[3 * j + 2] = -a[j] * v;
        }
        mtm += r1 * r1.transpose() + r2 * r2.transpose();
    }
    let e = SymmetricEigen::new(mtm);
    let mut order: Vec<usize> = (0..12).collect();
    order.sort_by(|&a, &b| e.eigenvalues[a].total_cmp(&e.eigenvalues[b]));
    let mut best: Option<(f64, Matrix3<f64>, Vector3<f64>)> = None;
    // N = 1 (the smallest eigenvector, scaled to the control-point distances) and N = 2..4
    // through Gauss–Newton on the betas from the N = 1 start, keeping the best by residual.
    let vk: Vec<nalgebra::SVector<f64, 12>> = order
        .iter()
        .take(4)
        .map(|&k| e.eigenvectors.column(k).into_owned())
        .collect();
    let pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)];
    let dist_w: Vec<f64> = pairs
        .iter()
        .map(|&(a, b)| (ctrl[a] - ctrl[b]).norm_squared())
        .collect();
    for nb in 1..=4usize {
        // Initial betas: N = 1 closed form; others start from it.
        let ctrl_of = |betas: &[f64]| -> [Vector3<f64>; 4] {
            let mut c = [Vector3::zeros(); 4];
            for (b, v) in betas.iter().zip(&vk) {
                for j in 0..4 {
                    c[j] += Vector3::new(v[3 * j], v[3 * j + 1], v[3 * j + 2]) * *b;
                }
            }
            c
        };
        let mut betas = vec![0.0; nb];
        {
            let c = ctrl_of(&[1.0]);
            let (mut num, mut den) = (0.0, 0.0);
            for (k, &(a, b)) in pairs.iter().enumerate() {
                let dc = (c[a] - c[b]).norm();
                num += dc * dist_w[k].sqrt();
                den += dc * dc;
            }
            betas[0] = if den > 0.0 { num / den } else { 1.0 };
        }
        // Gauss–Newton on Σ (|c_a − c_b|² − d_ab²)².
        for _ in 0..if nb == 1 { 0 } else { 10 } {
            let c = ctrl_of(&betas);
            let mut jtj = nalgebra::DMatrix::<f64>::zeros(nb, nb);
            let mut jtr = nalgebra::DVector::<f64>::zeros(nb);
            for (k, &(a, b)) in pairs.iter().enumerate() {
                let dc = c[a] - c[b];
                let r = dc.norm_squared() - dist_w[k];
                let jrow: Vec<f64> = (0..nb)
                    .map(|m| {
                        let v = &vk[m];
                        let dv = Vector3::new(
                            v[3 * a] - v[3 * b],
                            v[3 * a + 1] - v[3 * b + 1],
                            v[3 * a + 2] - v[3 * b + 2],
                        );
                        2.0 * dc.dot(&dv)
                    })
                    .collect();
                for p in 0..nb {
                    jtr[p] += jrow[p] * r;
                    for q in 0..nb {
                        jtj[(p, q)] += jrow[p] * jrow[q];
                    }
                }
            }
            let Some(step) = jtj.lu().solve(&jtr) else {
                break;
            };
            for p in 0..nb {
                betas[p] -= step[p];
            }
        }
        let mut c = ctrl_of(&betas);
        // Points in front: flip the sign if most depths are negative.
        let cam: Vec<Vector3<f64>> = alphas
            .iter()
            .map(|a| c[0] * a[0] + c[1] * a[1] + c[2] * a[2] + c[3] * a[3])
            .collect();
        if cam.iter().filter(|p| p.z < 0.0).count() * 2 > n {
            for v in &mut c {
                *v = -*v;
            }
        }
        let cam: Vec<Vector3<f64>> = alphas
            .iter()
            .map(|a| c[0] * a[0] + c[1] * a[1] + c[2] * a[2] + c[3] * a[3])
            .collect();
        let Some((r, t)) = absolute_orientation(x, &cam) else {
            continue;
        };
        let err: f64 = x
            .iter()
            .zip(y)
            .map(|(p, yy)| {
                let q = r * p + t;
                if q.z <= 0.0 {
                    return 1e6;
                }
                (q.x / q.z - yy[0] / yy[2]).powi(2) + (q.y / q.z - yy[1] / yy[2]).powi(2)
            })
            .sum();
        if best.as_ref().is_none_or(|b| err < b.0) {
            best = Some((err, r, t));
        }
    }
    best.map(|(_, r, t)| (r, t))
}

/// Horn/Umeyama rotation + translation (no scale) with `cam ≈ R·obj + t`.
fn absolute_orientation(
    obj: &[Vector3<f64>],
    cam: &[Vector3<f64>],
) -> Option<(Matrix3<f64>, Vector3<f64>)> {
    let n = obj.len() as f64;
    let (mo, mc) = (
        obj.iter().sum::<Vector3<f64>>() / n,
        cam.iter().sum::<Vector3<f64>>() / n,
    );
    let mut h = Matrix3::zeros();
    for (o, c) in obj.iter().zip(cam) {
        h += (c - mc) * (o - mo).transpose();
    }
    let r = x0_core::geom::nearest_rotation(&h).0;
    let t = mc - r * mo;
    r.iter()
        .chain(t.iter())
        .all(|v| v.is_finite())
        .then_some((r, t))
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
