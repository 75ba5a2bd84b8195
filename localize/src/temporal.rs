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

use super::coarse::Symmetry;
use nalgebra::{DMatrix, DVector, Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use x0_core::geom::{rotation_angle_between, so3_exp, so3_log};

/// Whether the temporal block runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum TemporalMode {
    /// On for video scenes (`x0 synth --video` datasets), off otherwise.
    #[default]
    Auto,
    On,
    Off,
}

impl std::str::FromStr for TemporalMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(TemporalMode::Auto),
            "on" => Ok(TemporalMode::On),
            "off" => Ok(TemporalMode::Off),
            other => Err(format!("temporal mode `{other}`: expected auto, on or off")),
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TemporalConfig {
    pub mode: TemporalMode,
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
    /// Observations closer than this (rad) to a window's anchor support it; the fit uses the
    /// best-supported anchor's supporters only (flips of a box are ~π away).
    pub consensus_rad: f64,
    /// Consecutive mutually consistent outliers that restart a track.
    pub restart_after: usize,
    /// The scene's closing pass: every frame's pose re-fitted from its track's measurements
    /// before and after it ([`smooth`]); the causal model above only sees the past.
    pub smooth: bool,
    /// Frames on each side of the smoothed frame in its fit.
    pub smooth_half_window: usize,
    /// Polynomial order in τ of the smoothing fit.
    pub smooth_order: usize,
    /// A smoothed pose replaces the frame's pose only where its render-and-compare loss on
    /// the frame's crop is at most this fraction worse than that pose's.
    pub smooth_margin: f64,
    /// The closing pass overrules a frame's own rotation where at least this many frames of
    /// its window (itself not counted) agree among themselves and not with it, and carry
    /// more than twice its weight ([`smooth`]).
    pub smooth_overrule_support: usize,
    /// An overruling pose replaces the frame's pose where its render-and-compare loss is at
    /// most this fraction worse: the window's majority against one frame's slightly better
    /// render of a near-symmetric shape.
    pub smooth_overrule_margin: f64,
}

