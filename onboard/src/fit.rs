//! Fitting a 3DGS object model to posed, masked views (static onboarding, COLMAP-free).
//!
//! Loss per iteration on one training view: `(1 − λ)·L1 + λ·D-SSIM` (λ = 0.2) of the render
//! against the image with everything outside the object mask replaced by the render's
//! background (a random colour per iteration, so that no splat can hide outside the object),
//! plus `w_mask · L1(alpha, mask)`. Adam with the 3DGS per-parameter learning rates (positions
//! scaled by the object's extent and decayed exponentially), one SH band every
//! `sh_interval` iterations, adaptive density control (clone small / split large Gaussians
//! with large view-space gradients, prune transparent ones) up to a cap.

use serde::{Deserialize, Serialize};
use x0_kernels::engine::{Engine, Model};
use x0_kernels::optim::DensifyStats;
use x0_kernels::splat::{Camera, GaussianGrads, Gaussians, PixelGrads, SplitMix, sh_coeffs};

mod checkpoint;
pub mod exposure;

pub use checkpoint::Resume;
pub use exposure::ExposureMode;
use exposure::Exposures;

use x0_bop::image::RgbImage;

use super::hull::View;
use super::loss::{l1_dssim, psnr, ssim_and_grad};

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitConfig {
    pub iterations: usize,
    /// Train on images downscaled by this integer factor.
    pub downscale: u32,
    /// Every k-th view is held out for evaluation.
    pub holdout_every: usize,
    pub sh_degree: u32,
    /// Iterations per added SH band.
    pub sh_interval: usize,
    pub lambda_dssim: f64,
    pub mask_weight: f64,
    /// Voxel grid of the visual hull.
    pub hull_resolution: usize,
    pub densify_from: usize,
    /// Fraction of the iterations after which density control stops.
    pub densify_until: f64,
    pub densify_every: usize,
    /// Mean view-space gradient above which a Gaussian is cloned or split, in 3DGS's NDC units.
    pub densify_grad: f64,
    pub max_gaussians: usize,
    pub seed: u64,
    /// Whether each training view's exposure (a gain per channel) is learnt with the model.
    #[serde(default)]
    pub exposure: ExposureMode,
    /// Iterations between checkpoints of a job's fit (0: only when a drain stops it); not
    /// part of a checkpoint's fingerprint, since it does not change the result.
    #[serde(default = "default_checkpoint_every")]
    pub checkpoint_every: usize,
}

fn default_checkpoint_every() -> usize {
    500
}

impl Default for FitConfig {
    fn default() -> Self {
        FitConfig {
            iterations: 3000,
            downscale: 1,
            holdout_every: 8,
            sh_degree: 3,
            sh_interval: 500,
            lambda_dssim: 0.2,
            mask_weight: 0.1,
            hull_resolution: 64,
            densify_from: 200,
            densify_until: 0.6,
            densify_every: 100,
            densify_grad: 2e-4,
            max_gaussians: 200_000,
            seed: 0,
            exposure: ExposureMode::default(),
            checkpoint_every: default_checkpoint_every(),
        }
    }
}

/// One point of the training curve.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CurvePoint {
    pub iteration: usize,
    pub loss: f64,
    pub psnr: f64,
    pub gaussians: usize,
}

/// What `train.json` records.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FitReport {
    pub config: FitConfig,
    pub device: serde_json::Value,
    pub views_train: usize,
    pub views_heldout: usize,
    pub hull_voxel_mm: f64,
    pub extent_mm: f64,
    pub gaussians_initial: usize,
    pub gaussians_final: usize,
    pub curve: Vec<CurvePoint>,
    pub heldout_psnr: f64,
    pub heldout_ssim: f64,
    /// The mean over the held-out views of their PSNR once the render is brought to the
    /// view's own exposure (the least-squares gain per channel): the model's error without
    /// the part no model can know, an unseen frame's exposure and white balance.
    #[serde(default)]
    pub heldout_psnr_gain_aligned: f64,
    /// Each held-out view's scores (their means are `heldout_psnr` and `heldout_ssim`).
    #[serde(default)]
    pub heldout: Vec<HeldoutScore>,
    /// The exposure learnt per training view, a gain per channel (empty with
    /// `exposure = off`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub train_gains: Vec<[f32; 3]>,
    /// Iterations per second of this attempt's fit (from `resumed_from` where it resumed).
    pub iterations_per_s: f64,
    /// The iteration this attempt's fit resumed from (a checkpoint of an earlier attempt).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resumed_from: Option<usize>,
    pub stage_ms: std::collections::BTreeMap<String, f64>,
}

