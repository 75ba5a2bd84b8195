//! EPnP on n ≥ 4 correspondences, the non-minimal solver.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};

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
