//! The temporal block for video scenes (Dynamic-0's temporal model, Mesa-style): per object
//! track, a decayed windowed least-squares model of the pose over the last `context` frames,
//! solved to optimality at every step by conjugate gradients. It predicts the pose at the next
//! frame with an uncertainty; the prediction conditions routing (U grows with the measurement's
//! disagreement with it) and is fused with the measurement by inverse variances. A measurement
//! far outside the prediction's gate is an outlier: a weak one is replaced by the prediction,
//! a confident one restarts the track.
//!
//! Pose parametrisation: rotations as so(3) vectors relative to the track's latest rotation
//! (`log(R_k R_refᵀ)`), translations in mm; time τ is the image id (gaps are allowed).

use nalgebra::{DMatrix, DVector, Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct TemporalConfig {
    /// `auto` (on for video scenes: `x0 synth --video` datasets), `on` or `off`.
    pub mode: String,
    /// Context length L: frames in the window.
    pub context: usize,
    /// Decay γ of the weights per frame of age.
    pub decay: f64,
    /// Polynomial order in τ (1 = constant velocity, 2 = constant acceleration).
    pub order: usize,
    /// Observations a track needs before it predicts.
    pub min_context: usize,
    /// Gate in standard deviations for outliers.
    pub gate_sigma: f64,
    /// Measurement noise at confidence 1: rotation (rad) and translation (fraction of depth).
    pub meas_rot: f64,
    pub meas_t_rel: f64,
    /// Floor of the prediction's noise: rotation (rad) and translation (fraction of depth).
    pub floor_rot: f64,
    pub floor_t_rel: f64,
}

impl Default for TemporalConfig {
    fn default() -> Self {
        TemporalConfig {
            mode: "auto".into(),
            context: 8,
            decay: 0.85,
            order: 1,
            min_context: 3,
            gate_sigma: 4.0,
            meas_rot: 2f64.to_radians(),
            meas_t_rel: 0.01,
            floor_rot: 0.3f64.to_radians(),
            floor_t_rel: 0.002,
        }
    }
}

/// The model's prediction for a frame.
#[derive(Clone, Debug)]
pub struct Prediction {
    pub r: Matrix3<f64>,
    pub t: Vector3<f64>,
    /// Standard deviation of the predicted rotation (rad) and translation (mm).
    pub sigma_rot: f64,
    pub sigma_t: f64,
    pub frames: usize,
}

#[derive(Clone, Debug)]
struct Obs {
    tau: f64,
    r: Matrix3<f64>,
    t: Vector3<f64>,
    confidence: f64,
}

/// One object instance followed over the frames.
#[derive(Clone, Debug, Default)]
pub struct Track {
    obs: VecDeque<Obs>,
}

/// Conjugate gradients on a symmetric positive definite system; `n` steps reach the exact
/// solution of an n×n system in exact arithmetic, a few more absorb rounding.
pub fn conjugate_gradient(a: &DMatrix<f64>, b: &DVector<f64>, tol: f64) -> DVector<f64> {
    let n = b.len();
    let mut x = DVector::zeros(n);
    let mut r = b - a * &x;
    let mut p = r.clone();
    let mut rr = r.dot(&r);
    let b2 = b.dot(b).max(f64::MIN_POSITIVE);
    for _ in 0..(2 * n + 5) {
        if rr <= tol * tol * b2 {
            break;
        }
        let ap = a * &p;
        let alpha = rr / p.dot(&ap).max(f64::MIN_POSITIVE);
        x += alpha * &p;
        r -= alpha * &ap;
        let rr2 = r.dot(&r);
        p = &r + (rr2 / rr) * &p;
        rr = rr2;
    }
    x
}

fn log_so3(r: &Matrix3<f64>) -> Vector3<f64> {
    Rotation3::from_matrix_unchecked(*r).scaled_axis()
}

fn exp_so3(w: &Vector3<f64>) -> Matrix3<f64> {
    *Rotation3::from_scaled_axis(*w).matrix()
}

impl Track {
    pub fn len(&self) -> usize {
        self.obs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.obs.is_empty()
    }

    /// The decayed least-squares fit over the window, evaluated at `tau`.
    pub fn predict(&self, tau: f64, cfg: &TemporalConfig) -> Option<Prediction> {
        if self.obs.len() < cfg.min_context.max(1) {
            return None;
        }
        let last = self.obs.back()?;
        let r_ref = last.r;
        let p = (cfg.order + 1).min(self.obs.len());
        let basis = |tau_k: f64| -> DVector<f64> {
            let s = tau_k - last.tau;
            DVector::from_fn(p, |i, _| s.powi(i as i32))
        };
        let mut a = DMatrix::<f64>::zeros(p, p);
        let mut b = DMatrix::<f64>::zeros(p, 6);
        let mut wsum = 0.0;
        let ys: Vec<(f64, [f64; 6], f64)> = self
            .obs
            .iter()
            .map(|o| {
                let w = cfg.decay.powf(last.tau - o.tau) * o.confidence.max(0.05);
                let rot = log_so3(&(o.r * r_ref.transpose()));
                (
                    o.tau,
                    [rot[0], rot[1], rot[2], o.t[0], o.t[1], o.t[2]],
                    w,
                )
            })
            .collect();
        for (tk, y, w) in &ys {
            let phi = basis(*tk);
            a += *w * &phi * phi.transpose();
            for j in 0..6 {
                for i in 0..p {
                    b[(i, j)] += w * phi[i] * y[j];
                }
            }
            wsum += w;
        }
        // A tiny ridge keeps the normal matrix positive definite with repeated time stamps.
        for i in 0..p {
            a[(i, i)] += 1e-9 * wsum.max(1.0);
        }
        let coef: Vec<DVector<f64>> = (0..6)
            .map(|j| conjugate_gradient(&a, &b.column(j).into_owned(), 1e-12))
            .collect();
        let phi = basis(tau);
        let y: Vec<f64> = coef.iter().map(|c| c.dot(&phi)).collect();
        // Weighted residual variances of the fit, per group.
        let (mut rot2, mut t2) = (0.0, 0.0);
        for (tk, yk, w) in &ys {
            let ph = basis(*tk);
            let f: Vec<f64> = coef.iter().map(|c| c.dot(&ph)).collect();
            rot2 += w * (0..3).map(|j| (yk[j] - f[j]).powi(2)).sum::<f64>();
            t2 += w * (3..6).map(|j| (yk[j] - f[j]).powi(2)).sum::<f64>();
        }
        let dof = (ys.len() as f64 - p as f64).max(1.0);
        let wmean = wsum / ys.len() as f64;
        // Leverage of the prediction point: φᵀ A⁻¹ φ (in units of one mean-weight observation).
        let h = phi.dot(&conjugate_gradient(&a, &phi, 1e-12)) * wmean;
        let depth = last.t.norm().max(1.0);
        let s_rot = (rot2 / wsum * ys.len() as f64 / dof / 3.0).sqrt();
        let s_t = (t2 / wsum * ys.len() as f64 / dof / 3.0).sqrt();
        let sigma_rot = (s_rot * h.max(0.0).sqrt()).hypot(cfg.floor_rot);
        let sigma_t = (s_t * h.max(0.0).sqrt()).hypot(cfg.floor_t_rel * depth);
        Some(Prediction {
            r: exp_so3(&Vector3::new(y[0], y[1], y[2])) * r_ref,
            t: Vector3::new(y[3], y[4], y[5]),
            sigma_rot,
            sigma_t,
            frames: ys.len(),
        })
    }

    fn push(&mut self, tau: f64, r: Matrix3<f64>, t: Vector3<f64>, confidence: f64, cap: usize) {
        self.obs.push_back(Obs {
            tau,
            r,
            t,
            confidence,
        });
        while self.obs.len() > cap.max(1) {
            self.obs.pop_front();
        }
    }

    fn last_t(&self) -> Option<Vector3<f64>> {
        self.obs.back().map(|o| o.t)
    }
}

/// What the temporal block did with one measurement.
#[derive(Clone, Debug, Serialize)]
pub struct Fused {
    pub r: [[f64; 3]; 3],
    pub t: [f64; 3],
    /// `fused`, `replaced` (an outlier replaced by the prediction), `restart` (a confident
    /// outlier restarted the track), `new` (no prediction yet).
    pub action: &'static str,
    /// Rotation angle (rad) between the measurement and the prediction.
    pub disagreement_rad: f64,
}

/// Rotation angle between two rotation matrices.
pub fn angle(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    (((a * b.transpose()).trace() - 1.0) / 2.0)
        .clamp(-1.0, 1.0)
        .acos()
}

/// The tracks of one scene.
#[derive(Clone, Debug, Default)]
pub struct Temporal {
    pub cfg: TemporalConfig,
    tracks: Vec<(u32, Track)>,
}

impl Temporal {
    pub fn new(cfg: TemporalConfig) -> Self {
        Temporal {
            cfg,
            tracks: Vec::new(),
        }
    }

    /// The track of object `obj_id` nearest to translation `t` (mm), within a gate of half
    /// the depth: instances are told apart by where they are.
    pub fn associate(&self, obj_id: u32, t: &Vector3<f64>, taken: &[usize]) -> Option<usize> {
        self.tracks
            .iter()
            .enumerate()
            .filter(|(i, (o, tr))| *o == obj_id && !taken.contains(i) && !tr.is_empty())
            .filter_map(|(i, (_, tr))| {
                let lt = tr.last_t()?;
                let d = (lt - t).norm();
                (d < 0.5 * lt.norm().max(1.0)).then_some((i, d))
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(i, _)| i)
    }

    pub fn predict(&self, track: usize, tau: f64) -> Option<Prediction> {
        self.tracks.get(track)?.1.predict(tau, &self.cfg)
    }

    /// Fuse a measurement (pose, confidence in [0, 1]) of object `obj_id` at `tau` into the
    /// track `track` (or a new one), and return the pose to emit.
    pub fn update(
        &mut self,
        obj_id: u32,
        track: Option<usize>,
        tau: f64,
        r: Matrix3<f64>,
        t: Vector3<f64>,
        confidence: f64,
    ) -> (usize, Fused) {
        let cfg = self.cfg.clone();
        let conf = confidence.clamp(0.05, 1.0);
        let idx = match track {
            Some(i) => i,
            None => {
                self.tracks.push((obj_id, Track::default()));
                self.tracks.len() - 1
            }
        };
        let pred = self.tracks[idx].1.predict(tau, &cfg);
        let depth = t.norm().max(1.0);
        let (out_r, out_t, action, dis) = match pred {
            None => (r, t, "new", 0.0),
            Some(p) => {
                let m_rot = cfg.meas_rot / conf;
                let m_t = cfg.meas_t_rel * depth / conf;
                let dis = angle(&r, &p.r);
                let dt = (t - p.t).norm();
                let gate_r = cfg.gate_sigma * p.sigma_rot.hypot(cfg.meas_rot);
                let gate_t = cfg.gate_sigma * p.sigma_t.hypot(cfg.meas_t_rel * depth);
                if dis > gate_r || dt > gate_t {
                    let mean_conf = self.tracks[idx].1.obs.iter().map(|o| o.confidence).sum::<f64>()
                        / self.tracks[idx].1.len().max(1) as f64;
                    if conf < mean_conf {
                        (p.r, p.t, "replaced", dis)
                    } else {
                        self.tracks[idx].1 = Track::default();
                        (r, t, "restart", dis)
                    }
                } else {
                    let wr = p.sigma_rot.powi(2) / (p.sigma_rot.powi(2) + m_rot.powi(2));
                    let wt = p.sigma_t.powi(2) / (p.sigma_t.powi(2) + m_t.powi(2));
                    let d = log_so3(&(r * p.r.transpose()));
                    (
                        exp_so3(&(wr * d)) * p.r,
                        p.t + wt * (t - p.t),
                        "fused",
                        dis,
                    )
                }
            }
        };
        // The window holds the measurements (the least-squares fit is the smoother; feeding
        // it its own output would make it overconfident); a replaced outlier is left out.
        if action != "replaced" {
            self.tracks[idx].1.push(tau, r, t, conf, cfg.context);
        }
        let rr = out_r;
        (
            idx,
            Fused {
                r: std::array::from_fn(|i| std::array::from_fn(|j| rr[(i, j)])),
                t: [out_t[0], out_t[1], out_t[2]],
                action,
                disagreement_rad: dis,
            },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cg_solves_spd_systems_exactly() {
        let m = DMatrix::from_row_slice(3, 3, &[4.0, 1.0, 0.5, 1.0, 3.0, 0.2, 0.5, 0.2, 2.0]);
        let x = DVector::from_row_slice(&[1.0, -2.0, 0.5]);
        let b = &m * &x;
        let y = conjugate_gradient(&m, &b, 1e-14);
        assert!((y - x).norm() < 1e-10);
    }

    fn pose_at(k: f64) -> (Matrix3<f64>, Vector3<f64>) {
        let w = Vector3::new(0.02 * k, 0.5 + 0.01 * k, -0.03 * k);
        (
            exp_so3(&w),
            Vector3::new(10.0 + 2.0 * k, -5.0 + 0.5 * k, 600.0 + 1.0 * k),
        )
    }

    #[test]
    fn constant_velocity_is_predicted_exactly() {
        let cfg = TemporalConfig::default();
        let mut tr = Track::default();
        for k in 0..6 {
            let (r, t) = pose_at(k as f64);
            tr.push(k as f64, r, t, 1.0, cfg.context);
        }
        let p = tr.predict(6.0, &cfg).unwrap();
        let (r, t) = pose_at(6.0);
        assert!((p.t - t).norm() < 1e-4, "{} vs {}", p.t, t);
        // Rotations composed with a constant increment are only nearly linear in log space.
        assert!(angle(&p.r, &r) < 2e-3, "{}", angle(&p.r, &r));
        assert!(p.sigma_t < 0.01 * 610.0);
    }

    #[test]
    fn noise_is_smoothed_and_outliers_replaced() {
        let mut rng = crate::rng::Rng::new(7);
        let mut tmp = Temporal::new(TemporalConfig::default());
        let (mut err_raw, mut err_out) = (0.0, 0.0);
        let mut track = None;
        for k in 0..30 {
            let (r, t) = pose_at(k as f64);
            let noise = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 3.0;
            let mut rm = exp_so3(&(Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.01)) * r;
            let mut conf = 0.9;
            if k == 20 {
                // A flip: 180° about the object's z, with a low confidence.
                rm = rm * exp_so3(&Vector3::new(0.0, 0.0, std::f64::consts::PI));
                conf = 0.3;
            }
            let tm = t + noise;
            let (i, f) = tmp.update(1, track, k as f64, rm, tm, conf);
            track = Some(i);
            if k == 20 {
                assert_eq!(f.action, "replaced");
                let rf = Matrix3::from_fn(|a, b| f.r[a][b]);
                assert!(angle(&rf, &r) < 0.05, "{}", angle(&rf, &r));
            }
            if k >= 5 {
                err_raw += (tm - t).norm();
                err_out += (Vector3::from(f.t) - t).norm();
            }
        }
        assert!(err_out < 0.8 * err_raw, "{err_out} vs {err_raw}");
    }
}