/// A view at training resolution, as float images.
struct TrainView {
    cam: Camera,
    pose: x0_kernels::splat::Pose,
    rgb: Vec<f32>,
    mask: Vec<bool>,
}

fn prepare(v: &View, s: u32) -> TrainView {
    let (w, h) = (v.width / s, v.height / s);
    let mut rgb = vec![0f32; (w * h * 3) as usize];
    let mut mask = vec![false; (w * h) as usize];
    for y in 0..h {
        for x in 0..w {
            let mut acc = [0f32; 3];
            let mut m = 0;
            for dy in 0..s {
                for dx in 0..s {
                    let p = ((y * s + dy) * v.width + x * s + dx) as usize;
                    for c in 0..3 {
                        acc[c] += v.rgb[p * 3 + c] as f32 / 255.0;
                    }
                    m += v.mask[p] as u32;
                }
            }
            let n = (s * s) as f32;
            let o = (y * w + x) as usize;
            for c in 0..3 {
                rgb[o * 3 + c] = acc[c] / n;
            }
            mask[o] = 2 * m >= s * s;
        }
    }
    let sf = 1.0 / s as f64;
    TrainView {
        cam: Camera {
            fx: v.k[0] * sf,
            fy: v.k[4] * sf,
            cx: v.k[2] * sf,
            cy: v.k[5] * sf,
            width: w,
            height: h,
            near: 1.0,
            far: 1e5,
        },
        pose: v.pose,
        rgb,
        mask,
    }
}

fn composite(t: &TrainView, bg: [f32; 3]) -> Vec<f32> {
    let mut out = t.rgb.clone();
    for (i, m) in t.mask.iter().enumerate() {
        if !m {
            out[i * 3..i * 3 + 3].copy_from_slice(&bg);
        }
    }
    out
}

/// Adam state of every parameter group, kept in step with the Gaussians: (first, second)
/// moments.
pub(crate) struct Optim {
    means: (Vec<f32>, Vec<f32>),
    scales: (Vec<f32>, Vec<f32>),
    quats: (Vec<f32>, Vec<f32>),
    opacity: (Vec<f32>, Vec<f32>),
    sh: (Vec<f32>, Vec<f32>),
}

impl Optim {
    fn new(n: usize, k: usize) -> Self {
        let z = |m: usize| (vec![0.0; m], vec![0.0; m]);
        Optim {
            means: z(n * 3),
            scales: z(n * 3),
            quats: z(n * 4),
            opacity: z(n),
            sh: z(n * k * 3),
        }
    }
}

/// Adam with a learning rate per element (the same update as the `adam_step` kernel).
fn adam(
    p: &mut [f32],
    g: &[f32],
    st: &mut (Vec<f32>, Vec<f32>),
    t: u32,
    lr: impl Fn(usize) -> f32,
) {
    adam_step(p, g, &mut st.0, &mut st.1, t, lr);
}

/// [`adam`] on moments `m` and `v` held apart (each view's exposure keeps its own).
fn adam_step(
    p: &mut [f32],
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    t: u32,
    lr: impl Fn(usize) -> f32,
) {
    let (b1, b2, eps) = (0.9f32, 0.999f32, 1e-15f32);
    let (bc1, bc2) = (1.0 - b1.powi(t as i32), 1.0 - b2.powi(t as i32));
    for i in 0..p.len() {
        let l = lr(i);
        if l == 0.0 {
            continue;
        }
        m[i] = b1 * m[i] + (1.0 - b1) * g[i];
        v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
        p[i] -= l * (m[i] / bc1) / ((v[i] / bc2).sqrt() + eps);
    }
}

