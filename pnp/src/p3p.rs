//! The minimal solver: Lambda Twist P3P and the polynomial roots it needs.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};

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

#[cfg(test)]
mod tests {
    //! The polynomial roots and the depth and pose steps of P3P, each on its own; the solver as
    //! a whole is tested in `pnp/tests/solvers.rs`.
    use super::*;
    use x0_core::geom::{axis_angle, rotation_angle_between};

    fn sorted(mut v: Vec<f64>) -> Vec<f64> {
        v.sort_by(f64::total_cmp);
        v
    }

    fn assert_roots(got: Vec<f64>, want: &[f64]) {
        let got = sorted(got);
        assert_eq!(got.len(), want.len(), "{got:?} against {want:?}");
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-9, "{got:?} against {want:?}");
        }
    }

    #[test]
    fn quadratic_roots_of_each_kind() {
        assert_roots(quadratic_real_roots(1.0, -3.0, 2.0), &[1.0, 2.0]);
        assert_roots(quadratic_real_roots(-2.0, 2.0, 4.0), &[-1.0, 2.0]);
        assert_roots(quadratic_real_roots(1.0, 2.0, 1.0), &[-1.0, -1.0]);
        assert_roots(quadratic_real_roots(1.0, -3.0, 0.0), &[0.0, 3.0]);
        assert_roots(quadratic_real_roots(1.0, 0.0, -4.0), &[-2.0, 2.0]);
        assert_roots(quadratic_real_roots(1.0, 0.0, 1.0), &[]);
        // Degree one, and nothing at all.
        assert_roots(quadratic_real_roots(0.0, 2.0, -4.0), &[2.0]);
        assert_roots(quadratic_real_roots(1e-20, 2.0, -4.0), &[2.0]);
        assert_roots(quadratic_real_roots(0.0, 0.0, 3.0), &[]);
    }

    #[test]
    fn cubic_roots_three_real_one_real_and_lower_degree() {
        // 2 (x − 1)(x − 2)(x − 3).
        assert_roots(cubic_real_roots(2.0, -12.0, 22.0, -12.0), &[1.0, 2.0, 3.0]);
        // (x + 2)(x² − 2x + 5): one real root.
        assert_roots(cubic_real_roots(1.0, 0.0, 1.0, 10.0), &[-2.0]);
        // −(x − 4)(x² + 1), the other sign of r.
        assert_roots(cubic_real_roots(-1.0, 4.0, -1.0, 4.0), &[4.0]);
        // x³ − 8 = 0 with b = c = 0 beside a nonzero constant.
        assert_roots(cubic_real_roots(1.0, 0.0, 0.0, -8.0), &[2.0]);
        // Wide-spread roots, polished: (x − 0.001)(x − 1)(x − 1000).
        let (a, b, c) = (0.001, 1.0, 1000.0);
        let got = cubic_real_roots(1.0, -(a + b + c), a * b + a * c + b * c, -a * b * c);
        let got = sorted(got);
        assert_eq!(got.len(), 3);
        for (g, w) in got.iter().zip([a, b, c]) {
            assert!((g - w).abs() < 1e-9 * w.max(1.0), "{got:?}");
        }
        // A vanishing cubic term falls back to the quadratic; all-zero has no roots.
        assert_roots(cubic_real_roots(1e-20, 1.0, -3.0, 2.0), &[1.0, 2.0]);
        assert_roots(cubic_real_roots(0.0, 0.0, 0.0, 0.0), &[]);
    }

    /// A triangle seen from the camera: object points, unit bearings, true depths and pose.
    struct Triangle {
        x: [Vector3<f64>; 3],
        y: [Vector3<f64>; 3],
        depths: [f64; 3],
        r: Matrix3<f64>,
        t: Vector3<f64>,
    }

    fn triangle() -> Triangle {
        let x = [
            Vector3::new(0.05, -0.02, 0.01),
            Vector3::new(-0.04, 0.06, -0.03),
            Vector3::new(0.01, 0.03, 0.07),
        ];
        let r = axis_angle(Vector3::new(0.3, -0.5, 0.8).normalize(), 0.9);
        let t = Vector3::new(0.05, -0.03, 0.8);
        let c = x.map(|p| r * p + t);
        Triangle {
            x,
            y: c.map(|p| p.normalize()),
            depths: c.map(|p| p.norm()),
            r,
            t,
        }
    }

    fn distance_terms(x: &[Vector3<f64>; 3], y: &[Vector3<f64>; 3]) -> ([f64; 3], [f64; 3]) {
        let a = [
            (x[0] - x[1]).norm_squared(),
            (x[0] - x[2]).norm_squared(),
            (x[1] - x[2]).norm_squared(),
        ];
        let b = [
            -2.0 * y[0].dot(&y[1]),
            -2.0 * y[0].dot(&y[2]),
            -2.0 * y[1].dot(&y[2]),
        ];
        (a, b)
    }

    #[test]
    fn depth_refinement_converges_to_the_distances_and_keeps_exact_depths() {
        let Triangle {
            x, y, depths: l, ..
        } = triangle();
        let (a, b) = distance_terms(&x, &y);
        let exact = refine_depths(l, a, b);
        for k in 0..3 {
            assert!((exact[k] - l[k]).abs() < 1e-12, "{exact:?} against {l:?}");
        }
        let start = [l[0] * 1.02, l[1] * 0.98, l[2] * 1.01];
        let got = refine_depths(start, a, b);
        for k in 0..3 {
            assert!((got[k] - l[k]).abs() < 1e-9, "{got:?} against {l:?}");
        }
    }

    #[test]
    fn the_pose_from_exact_depths_is_the_true_pose() {
        let Triangle {
            x,
            y,
            depths: l,
            r,
            t,
        } = triangle();
        let (re, te) = pose_from_depths(&y, &x, l).expect("a pose");
        assert!(rotation_angle_between(&re, &r) < 1e-9);
        assert!((te - t).norm() < 1e-9);
        // Depths that no rigid motion explains are pulled onto a rotation, not returned raw.
        let (rw, _) = pose_from_depths(&y, &x, [l[0], l[1] * 1.3, l[2]]).expect("a pose");
        assert!((rw.determinant() - 1.0).abs() < 1e-9);
        assert!((rw.transpose() * rw - Matrix3::identity()).norm() < 1e-9);
    }

    #[test]
    fn p3p_finds_the_true_pose_of_the_triangle() {
        let Triangle { x, y, r, t, .. } = triangle();
        let sols = p3p(&y, &x);
        assert!(
            !sols.is_empty() && sols.len() <= 4,
            "{} solutions",
            sols.len()
        );
        let best = sols
            .iter()
            .map(|(rs, ts)| rotation_angle_between(rs, &r) + (ts - t).norm())
            .fold(f64::MAX, f64::min);
        assert!(best < 1e-9, "best {best}");
        // Repeated points have no pose.
        assert!(p3p(&[y[0], y[0], y[2]], &[x[0], x[0], x[2]]).is_empty());
    }
}
