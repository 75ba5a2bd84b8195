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
    // Barycentric coordinates of every point: along each axis, in units of its control point.
    let alphas: Vec<Vec<f64>> = x.iter().map(|p| frame.alphas(p)).collect();
    let space = NullSpace::new(normal_matrix(&alphas, y), &frame.ctrl);
    // N = 1 (the smallest eigenvector, scaled to the control-point distances) and N = 2..nc
    // through Gauss–Newton on the betas from the N = 1 start, keeping the best by residual.
    let mut best: Option<Fit> = None;
    for nb in 1..=frame.ctrl.len() {
        let ctrl = space.ctrl_of(&space.betas(nb));
        let Some(fit) = fit_pose(x, y, &alphas, ctrl) else {
            continue;
        };
        if best.as_ref().is_none_or(|b| fit.err < b.err) {
            best = Some(fit);
        }
    }
    best.map(|b| (b.r, b.t))
}

/// MᵀM of EPnP's system M v = 0, v the 3·nc camera-frame control point coordinates.
fn normal_matrix(alphas: &[Vec<f64>], y: &[Vector3<f64>]) -> DMatrix<f64> {
    let nc = alphas[0].len();
    let mut mtm = DMatrix::<f64>::zeros(3 * nc, 3 * nc);
    for (a, yi) in alphas.iter().zip(y) {
        let (u, v) = (yi[0] / yi[2], yi[1] / yi[2]);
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
    mtm
}

/// The nc eigenvectors of MᵀM of the smallest eigenvalues, and the control points' distances
/// that fix their combination.
struct NullSpace {
    /// The eigenvectors, smallest eigenvalue first.
    vk: Vec<DVector<f64>>,
    /// Every pair of control points.
    pairs: Vec<(usize, usize)>,
    /// The squared object-frame distance of each pair.
    dist_w: Vec<f64>,
}

impl NullSpace {
    fn new(mtm: DMatrix<f64>, ctrl: &[Vector3<f64>]) -> Self {
        let nc = ctrl.len();
        let e = SymmetricEigen::new(mtm);
        let mut order: Vec<usize> = (0..3 * nc).collect();
        order.sort_by(|&a, &b| e.eigenvalues[a].total_cmp(&e.eigenvalues[b]));
        let vk = order
            .iter()
            .take(nc)
            .map(|&k| e.eigenvectors.column(k).into_owned())
            .collect();
        let pairs: Vec<(usize, usize)> = (0..nc)
            .flat_map(|a| (a + 1..nc).map(move |b| (a, b)))
            .collect();
        let dist_w = pairs
            .iter()
            .map(|&(a, b)| (ctrl[a] - ctrl[b]).norm_squared())
            .collect();
        NullSpace { vk, pairs, dist_w }
    }

    /// Camera-frame control points of the combination `betas` of the first eigenvectors.
    fn ctrl_of(&self, betas: &[f64]) -> Vec<Vector3<f64>> {
        let nc = self.vk.len();
        let mut c = vec![Vector3::zeros(); nc];
        for (b, v) in betas.iter().zip(&self.vk) {
            for (j, cj) in c.iter_mut().enumerate() {
                *cj += Vector3::new(v[3 * j], v[3 * j + 1], v[3 * j + 2]) * *b;
            }
        }
        c
    }

    /// The `nb` betas: the N = 1 closed form, then Gauss–Newton on
    /// Σ (|c_a − c_b|² − d_ab²)² from it when `nb` > 1.
    fn betas(&self, nb: usize) -> Vec<f64> {
        let mut betas = vec![0.0; nb];
        let c = self.ctrl_of(&[1.0]);
        let (mut num, mut den) = (0.0, 0.0);
        for (k, &(a, b)) in self.pairs.iter().enumerate() {
            let dc = (c[a] - c[b]).norm();
            num += dc * self.dist_w[k].sqrt();
            den += dc * dc;
        }
        betas[0] = if den > 0.0 { num / den } else { 1.0 };
        for _ in 0..if nb == 1 { 0 } else { 10 } {
            let Some(step) = self.gauss_newton_step(&betas) else {
                break;
            };
            for p in 0..nb {
                betas[p] -= step[p];
            }
        }
        betas
    }

    fn gauss_newton_step(&self, betas: &[f64]) -> Option<DVector<f64>> {
        let nb = betas.len();
        let c = self.ctrl_of(betas);
        let mut jtj = DMatrix::<f64>::zeros(nb, nb);
        let mut jtr = DVector::<f64>::zeros(nb);
        for (k, &(a, b)) in self.pairs.iter().enumerate() {
            let dc = c[a] - c[b];
            let r = dc.norm_squared() - self.dist_w[k];
            let jrow: Vec<f64> = self.vk[..nb]
                .iter()
                .map(|v| {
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
        jtj.lu().solve(&jtr)
    }
}

/// A pose with its squared reprojection error on the normalised image plane.
struct Fit {
    err: f64,
    r: Matrix3<f64>,
    t: Vector3<f64>,
}

/// The pose that carries the object points to the camera-frame points of control points `c`
/// (turned in front of the camera if most lay behind it), and its reprojection error.
fn fit_pose(
    x: &[Vector3<f64>],
    y: &[Vector3<f64>],
    alphas: &[Vec<f64>],
    mut c: Vec<Vector3<f64>>,
) -> Option<Fit> {
    let cam_of = |c: &[Vector3<f64>]| -> Vec<Vector3<f64>> {
        alphas
            .iter()
            .map(|a| c.iter().zip(a).map(|(cj, aj)| cj * *aj).sum())
            .collect()
    };
    if cam_of(&c).iter().filter(|p| p.z < 0.0).count() * 2 > x.len() {
        for v in &mut c {
            *v = -*v;
        }
    }
    let (r, t) = absolute_orientation(x, &cam_of(&c))?;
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
    Some(Fit { err, r, t })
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