/// Everything the fit carries from one iteration to the next: a checkpoint saves it whole,
/// so that a resumed fit continues exactly as the uninterrupted one would have.
pub(crate) struct FitState {
    /// The iteration about to run.
    pub iteration: usize,
    pub gaussians: Gaussians,
    pub gaussians_initial: usize,
    optim: Optim,
    /// View-space gradient statistics since the last density control.
    stats: DensifyStats,
    /// The training views' exposures (unit gains, untouched, with `exposure = off`).
    exposures: Exposures,
    /// Picks the view and the background of every iteration, and the split samples.
    rng: SplitMix,
    adam_t: u32,
    pub curve: Vec<CurvePoint>,
    /// Loss and PSNR summed since the last curve point, over `acc_n` iterations.
    loss_acc: f64,
    psnr_acc: f64,
    acc_n: usize,
}

impl FitState {
    fn new(init: Gaussians, seed: u64, views: usize) -> Self {
        FitState {
            exposures: Exposures::new(views),
            iteration: 0,
            gaussians_initial: init.len(),
            optim: Optim::new(init.len(), init.k()),
            stats: DensifyStats::new(init.len()),
            gaussians: init,
            rng: SplitMix(seed ^ 0x5eed),
            adam_t: 0,
            curve: Vec::new(),
            loss_acc: 0.0,
            psnr_acc: 0.0,
            acc_n: 0,
        }
    }
}

/// One iteration: a random training view on a random background, the loss's gradients,
/// Adam, density control, the curve.
fn step(
    engine: &Engine,
    train: &[TrainView],
    cfg: &FitConfig,
    extent: f64,
    st: &mut FitState,
) -> Result<(), FitError> {
    let it = st.iteration;
    let vi = (st.rng.next_u64() % train.len() as u64) as usize;
    let v = &train[vi];
    let bg = [
        st.rng.range(0.0, 1.0) as f32,
        st.rng.range(0.0, 1.0) as f32,
        st.rng.range(0.0, 1.0) as f32,
    ];
    let gain = (cfg.exposure == ExposureMode::PerView).then(|| st.exposures.gain(vi));
    let (gr, loss, step_psnr, d_log_gain) = gradients(engine, &st.gaussians, v, bg, cfg, gain)?;
    if gain.is_some() {
        st.exposures.update(vi, d_log_gain);
    }
    st.loss_acc += loss;
    st.psnr_acc += step_psnr;
    st.acc_n += 1;
    st.adam_t += 1;
    let frac = it as f64 / cfg.iterations.max(1) as f64;
    let (lr_mean0, lr_mean1) = (1.6e-4 * extent, 1.6e-6 * extent);
    let lr_mean = (lr_mean0.ln() * (1.0 - frac) + lr_mean1.ln() * frac).exp() as f32;
    let band = (it / cfg.sh_interval.max(1)).min(cfg.sh_degree as usize) as u32;
    update(
        &mut st.gaussians,
        &gr,
        &mut st.optim,
        st.adam_t,
        lr_mean,
        band,
    );
    // Density control.
    let densify_until = (cfg.densify_until * cfg.iterations as f64) as usize;
    if it < densify_until {
        st.stats.accumulate(&gr.mean2d_norm, &gr.radii);
        if it >= cfg.densify_from && it.is_multiple_of(cfg.densify_every) {
            // 3DGS measures the view-space gradient in NDC units: pixels × W/2.
            let thr = cfg.densify_grad / (0.5 * v.cam.width as f64);
            densify(
                &mut st.gaussians,
                &mut st.optim,
                &st.stats,
                thr as f32,
                extent,
                cfg.max_gaussians,
                &mut st.rng,
            );
            st.stats = DensifyStats::new(st.gaussians.len());
        }
    }
    if it.is_multiple_of(50) || it + 1 == cfg.iterations {
        st.curve.push(CurvePoint {
            iteration: it,
            loss: st.loss_acc / st.acc_n.max(1) as f64,
            psnr: st.psnr_acc / st.acc_n.max(1) as f64,
            gaussians: st.gaussians.len(),
        });
        st.loss_acc = 0.0;
        st.psnr_acc = 0.0;
        st.acc_n = 0;
    }
    Ok(())
}