impl Default for TemporalConfig {
    fn default() -> Self {
        TemporalConfig {
            mode: TemporalMode::Auto,
            context: 8,
            decay: 0.85,
            order: 1,
            min_context: 3,
            gate_sigma: 4.0,
            meas_rot: 2f64.to_radians(),
            meas_t_rel: 0.01,
            floor_rot: 0.3f64.to_radians(),
            floor_t_rel: 0.002,
            consensus_rad: 45f64.to_radians(),
            restart_after: 3,
            smooth: true,
            smooth_half_window: 4,
            smooth_order: 1,
            smooth_margin: 0.02,
            smooth_overrule_support: 4,
            smooth_overrule_margin: 0.10,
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
    /// Consecutive outliers, kept to restart the track when they agree among themselves.
    pending: Vec<Obs>,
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

/// Normal equations of a weighted least-squares fit of 3-vectors: Σ w φφᵀ and Σ w φ yᵀ over
/// `obs` = (basis φ, y, w), with the sum of weights; a tiny ridge keeps the matrix positive
/// definite with repeated time stamps.
fn normal_equations(
    obs: &[(DVector<f64>, Vector3<f64>, f64)],
    p: usize,
) -> (DMatrix<f64>, DMatrix<f64>, f64) {
    let mut a = DMatrix::<f64>::zeros(p, p);
    let mut b = DMatrix::<f64>::zeros(p, 3);
    let mut wsum = 0.0;
    for (phi, yk, w) in obs {
        a += *w * phi * phi.transpose();
        for j in 0..3 {
            for i in 0..p {
                b[(i, j)] += w * phi[i] * yk[j];
            }
        }
        wsum += w;
    }
    for i in 0..p {
        a[(i, i)] += 1e-9 * wsum.max(1.0);
    }
    (a, b, wsum)
}

/// Decayed polynomial least squares of a 3-vector over `set` (normal equations solved by
/// conjugate gradients), evaluated at `tau`; with the standard deviation of that mean (the
/// weighted residual RMS times the square root of the prediction point's leverage).
fn fit(
    set: &[&Obs],
    tau_last: f64,
    tau: f64,
    cfg: &TemporalConfig,
    y: impl Fn(&Obs) -> Vector3<f64>,
) -> Option<(Vector3<f64>, f64)> {
    if set.is_empty() {
        return None;
    }
    let p = (cfg.order + 1).min(set.len());
    let basis = |tk: f64| DVector::from_fn(p, |i, _| (tk - tau_last).powi(i as i32));
    let obs: Vec<(DVector<f64>, Vector3<f64>, f64)> = set
        .iter()
        .map(|o| {
            let w = cfg.decay.powf(tau_last - o.tau) * o.confidence.max(0.05);
            (basis(o.tau), y(o), w)
        })
        .collect();
    let (a, b, wsum) = normal_equations(&obs, p);
    let coef: Vec<DVector<f64>> = (0..3)
        .map(|j| conjugate_gradient(&a, &b.column(j).into_owned(), 1e-12))
        .collect();
    let phi = basis(tau);
    let pred = Vector3::new(coef[0].dot(&phi), coef[1].dot(&phi), coef[2].dot(&phi));
    let mut r2 = 0.0;
    for (ph, yk, w) in &obs {
        let f = Vector3::new(coef[0].dot(ph), coef[1].dot(ph), coef[2].dot(ph));
        r2 += w * (yk - f).norm_squared();
    }
    let n = obs.len() as f64;
    let dof = (n - p as f64).max(1.0);
    let s = (r2 / wsum * n / dof / 3.0).sqrt();
    let h = phi.dot(&conjugate_gradient(&a, &phi, 1e-12)) * (wsum / n);
    Some((pred, s * h.max(0.0).sqrt()))
}

impl Track {
    pub fn is_empty(&self) -> bool {
        self.obs.is_empty()
    }

    /// The decayed least-squares fit over the window, evaluated at `tau`: translation over
    /// every observation, rotation over the consensus (the observations that agree with the
    /// best-supported one; ties go to the most recent).
    pub fn predict(&self, tau: f64, cfg: &TemporalConfig) -> Option<Prediction> {
        if self.obs.len() < cfg.min_context.max(1) {
            return None;
        }
        let last = self.obs.back()?;
        let support = |j: usize| -> f64 {
            let rj = &self.obs[j].r;
            self.obs
                .iter()
                .filter(|o| rotation_angle_between(&o.r, rj) < cfg.consensus_rad)
                .map(|o| o.confidence.max(0.05))
                .sum()
        };
        let anchor = (0..self.obs.len())
            .map(|j| (j, support(j)))
            .fold(
                (0, f64::NEG_INFINITY),
                |b, (j, s)| if s >= b.1 { (j, s) } else { b },
            )
            .0;
        let rot_set: Vec<&Obs> = self
            .obs
            .iter()
            .filter(|o| rotation_angle_between(&o.r, &self.obs[anchor].r) < cfg.consensus_rad)
            .collect();
        let all: Vec<&Obs> = self.obs.iter().collect();
        let r_ref = rot_set.last()?.r;
        let (rot, s_rot) = fit(&rot_set, last.tau, tau, cfg, |o| {
            so3_log(&(o.r * r_ref.transpose()))
        })?;
        let (t, s_t) = fit(&all, last.tau, tau, cfg, |o| o.t)?;
        let depth = last.t.norm().max(1.0);
        Some(Prediction {
            r: so3_exp(&rot) * r_ref,
            t,
            sigma_rot: s_rot.hypot(cfg.floor_rot),
            sigma_t: s_t.hypot(cfg.floor_t_rel * depth),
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
    /// `fused`, `replaced` (an outlier replaced by the prediction), `restart` (consistent
    /// outliers restarted the track), `new` (no prediction yet).
    pub action: &'static str,
}

/// The tracks of one scene.
#[derive(Clone, Debug, Default)]
pub struct Temporal {
    pub cfg: TemporalConfig,
    tracks: Vec<(u32, Track)>,
}

/// One frame of a track for the closing smoothing pass: the measured pose (after refinement)
/// and the pose the causal block emitted, which anchors the frame's rotation consensus.
#[derive(Clone, Debug)]
pub struct TrackFrame<'a> {
    pub track: usize,
    pub tau: f64,
    pub r: Matrix3<f64>,
    pub t: Vector3<f64>,
    pub confidence: f64,
    pub anchor_r: Matrix3<f64>,
    /// The object's symmetries: each neighbour's rotation enters the frame's fit as its twin
    /// nearest to the anchor.
    pub symmetry: &'a Symmetry,
}

/// Weighted polynomial least squares of 3-vectors `ys` at times `taus` (basis centred at
/// `centre`; normal equations solved by conjugate gradients), evaluated at `centre`.
fn local_fit(
    taus: &[f64],
    ys: &[Vector3<f64>],
    ws: &[f64],
    centre: f64,
    order: usize,
) -> Vector3<f64> {
    let distinct = {
        let mut v: Vec<i64> = taus.iter().map(|t| (t * 1e3).round() as i64).collect();
        v.sort_unstable();
        v.dedup();
        v.len()
    };
    let p = (order + 1).min(distinct).max(1);
    let obs: Vec<(DVector<f64>, Vector3<f64>, f64)> = taus
        .iter()
        .zip(ys)
        .zip(ws)
        .map(|((tk, y), w)| {
            (
                DVector::from_fn(p, |i, _| (tk - centre).powi(i as i32)),
                *y,
                *w,
            )
        })
        .collect();
    let (a, b, _) = normal_equations(&obs, p);
    // The basis is 1 at the centre for i = 0 and 0 beyond: the value there is coefficient 0.
    Vector3::from_fn(|j, _| conjugate_gradient(&a, &b.column(j).into_owned(), 1e-12)[0])
}

/// A frame's pose from the closing pass ([`smooth`]).
#[derive(Clone, Debug)]
pub struct Smoothed {
    pub r: Matrix3<f64>,
    pub t: Vector3<f64>,
    /// Whether the window's majority overruled the frame's own rotation.
    pub overruled: bool,
}

/// The scene's closing pass (a fixed-interval smoother): each frame's pose re-fitted by a
/// decayed local polynomial over its track's measurements within `smooth_half_window`
/// frames on both sides. The rotation fit uses the frames whose measured rotation is within
/// `consensus_rad` of the frame's anchor (up to the object's symmetries): the causal
/// block's pose, so that a flipped frame neither pulls its neighbours nor is pulled by
/// them, unless at least `smooth_overrule_support` other frames of the window agree among
/// themselves and not with it and carry more than twice its weight; their rotation is then
/// the anchor, and the result is marked `overruled`. Both fits down-weight residual
/// outliers (Cauchy weights, three reweighting rounds). Returns one pose per input frame,
/// in order.
pub fn smooth(frames: &[TrackFrame], cfg: &TemporalConfig) -> Vec<Smoothed> {
    let h = cfg.smooth_half_window as f64;
    frames
        .iter()
        .map(|f| {
            let near: Vec<&TrackFrame> = frames
                .iter()
                .filter(|g| g.track == f.track && (g.tau - f.tau).abs() <= h + 1e-9)
                .collect();
            let base: Vec<f64> = near
                .iter()
                .map(|g| cfg.decay.powf((g.tau - f.tau).abs()) * g.confidence.clamp(0.05, 1.0))
                .collect();
            let depth = f.t.norm().max(1.0);
            let robust = |set: &[usize], ys: &[Vector3<f64>], floor: f64| -> Vector3<f64> {
                let taus: Vec<f64> = set.iter().map(|&i| near[i].tau).collect();
                let mut ws: Vec<f64> = set.iter().map(|&i| base[i]).collect();
                let mut est = local_fit(&taus, ys, &ws, f.tau, cfg.smooth_order);
                for _ in 0..3 {
                    let res: Vec<f64> = ys.iter().map(|y| (y - est).norm()).collect();
                    let mut sorted = res.clone();
                    sorted.sort_by(f64::total_cmp);
                    let scale = (1.4826 * sorted[sorted.len() / 2]).max(floor);
                    for (k, &i) in set.iter().enumerate() {
                        ws[k] = base[i] / (1.0 + (res[k] / (2.5 * scale)).powi(2));
                    }
                    est = local_fit(&taus, ys, &ws, f.tau, cfg.smooth_order);
                }
                est
            };
            // The frames that agree with a rotation, up to symmetry, and their weight.
            let support = |anchor: &Matrix3<f64>| -> (Vec<usize>, f64) {
                let set: Vec<usize> = (0..near.len())
                    .filter(|&i| {
                        let r = f.symmetry.nearest(&near[i].r, anchor);
                        rotation_angle_between(&r, anchor) < cfg.consensus_rad
                    })
                    .collect();
                let w = set.iter().map(|&i| base[i]).sum();
                (set, w)
            };
            let (own_set, own_w) = support(&f.anchor_r);
            // A rival: the rotation of a frame outside the frame's own support, whose own
            // support is disjoint from it.
            let majority = (0..near.len())
                .filter(|i| !own_set.contains(i))
                .map(|i| (near[i].r, support(&near[i].r)))
                .filter(|(_, (set, _))| {
                    set.len() >= cfg.smooth_overrule_support.max(1)
                        && set.iter().all(|i| !own_set.contains(i))
                })
                .max_by(|a, b| a.1.1.total_cmp(&b.1.1))
                .filter(|(_, (_, w))| *w > 2.0 * own_w);
            let (anchor, overruled) = majority.map_or((f.anchor_r, false), |(r, _)| (r, true));
            let (rs, ts): (Vec<Matrix3<f64>>, Vec<Vector3<f64>>) = near
                .iter()
                .map(|g| f.symmetry.nearest_pose(&g.r, &g.t, &anchor))
                .unzip();
            let rot_set: Vec<usize> = (0..near.len())
                .filter(|&i| rotation_angle_between(&rs[i], &anchor) < cfg.consensus_rad)
                .collect();
            // A pose's translation belongs to its rotation (a twin about a centre off the
            // origin, or a wrong turn, moves it too): the same consensus for both.
            let t_set: Vec<usize> = if rot_set.is_empty() {
                (0..near.len()).collect()
            } else {
                rot_set.clone()
            };
            let t_ys: Vec<Vector3<f64>> = t_set.iter().map(|&i| ts[i]).collect();
            let t = robust(&t_set, &t_ys, cfg.floor_t_rel * depth);
            let r = if rot_set.is_empty() {
                anchor
            } else {
                let ys: Vec<Vector3<f64>> = rot_set
                    .iter()
                    .map(|&i| so3_log(&(rs[i] * anchor.transpose())))
                    .collect();
                so3_exp(&robust(&rot_set, &ys, cfg.floor_rot)) * anchor
            };
            Smoothed { r, t, overruled }
        })
        .collect()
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

    /// Fuse a measurement (pose (R, t), confidence in [0, 1]) of object `obj_id` at `tau` into the
    /// track `track` (or a new one), and return the pose to emit.
    pub fn update(
        &mut self,
        obj_id: u32,
        track: Option<usize>,
        tau: f64,
        (r, t): (Matrix3<f64>, Vector3<f64>),
        confidence: f64,
        symmetry: &Symmetry,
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
        // A symmetric twin of the prediction is the same pose: follow the track's one.
        let (r, t) = pred
            .as_ref()
            .map_or((r, t), |p| symmetry.nearest_pose(&r, &t, &p.r));
        let depth = t.norm().max(1.0);
        let (out_r, out_t, action) = match pred {
            None => {
                self.tracks[idx].1.push(tau, r, t, conf, cfg.context);
                (r, t, "new")
            }
            Some(p) => {
                let m_rot = cfg.meas_rot / conf;
                let m_t = cfg.meas_t_rel * depth / conf;
                let dis = rotation_angle_between(&r, &p.r);
                let rot_out = dis > cfg.gate_sigma * p.sigma_rot.hypot(cfg.meas_rot);
                let t_out =
                    (t - p.t).norm() > cfg.gate_sigma * p.sigma_t.hypot(cfg.meas_t_rel * depth);
                let tr = &mut self.tracks[idx].1;
                if t_out {
                    // The instance jumped, or this is another one: restart after a few
                    // consecutive measurements that agree among themselves.
                    tr.pending.push(Obs {
                        tau,
                        r,
                        t,
                        confidence: conf,
                    });
                    if !tr.pending.iter().all(|o| (o.t - t).norm() < 0.1 * depth) {
                        tr.pending = vec![tr.pending.pop().expect("just pushed")];
                    }
                    if tr.pending.len() >= cfg.restart_after.max(1) {
                        tr.obs = tr.pending.drain(..).collect();
                        (r, t, "restart")
                    } else {
                        (p.r, p.t, "replaced")
                    }
                } else {
                    tr.pending.clear();
                    // The window keeps every measurement, rotation outliers included: the
                    // consensus decides which rotations the fit follows.
                    tr.push(tau, r, t, conf, cfg.context);
                    let wt = p.sigma_t.powi(2) / (p.sigma_t.powi(2) + m_t.powi(2));
                    let out_t = p.t + wt * (t - p.t);
                    if rot_out {
                        // The measured translation belongs to the rejected rotation.
                        (p.r, p.t, "replaced")
                    } else {
                        let wr = p.sigma_rot.powi(2) / (p.sigma_rot.powi(2) + m_rot.powi(2));
                        let d = so3_log(&(r * p.r.transpose()));
                        (so3_exp(&(wr * d)) * p.r, out_t, "fused")
                    }
                }
            }
        };
        let rr = out_r;
        (
            idx,
            Fused {
                r: std::array::from_fn(|i| std::array::from_fn(|j| rr[(i, j)])),
                t: [out_t[0], out_t[1], out_t[2]],
                action,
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
            so3_exp(&w),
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
        assert!(
            rotation_angle_between(&p.r, &r) < 2e-3,
            "{}",
            rotation_angle_between(&p.r, &r)
        );
        assert!(p.sigma_t < 0.01 * 610.0);
    }

    #[test]
    fn noise_is_smoothed_and_outliers_replaced() {
        let mut rng = x0_core::rng::Rng::new(7);
        let mut tmp = Temporal::new(TemporalConfig::default());
        let (mut err_raw, mut err_out) = (0.0, 0.0);
        let mut track = None;
        for k in 0..30 {
            let (r, t) = pose_at(k as f64);
            let noise = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 3.0;
            let mut rm =
                so3_exp(&(Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.01)) * r;
            let mut conf = 0.9;
            if k == 20 {
                // A flip: 180° about the object's z, with a low confidence.
                rm *= so3_exp(&Vector3::new(0.0, 0.0, std::f64::consts::PI));
                conf = 0.3;
            }
            let tm = t + noise;
            let (i, f) = tmp.update(1, track, k as f64, (rm, tm), conf, &Symmetry::default());
            track = Some(i);
            if k == 20 {
                assert_eq!(f.action, "replaced");
                let rf = Matrix3::from_fn(|a, b| f.r[a][b]);
                assert!(
                    rotation_angle_between(&rf, &r) < 0.05,
                    "{}",
                    rotation_angle_between(&rf, &r)
                );
            }
            if k >= 5 {
                err_raw += (tm - t).norm();
                err_out += (Vector3::from(f.t) - t).norm();
            }
        }
        assert!(err_out < 0.8 * err_raw, "{err_out} vs {err_raw}");
    }

    #[test]
    fn smoothing_removes_noise_and_overrules_a_lone_flip() {
        let mut rng = x0_core::rng::Rng::new(11);
        let cfg = TemporalConfig::default();
        let flip = so3_exp(&Vector3::new(0.0, 0.0, std::f64::consts::PI));
        let none = Symmetry::default();
        let mut frames = Vec::new();
        let mut truth = Vec::new();
        for k in 0..30 {
            let (r, t) = pose_at(k as f64);
            let mut rm =
                so3_exp(&(Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.01)) * r;
            if k == 0 || k == 20 {
                rm *= flip;
            }
            let tm = t + Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 3.0;
            frames.push(TrackFrame {
                track: 0,
                tau: k as f64,
                r: rm,
                t: tm,
                confidence: 0.9,
                anchor_r: rm,
                symmetry: &none,
            });
            truth.push((r, t));
        }
        // A second track far away must not mix in.
        frames.push(TrackFrame {
            track: 1,
            tau: 10.0,
            r: Matrix3::identity(),
            t: Vector3::new(500.0, 0.0, 900.0),
            confidence: 1.0,
            anchor_r: Matrix3::identity(),
            symmetry: &none,
        });
        let out = smooth(&frames, &cfg);
        assert_eq!(out.len(), frames.len());
        assert!(
            (out[30].t - frames[30].t).norm() < 1e-3,
            "{} vs {}",
            out[30].t,
            frames[30].t
        );
        let accel = |p: &dyn Fn(usize) -> Vector3<f64>, k: usize| p(k + 1) - 2.0 * p(k) + p(k - 1);
        let (mut e_raw, mut e_s, mut a_raw, mut a_s, mut n) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for k in 1..29 {
            let gt = |i: usize| truth[i].1;
            e_raw += (frames[k].t - truth[k].1).norm();
            e_s += (out[k].t - truth[k].1).norm();
            a_raw += (accel(&|i| frames[i].t, k) - accel(&gt, k)).norm();
            a_s += (accel(&|i| out[i].t, k) - accel(&gt, k)).norm();
            n += 1.0;
        }
        assert!(e_s < 0.6 * e_raw, "error {} vs {}", e_s / n, e_raw / n);
        assert!(
            a_s < 0.3 * a_raw,
            "acceleration {} vs {}",
            a_s / n,
            a_raw / n
        );
        // A lone flipped frame, mid-track or where the track starts, is overruled by the
        // frames around it; its neighbours are neither pulled nor overruled.
        // (Frame 0's fit extrapolates from frames 1 to 4, so it is the noisier.)
        for (k, tol) in [(0, 0.05), (20, 0.012)] {
            assert!(out[k].overruled, "frame {k}");
            let e = rotation_angle_between(&out[k].r, &truth[k].0);
            assert!(e < tol, "frame {k}: {e}");
        }
        for k in [1, 2, 18, 19, 21, 22] {
            assert!(!out[k].overruled, "frame {k}");
        }
        for k in [18, 19, 21, 22] {
            let e = rotation_angle_between(&out[k].r, &truth[k].0);
            assert!(e < 0.012, "frame {k}: {e}");
        }
    }

    #[test]
    fn three_agreeing_frames_are_not_overruled() {
        let cfg = TemporalConfig::default();
        let flip = so3_exp(&Vector3::new(0.0, 0.0, std::f64::consts::PI));
        let none = Symmetry::default();
        // A run of three flipped frames mid-track: not outweighed twice by the window's
        // other frames, so it stays as it is (it may be the track that is wrong).
        let frames: Vec<TrackFrame> = (0..20)
            .map(|k| {
                let (mut r, t) = pose_at(k as f64);
                if (9..12).contains(&k) {
                    r *= flip;
                }
                TrackFrame {
                    track: 0,
                    tau: k as f64,
                    r,
                    t,
                    confidence: 0.9,
                    anchor_r: r,
                    symmetry: &none,
                }
            })
            .collect();
        let out = smooth(&frames, &cfg);
        for k in 9..12 {
            assert!(!out[k].overruled, "frame {k}");
            assert!(rotation_angle_between(&out[k].r, &frames[k].r) < 0.01);
        }
        // The frames beside the run see only three frames that disagree.
        assert!(!out[8].overruled && !out[12].overruled);
        // With the flip a symmetry of the object, nothing disagrees.
        let half = Symmetry {
            turns: vec![flip],
            axes: vec![],
            near_axes: Vec::new(),
            centre: Vector3::zeros(),
            shape_turns: Vec::new(),
        };
        let frames: Vec<TrackFrame> = frames
            .into_iter()
            .map(|f| TrackFrame {
                symmetry: &half,
                ..f
            })
            .collect();
        assert!(smooth(&frames, &cfg).iter().all(|s| !s.overruled));
    }
}
