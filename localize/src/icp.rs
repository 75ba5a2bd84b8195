//! Depth ICP: a candidate pose moved so that the model's visible surface meets the points the
//! crop's depth measures. Retrieval and PnP propose rotations 20–45° off when the test
//! lighting or a small crop defeats the descriptors; the silhouette and colour gradients of
//! the refinement barely pull such a pose in, but the measured surface does, for any shape
//! that is not a sphere. Point-to-point ICP in the camera frame: the observed points
//! (back-projected crop pixels inside the mask) each take the nearest visible model point
//! (Gaussian centres the render sees at the current pose), pairs farther than a trimmed
//! threshold are dropped, and the rigid motion solves Kabsch's problem. Visibility is
//! recomputed from a fresh render every few steps.

use crate::coarse::{kpose, to_na};
use crate::refine::Target;
use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use x0_kernels::engine::{Engine, Model};
use x0_kernels::splat::{Gaussians, Pose};

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IcpConfig {
    /// Renders (visibility updates), each followed by `steps` ICP steps.
    pub rounds: usize,
    pub steps: usize,
    /// At most this many observed points and model points take part (evenly subsampled).
    pub max_observed: usize,
    pub max_model: usize,
    /// Pairs farther than this fraction of the object's diameter never count.
    pub max_pair_rel: f64,
}

impl Default for IcpConfig {
    fn default() -> Self {
        IcpConfig {
            rounds: 3,
            steps: 5,
            max_observed: 500,
            max_model: 2500,
            max_pair_rel: 0.25,
        }
    }
}

/// Gaussians this opaque or more stand for the surface.
const MIN_OPACITY_LOGIT: f32 = 0.0;

/// A measured point (camera frame, mm) with the surface normal the depth around it gives
/// (towards the camera).
#[derive(Clone, Copy, Debug)]
struct Observed {
    p: Vector3<f64>,
    n: Vector3<f64>,
}

/// The crop's measured points with their normals, at most `max` of them: pixels inside the
/// mask whose neighbours `NORMAL_SPAN` pixels away on all four sides are measured too and
/// lie on the same surface (within `EDGE_MM`).
fn observed_points(t: &Target, max: usize) -> Vec<Observed> {
    const NORMAL_SPAN: usize = 2;
    const EDGE_MM: f32 = 15.0;
    let Some(td) = &t.depth else {
        return Vec::new();
    };
    let side = t.cam.width as usize;
    let point = |i: usize| {
        let (u, v) = ((i % side) as f64 + 0.5, (i / side) as f64 + 0.5);
        let z = td.mm[i] as f64;
        Vector3::new(
            (u - t.cam.cx) / t.cam.fx * z,
            (v - t.cam.cy) / t.cam.fy * z,
            z,
        )
    };
    let k = NORMAL_SPAN;
    let with_normal = |i: usize| -> Option<Observed> {
        let (x, y) = (i % side, i / side);
        if !t.mask[i] || td.mm[i] <= 0.0 || x < k || y < k || x + k >= side || y + k >= side {
            return None;
        }
        let nb = [i - k, i + k, i - k * side, i + k * side];
        if nb
            .iter()
            .any(|&j| td.mm[j] <= 0.0 || (td.mm[j] - td.mm[i]).abs() > EDGE_MM)
        {
            return None;
        }
        let n = (point(nb[1]) - point(nb[0])).cross(&(point(nb[3]) - point(nb[2])));
        let p = point(i);
        let n = n.try_normalize(1e-12)?;
        Some(Observed {
            p,
            n: if n.dot(&p) > 0.0 { -n } else { n },
        })
    };
    let all: Vec<Observed> = (0..t.mask.len()).filter_map(with_normal).collect();
    let step = all.len().div_ceil(max.max(1)).max(1);
    all.into_iter().step_by(step).collect()
}

/// The model's opaque Gaussian centres (object frame), at most `max` of them.
fn model_points(g: &Gaussians, max: usize) -> Vec<Vector3<f64>> {
    let idx: Vec<usize> = (0..g.len())
        .filter(|&i| g.opacity_logits[i] >= MIN_OPACITY_LOGIT)
        .collect();
    let step = idx.len().div_ceil(max.max(1)).max(1);
    idx.iter()
        .step_by(step)
        .map(|&i| {
            let m = g.means[i];
            Vector3::new(m[0] as f64, m[1] as f64, m[2] as f64)
        })
        .collect()
}