/// The loss of one view's render, seen at the view's exposure `gain` (as it is without one),
/// against its composited image, and its gradients: (gradients, loss, PSNR, gradient of the
/// log gain).
fn gradients(
    engine: &Engine,
    g: &Gaussians,
    v: &TrainView,
    bg: [f32; 3],
    cfg: &FitConfig,
    gain: Option<[f32; 3]>,
) -> Result<(GaussianGrads, f64, f64, [f32; 3]), FitError> {
    let target = composite(v, bg);
    let (w, h) = (v.cam.width as usize, v.cam.height as usize);
    let npx = (w * h) as f64;
    let mut step_loss = 0.0;
    let mut step_psnr = 0.0;
    let mut d_log_gain = [0.0; 3];
    let (_, gr) = engine
        .render_then_backward(&Model::on_host(g), &v.cam, &v.pose, bg, &mut |out| {
            let seen = match gain {
                Some(gain) => exposure::apply(&out.color, &out.alpha, bg, gain),
                None => out.color.clone(),
            };
            let (loss, d_seen) = l1_dssim(&seen, &target, w, h, 3, cfg.lambda_dssim);
            let mut alpha = vec![0.0; w * h];
            let color = match gain {
                Some(gain) => {
                    let (color, dg) =
                        exposure::backward(&out.color, &out.alpha, bg, gain, &d_seen, &mut alpha);
                    d_log_gain = dg;
                    color
                }
                None => d_seen,
            };
            let mut mask_loss = 0.0;
            for i in 0..w * h {
                let d = out.alpha[i] - v.mask[i] as u8 as f32;
                mask_loss += d.abs() as f64;
                alpha[i] += (cfg.mask_weight * d.signum() as f64 / npx) as f32;
            }
            step_loss = loss + cfg.mask_weight * mask_loss / npx;
            step_psnr = psnr(&seen, &target, 3, None);
            PixelGrads {
                color,
                alpha,
                depth: vec![0.0; w * h],
            }
        })
        .map_err(|e| e.to_string())?;
    Ok((gr, step_loss, step_psnr, d_log_gain))
}

/// Adam on every parameter group, with the position LR `lr_mean` and the SH bands above
/// `band` frozen (DC at 2.5e-3, higher bands at a twentieth).
fn update(g: &mut Gaussians, gr: &GaussianGrads, opt: &mut Optim, t: u32, lr_mean: f32, band: u32) {
    let k = g.k();
    let mut means = flat3(&g.means);
    adam(&mut means, &flat3(&gr.means), &mut opt.means, t, |_| {
        lr_mean
    });
    let mut scales = flat3(&g.log_scales);
    adam(
        &mut scales,
        &flat3(&gr.log_scales),
        &mut opt.scales,
        t,
        |_| 5e-3,
    );
    let mut quats: Vec<f32> = g.quats.iter().flatten().copied().collect();
    let gq: Vec<f32> = gr.quats.iter().flatten().copied().collect();
    adam(&mut quats, &gq, &mut opt.quats, t, |_| 1e-3);
    adam(
        &mut g.opacity_logits,
        &gr.opacity_logits,
        &mut opt.opacity,
        t,
        |_| 5e-2,
    );
    let active = sh_coeffs(band);
    adam(&mut g.sh, &gr.sh, &mut opt.sh, t, |j| match (j / 3) % k {
        0 => 2.5e-3,
        c if c < active => 2.5e-3 / 20.0,
        _ => 0.0,
    });
    g.means = means.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
    g.log_scales = scales.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
    g.quats = quats.chunks(4).map(|c| [c[0], c[1], c[2], c[3]]).collect();
}

