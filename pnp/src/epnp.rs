//! EPnP on n ≥ 4 correspondences, the non-minimal solver.

use nalgebra::{DMatrix, DVector, Matrix3, SymmetricEigen, Vector3};

/// Below this share of the largest spread, the points' smallest spread is none: they lie on a
/// plane, which fixes only three control points.
const PLANAR: f64 = 1e-10;

/// EPnP on n ≥ 4 correspondences (bearing vectors need not be unit: `y = K⁻¹ [u v 1]`). Four
/// control points (the centroid and the principal axes) in general; three (the centroid and the
/// two in-plane axes) for points on a plane, whose fourth control point nothing would fix.
/// `None` for collinear points.
pub fn epnp(y: &[Vector3<f64>], x: &[Vector3<f64>]) -> Option<(Matrix3<f64>, Vector3<f64>)> {
    let n = x.len();
    if n < 4 || y.len() != n {
        return None;
    }
    let frame = ControlFrame::new(x)?;
    let nc = frame.ctrl.len();
    // Barycentric coordinates of every point: along each axis, in units of its control point.
    let alphas: Vec<Vec<f64>> = x.iter().map(|p| frame.alphas(p)).collect();
    // M v = 0 with v the 3·nc camera-frame control point coordinates; MᵀM accumulated directly.
    let mut mtm = DMatrix::<f64>::zeros(3 * nc, 3 * nc);
    for (i, a) in alphas.iter().enumerate() {
        let (u, v) = (y[i][0] / y[i][2], y[i][1] / y[i][2]);
        let mut r1 = DVector::<f64>::zeros(3 * nc);
        let mut r2 = DVector::<f64>::zeros(3 * nc);
        for j in 0..nc {
            r1[3 * j] = a[j];
            r1[3 * j + 2] = -a[j] * u;
            r2[3 * j + 1] = a[j];
            r2[3 * j + 2] = -a[j] * v;
        }
        mtm += &r1 * r1.transpose() + &r2 * r2.transpose();
    }
    let e = SymmetricEigen::new(mtm);
    let mut order: Vec<usize> = (0..3 * nc).collect();
    order.sort_by(|&a, &b| e.eigenvalues[a].total_cmp(&e.eigenvalues[b]));
    // N = 1 (the smallest eigenvector, scaled to the control-point distances) and N = 2..nc
    // through Gauss–Newton on the betas from the N = 1 start, keeping the best by residual.
    let vk: Vec<DVector<f64>> = order
        .iter()
        .take(nc)
        .map(|&k| e.eigenvectors.column(k).into_owned())
        .collect();
    let pairs: Vec<(usize, usize)> = (0..nc)
        .flat_map(|a| (a + 1..nc).map(move |b| (a, b)))
        .collect();
    let dist_w: Vec<f64> = pairs
        .iter()
        .map(|&(a, b)| (frame.ctrl[a] - frame.ctrl[b]).norm_squared())
        .collect();
    let mut best: Option<(f64, Matrix3<f64>, Vector3<f64>)> = None;
    for nb in 1..=nc {
        // Initial betas: N = 1 closed form; others start from it.
        let ctrl_of = |betas: &[f64]| -> Vec<Vector3<f64>> {
            let mut c = vec![Vector3::zeros(); nc];
            for (b, v) in betas.iter().zip(&vk) {
                for (j, cj) in c.iter_mut().enumerate() {
                    *cj += Vector3::new(v[3 * j], v[3 * j + 1], v[3 * j + 2]) * *b;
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
            let mut jtj = DMatrix::<f64>::zeros(nb, nb);
            let mut jtr = DVector::<f64>::zeros(nb);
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
        let cam_of = |c: &[Vector3<f64>]| -> Vec<Vector3<f64>> {
            alphas
                .iter()
                .map(|a| c.iter().zip(a).map(|(cj, aj)| cj * *aj).sum())
                .collect()
        };
        // Points in front: flip the sign if most depths are negative.
        if cam_of(&c).iter().filter(|p| p.z < 0.0).count() * 2 > n {
            for v in &mut c {
                *v = -*v;
            }
        }
        let cam = cam_of(&c);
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

/// The control points in the object frame: the centroid, then one along each principal axis
/// the points spread over, at one standard deviation.
struct ControlFrame {
    ctrl: Vec<Vector3<f64>>,
    /// Unit principal axes, one per control point after the centroid.
    axes: Vec<Vector3<f64>>,
    /// Standard deviation along each axis.
    scales: Vec<f64>,
}

impl ControlFrame {
    /// `None` when the points spread along fewer than two axes (collinear or all equal).
    fn new(x: &[Vector3<f64>]) -> Option<Self> {
        let n = x.len() as f64;
        let c0 = x.iter().sum::<Vector3<f64>>() / n;
        let mut cov = Matrix3::zeros();
        for p in x {
            let d = p - c0;
            cov += d * d.transpose();
        }
        let eig = SymmetricEigen::new(cov / n);
        let mut order = [0usize, 1, 2];
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        let largest = eig.eigenvalues[order[0]];
        if !largest.is_finite() || largest <= 0.0 || eig.eigenvalues[order[1]] <= PLANAR * largest {
            return None;
        }
        let kept: Vec<usize> = order
            .into_iter()
            .filter(|&k| eig.eigenvalues[k] > PLANAR * largest)
            .collect();
        let axes: Vec<Vector3<f64>> = kept
            .iter()
            .map(|&k| eig.eigenvectors.column(k).into_owned())
            .collect();
        let scales: Vec<f64> = kept.iter().map(|&k| eig.eigenvalues[k].sqrt()).collect();
        let mut ctrl = vec![c0];
        ctrl.extend(axes.iter().zip(&scales).map(|(a, s)| c0 + a * *s));
        Some(ControlFrame { ctrl, axes, scales })
    }

    /// Weights of the control points that sum to one and give `p` (its part off the kept axes,
    /// none for points on the plane, dropped).
    fn alphas(&self, p: &Vector3<f64>) -> Vec<f64> {
        let d = p - self.ctrl[0];
        let along: Vec<f64> = self
            .axes
            .iter()
            .zip(&self.scales)
            .map(|(a, s)| a.dot(&d) / s)
            .collect();
        let mut w = vec![1.0 - along.iter().sum::<f64>()];
        w.extend(along);
        w
    }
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