/// The model points (camera frame) the render at `pose` sees: inside its silhouette and not
/// behind its rendered surface by more than `tol_mm`.
fn visible(
    engine: &Engine,
    g: &Model,
    t: &Target,
    pose: &Pose,
    pts: &[Vector3<f64>],
    tol_mm: f64,
) -> Option<Vec<Vector3<f64>>> {
    let out = engine.render(g, &t.cam, pose, [0.0; 3]).ok()?;
    let (r, tr) = to_na(pose);
    let side = t.cam.width as i64;
    let seen = pts
        .iter()
        .map(|p| r * p + tr)
        .filter(|q| {
            if q.z <= 0.0 {
                return false;
            }
            let u = (t.cam.fx * q.x / q.z + t.cam.cx).floor() as i64;
            let v = (t.cam.fy * q.y / q.z + t.cam.cy).floor() as i64;
            if u < 0 || v < 0 || u >= side || v >= side {
                return false;
            }
            let i = (v * side + u) as usize;
            let a = out.alpha[i];
            a >= 0.5 && q.z <= (out.depth[i] / a) as f64 + tol_mm
        })
        .collect();
    Some(seen)
}

/// The rigid motion (R, t) that best maps `from` onto `to` (paired), by Kabsch: what the
/// tests measure the motion an ICP left with.
#[cfg(test)]
fn kabsch(from: &[Vector3<f64>], to: &[Vector3<f64>]) -> (Matrix3<f64>, Vector3<f64>) {
    let n = from.len() as f64;
    let cf = from.iter().sum::<Vector3<f64>>() / n;
    let ct = to.iter().sum::<Vector3<f64>>() / n;
    let h: Matrix3<f64> = from
        .iter()
        .zip(to)
        .map(|(a, b)| (a - cf) * (b - ct).transpose())
        .sum();
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u.expect("u"), svd.v_t.expect("v_t"));
    let mut d = Matrix3::identity();
    d[(2, 2)] = (vt.transpose() * u.transpose()).determinant().signum();
    let r = vt.transpose() * d * u.transpose();
    (r, ct - r * cf)
}

/// One ICP step: pair every observed point with its nearest visible model point, drop the
/// pairs beyond `max_pair` and the worst fifth, and solve the small motion that minimises
/// the point-to-plane distances (the observed surface's normals), with a little
/// point-to-point weight so that a flat face cannot slide. `None` with too few pairs.
fn step(
    obs: &[Observed],
    model: &[Vector3<f64>],
    max_pair: f64,
) -> Option<(Matrix3<f64>, Vector3<f64>)> {
    let mut pairs: Vec<(f64, usize, usize)> = obs
        .iter()
        .enumerate()
        .filter_map(|(i, o)| {
            model
                .iter()
                .enumerate()
                .map(|(j, q)| ((o.p - q).norm_squared(), j))
                .min_by(|a, b| a.0.total_cmp(&b.0))
                .map(|(d, j)| (d.sqrt(), i, j))
        })
        .filter(|&(d, _, _)| d < max_pair)
        .collect();
    if pairs.len() < 12 {
        return None;
    }
    // Trim: the worst fifth of the pairs (occluders, sensor edges, the model's own error).
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    pairs.truncate(pairs.len() * 4 / 5);
    // Rotate about the paired model points' centroid: x = (ω, τ), q' = q + ω × (q − c) + τ.
    let c = pairs
        .iter()
        .map(|&(_, _, j)| model[j])
        .sum::<Vector3<f64>>()
        / pairs.len() as f64;
    const POINT_WEIGHT: f64 = 0.1;
    let mut ata = nalgebra::Matrix6::<f64>::zeros();
    let mut atb = nalgebra::Vector6::<f64>::zeros();
    let mut add = |row: nalgebra::Vector6<f64>, b: f64, w: f64| {
        ata += w * row * row.transpose();
        atb += w * row * b;
    };
    for &(_, i, j) in &pairs {
        let (o, q) = (obs[i], model[j]);
        let (d, e) = (q - c, o.p - q);
        let rxn = d.cross(&o.n);
        add(
            nalgebra::Vector6::new(rxn.x, rxn.y, rxn.z, o.n.x, o.n.y, o.n.z),
            e.dot(&o.n),
            1.0,
        );
        // Point-to-point rows: ω × d + τ = e, per axis a.
        for a in 0..3 {
            let unit = Vector3::ith(a, 1.0);
            let w_row = d.cross(&unit); // (ω × d)·unit = ω·(d × unit)
            add(
                nalgebra::Vector6::new(w_row.x, w_row.y, w_row.z, unit.x, unit.y, unit.z),
                e[a],
                POINT_WEIGHT,
            );
        }
    }
    let x = ata.cholesky()?.solve(&atb);
    let omega = Vector3::new(x[0], x[1], x[2]);
    let dr = *nalgebra::Rotation3::new(omega).matrix();
    let tau = Vector3::new(x[3], x[4], x[5]);
    // q' = R (q − c) + c + τ
    Some((dr, c - dr * c + tau))
}