fn flat3(v: &[[f32; 3]]) -> Vec<f32> {
    v.iter().flatten().copied().collect()
}

/// Why a fit stopped without a model.
#[derive(Debug, thiserror::Error)]
pub enum FitError {
    /// `on_progress` asked to stop (a drain).
    #[error("cancelled")]
    Cancelled,
    #[error("{0}")]
    Failed(String),
}

impl From<String> for FitError {
    fn from(message: String) -> Self {
        FitError::Failed(message)
    }
}

/// What a fit made.
pub struct Fitted {
    pub gaussians: Gaussians,
    pub report: FitReport,
    /// The held-out views side by side with their renders, a row per view: the masked
    /// image, the render, their absolute difference ×4 (none without held-out views).
    pub heldout_sheet: Option<RgbImage>,
}

/// Fits a model to `views`, starting from `init`. `on_progress(iteration)` is called every
/// iteration (progress bars, cancellation checks: return false to stop). With `resume`, the
/// fit starts from the newest valid checkpoint of the same inputs, saves one every
/// `checkpoint_every` iterations and one when it is stopped.
pub fn fit(
    engine: &Engine,
    views: &[View],
    init: Gaussians,
    extent: f64,
    cfg: &FitConfig,
    on_progress: &mut dyn FnMut(usize) -> bool,
    resume: Option<&Resume>,
) -> Result<Fitted, FitError> {
    let t0 = std::time::Instant::now();
    let all: Vec<TrainView> = views
        .iter()
        .map(|v| prepare(v, cfg.downscale.max(1)))
        .collect();
    let (mut train, mut held, mut held_index) = (Vec::new(), Vec::new(), Vec::new());
    for (i, v) in all.into_iter().enumerate() {
        if is_heldout(cfg, i) {
            held.push(v);
            held_index.push(i);
        } else {
            train.push(v);
        }
    }
    if train.is_empty() {
        return Err(FitError::Failed(
            "no training views left after holding out every k-th view".into(),
        ));
    }
    init.check()?;
    // The inputs' fingerprint (every view's pixels hashed) only where checkpoints are kept.
    let ckpt = resume.map(|r| (r, checkpoint::fingerprint(cfg, views)));
    let mut st = (ckpt.as_ref())
        .and_then(|(r, fp)| checkpoint::newest(r, fp, cfg.iterations))
        .filter(|st| st.exposures.fits(train.len()))
        .unwrap_or_else(|| FitState::new(init, cfg.seed, train.len()));
    let resumed_from = (st.iteration > 0).then_some(st.iteration);
    let gaussians_initial = st.gaussians_initial;
    let start = st.iteration;
    for it in start..cfg.iterations {
        st.iteration = it;
        if !on_progress(it) {
            // A drain: leave the state behind for the next attempt, then stop.
            if let Some((r, fp)) = &ckpt {
                checkpoint::save(r, fp, &st);
            }
            return Err(FitError::Cancelled);
        }
        if let Some((r, fp)) = &ckpt
            && it > start
            && cfg.checkpoint_every > 0
            && it.is_multiple_of(cfg.checkpoint_every)
        {
            checkpoint::save(r, fp, &st);
        }
        step(engine, &train, cfg, extent, &mut st)?;
    }
    let FitState {
        gaussians: g,
        curve,
        exposures,
        ..
    } = st;
    let train_ms = t0.elapsed().as_secs_f64() * 1e3;
    let t1 = std::time::Instant::now();
    let heldout = score_views(engine, &g, &held, &held_index)?;
    let report = FitReport {
        config: cfg.clone(),
        device: serde_json::to_value(engine.info()).unwrap_or_default(),
        views_train: train.len(),
        views_heldout: held.len(),
        hull_voxel_mm: 0.0,
        extent_mm: extent,
        gaussians_initial,
        gaussians_final: g.len(),
        curve,
        heldout_psnr: heldout.mean(|s| s.psnr),
        heldout_ssim: heldout.mean(|s| s.ssim),
        heldout_psnr_gain_aligned: heldout.mean(|s| s.psnr_gain_aligned),
        heldout: heldout.scores.clone(),
        train_gains: match cfg.exposure {
            ExposureMode::Off => Vec::new(),
            ExposureMode::PerView => (0..train.len()).map(|i| exposures.gain(i)).collect(),
        },
        iterations_per_s: (cfg.iterations - start) as f64 / (train_ms / 1e3),
        resumed_from,
        stage_ms: [
            ("train".to_string(), train_ms),
            ("evaluate".to_string(), t1.elapsed().as_secs_f64() * 1e3),
        ]
        .into_iter()
        .collect(),
    };
    Ok(Fitted {
        gaussians: g,
        report,
        heldout_sheet: heldout.sheet,
    })
}

/// Whether the `i`-th view (in the order the views were loaded) is held out.
fn is_heldout(cfg: &FitConfig, i: usize) -> bool {
    cfg.holdout_every > 0 && i % cfg.holdout_every == cfg.holdout_every / 2
}

/// One held-out view's scores.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct HeldoutScore {
    /// The view's place among the loaded views (`up` then `down`, each in image-id order).
    pub view: usize,
    pub psnr: f64,
    pub ssim: f64,
    /// The PSNR with the render at the view's own exposure ([`exposure::best_gain`]).
    pub psnr_gain_aligned: f64,
}

/// A model's held-out views: their scores and the sheet of their images.
pub struct Heldout {
    pub scores: Vec<HeldoutScore>,
    pub sheet: Option<RgbImage>,
}

impl Heldout {
    fn mean(&self, f: impl Fn(&HeldoutScore) -> f64) -> f64 {
        if self.scores.is_empty() {
            f64::NAN
        } else {
            self.scores.iter().map(f).sum::<f64>() / self.scores.len() as f64
        }
    }
}

/// Renders `g` from every view in `held` (on black) and scores it against the composited
/// image; `index` is each view's place among the loaded views.
fn score_views(
    engine: &Engine,
    g: &Gaussians,
    held: &[TrainView],
    index: &[usize],
) -> Result<Heldout, FitError> {
    let model = engine
        .load(std::borrow::Cow::Borrowed(g))
        .map_err(|e| e.to_string())?;
    let bg = [0.0; 3];
    let (mut scores, mut rows) = (Vec::new(), Vec::new());
    for (v, &view) in held.iter().zip(index) {
        let out = engine
            .render(&model, &v.cam, &v.pose, bg)
            .map_err(|e| e.to_string())?;
        let target = composite(v, bg);
        let (w, h) = (v.cam.width as usize, v.cam.height as usize);
        let aligned = exposure::apply(
            &out.color,
            &out.alpha,
            bg,
            exposure::best_gain(&out.color, &target),
        );
        scores.push(HeldoutScore {
            view,
            psnr: psnr(&out.color, &target, 3, None),
            ssim: ssim_and_grad(&out.color, &target, w, h, 3).0,
            psnr_gain_aligned: psnr(&aligned, &target, 3, None),
        });
        rows.push(SheetRow {
            width: w,
            height: h,
            image: target,
            render: out.color,
        });
    }
    Ok(Heldout {
        scores,
        sheet: sheet(&rows),
    })
}

/// One held-out view on the sheet: its composited image and the render, RGB floats.
struct SheetRow {
    width: usize,
    height: usize,
    image: Vec<f32>,
    render: Vec<f32>,
}

/// Rows of (image, render, |difference| × 4), each row as tall as its view; every row as
/// wide as the widest.
fn sheet(rows: &[SheetRow]) -> Option<RgbImage> {
    let width = 3 * rows.iter().map(|r| r.width).max()?;
    let height: usize = rows.iter().map(|r| r.height).sum();
    let mut rgb = vec![0u8; width * height * 3];
    let byte = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    let mut y0 = 0;
    for SheetRow {
        width: w,
        height: h,
        image: target,
        render,
    } in rows
    {
        for y in 0..*h {
            for x in 0..*w {
                let i = (y * w + x) * 3;
                for c in 0..3 {
                    let (a, b) = (target[i + c], render[i + c]);
                    let row = (y0 + y) * width;
                    rgb[(row + x) * 3 + c] = byte(a);
                    rgb[(row + w + x) * 3 + c] = byte(b);
                    rgb[(row + 2 * w + x) * 3 + c] = byte(4.0 * (a - b).abs());
                }
            }
        }
        y0 += h;
    }
    Some(RgbImage {
        width: width as u32,
        height: height as u32,
        data: rgb,
    })
}