/// `pose` after depth ICP against the crop's measured points; `None` without depth or
/// enough overlap. `diameter` (mm) scales the pair threshold and the visibility tolerance.
pub fn icp(
    engine: &Engine,
    g: &Model,
    t: &Target,
    pose: &Pose,
    diameter: f64,
    cfg: &IcpConfig,
) -> Option<Pose> {
    let obs = observed_points(t, cfg.max_observed);
    if obs.len() < 24 {
        return None;
    }
    let pts = model_points(g, cfg.max_model);
    let (mut r, mut tr) = to_na(pose);
    for _ in 0..cfg.rounds {
        let seen = visible(engine, g, t, &kpose(&r, &tr), &pts, 0.05 * diameter)?;
        // The visible points in the object frame, moved with the pose by every step.
        let (r0, t0) = (r, tr);
        let local: Vec<Vector3<f64>> = seen.iter().map(|q| r0.transpose() * (q - t0)).collect();
        for _ in 0..cfg.steps {
            let cam: Vec<Vector3<f64>> = local.iter().map(|p| r * p + tr).collect();
            let (dr, dt) = step(&obs, &cam, cfg.max_pair_rel * diameter)?;
            r = dr * r;
            tr = dr * tr + dt;
        }
    }
    Some(kpose(&r, &tr))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kabsch_recovers_a_rigid_motion() {
        let pts: Vec<Vector3<f64>> = (0..20)
            .map(|i| {
                let f = i as f64;
                Vector3::new(f.sin() * 30.0, (f * 0.7).cos() * 20.0, f * 2.0 - 15.0)
            })
            .collect();
        let r = *nalgebra::Rotation3::from_euler_angles(0.3, -0.5, 1.1).matrix();
        let t = Vector3::new(5.0, -3.0, 400.0);
        let moved: Vec<Vector3<f64>> = pts.iter().map(|p| r * p + t).collect();
        let (r2, t2) = kabsch(&pts, &moved);
        assert!((r2 - r).norm() < 1e-9, "{r2} vs {r}");
        assert!((t2 - t).norm() < 1e-6);
    }

    #[test]
    fn steps_pull_a_turned_surface_back_onto_its_points() {
        // A curved, tilted patch seen as points; the model is the same patch turned by 15°.
        let surface: Vec<Vector3<f64>> = (0..15)
            .flat_map(|i| (0..15).map(move |j| (i as f64 * 4.0 - 28.0, j as f64 * 4.0 - 28.0)))
            .map(|(x, y)| Vector3::new(x, y, 500.0 + 0.2 * x + 0.01 * x * x + 0.02 * y * y))
            .collect();
        let turn = *nalgebra::Rotation3::from_euler_angles(0.1, -0.15, 0.2).matrix();
        let c = Vector3::new(0.0, 0.0, 505.0);
        let mut cur: Vec<Vector3<f64>> = surface.iter().map(|p| turn * (p - c) + c).collect();
        let obs: Vec<Observed> = surface
            .iter()
            .map(|p| {
                // the surface z = f(x, y) has normal (−f_x, −f_y, 1), turned to the camera
                let n = Vector3::new(-(0.2 + 0.02 * p.x), -0.04 * p.y, 1.0).normalize();
                Observed { p: *p, n: -n }
            })
            .collect();
        for _ in 0..15 {
            let (dr, dt) = step(&obs, &cur, 50.0).expect("pairs");
            cur = cur.iter().map(|p| dr * p + dt).collect();
        }
        // The motion left between the model's points and where they belong.
        let (r, _) = kabsch(&cur, &surface);
        let angle = ((r.trace() - 1.0) / 2.0)
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees();
        assert!(angle < 2.0, "{angle}° left of 15°");
    }
}