/// Clone (small) or split (large) Gaussians with a large mean view-space gradient; prune the
/// nearly transparent ones. Adam moments follow their Gaussians (new ones start at zero).
fn densify(
    g: &mut Gaussians,
    opt: &mut Optim,
    stats: &DensifyStats,
    thr: f32,
    extent: f64,
    cap: usize,
    rng: &mut SplitMix,
) {
    let k = g.k();
    let n = g.len();
    let mean = stats.mean_grad();
    let big = 0.01 * extent as f32;
    let mut keep = vec![true; n];
    let mut add: Vec<(usize, [f32; 3], f32)> = Vec::new(); // (source, mean, log-scale shrink)
    for i in 0..n {
        let op = 1.0 / (1.0 + (-g.opacity_logits[i]).exp());
        if op < 0.005 {
            keep[i] = false;
            continue;
        }
        if mean[i] < thr || n + add.len() >= cap {
            continue;
        }
        let smax = g.log_scales[i]
            .iter()
            .fold(f32::MIN, |a, b| a.max(*b))
            .exp();
        if smax <= big {
            add.push((i, g.means[i], 0.0));
        } else {
            // Split into two samples of the Gaussian, each 1.6× smaller.
            for _ in 0..2 {
                let s = g.log_scales[i].map(f32::exp);
                let q = g.quats[i];
                let r = x0_kernels::splat::cpu::quat_to_mat(&q.map(|v| v as f64));
                let z = [
                    rng.range(-1.0, 1.0),
                    rng.range(-1.0, 1.0),
                    rng.range(-1.0, 1.0),
                ];
                let mut m = g.means[i];
                for a in 0..3 {
                    m[a] += (0..3)
                        .map(|b| (r[a][b] * z[b] * s[b] as f64) as f32)
                        .sum::<f32>();
                }
                add.push((i, m, (1.6f32).ln()));
            }
            keep[i] = false;
        }
    }
    let mut out = Gaussians {
        sh_degree: g.sh_degree,
        ..Default::default()
    };
    let mut o2 = Optim::new(0, k);
    let push = |src: usize,
                mean: [f32; 3],
                shrink: f32,
                moments: bool,
                out: &mut Gaussians,
                o2: &mut Optim| {
        out.means.push(mean);
        out.log_scales.push(g.log_scales[src].map(|v| v - shrink));
        out.quats.push(g.quats[src]);
        out.opacity_logits.push(g.opacity_logits[src]);
        out.sh
            .extend_from_slice(&g.sh[src * k * 3..(src + 1) * k * 3]);
        let copy = |st: &(Vec<f32>, Vec<f32>), w: usize, dst: &mut (Vec<f32>, Vec<f32>)| {
            for j in 0..w {
                let (m, v) = if moments {
                    (st.0[src * w + j], st.1[src * w + j])
                } else {
                    (0.0, 0.0)
                };
                dst.0.push(m);
                dst.1.push(v);
            }
        };
        copy(&opt.means, 3, &mut o2.means);
        copy(&opt.scales, 3, &mut o2.scales);
        copy(&opt.quats, 4, &mut o2.quats);
        copy(&opt.opacity, 1, &mut o2.opacity);
        copy(&opt.sh, k * 3, &mut o2.sh);
    };
    for i in 0..n {
        if keep[i] {
            push(i, g.means[i], 0.0, true, &mut out, &mut o2);
        }
    }
    for (src, m, shrink) in add {
        push(src, m, shrink, false, &mut out, &mut o2);
    }
    *g = out;
    *opt = o2;
}
