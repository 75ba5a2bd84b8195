//! Onboarding: 3DGS object models from onboarding images.
//!
//! Static onboarding (COLMAP-free) takes the given poses; dynamic onboarding recovers them
//! with COLMAP ([`sfm`]) and brings them into the object frame. Both then share
//! [`hull`] (visual-hull initialisation), [`fit`] (3DGS fitting), [`loss`] (L1 + D-SSIM, PSNR)
//! and [`gsply`] (the standard 3DGS PLY).

#![forbid(unsafe_code)]
// Image and voxel math reads best with explicit indices.
#![allow(clippy::needless_range_loop)]

pub mod bank;
pub mod features;
pub mod fit;
pub mod gsply;
pub mod hull;
pub mod loss;
pub mod pca;
pub mod sfm;

use std::path::Path;

use serde::{Deserialize, Serialize};
use x0_kernels::engine::Engine;

use x0_bop::layout::DatasetLayout;

/// Where an object's onboarding poses come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OnboardSource {
    /// The posed static onboarding videos (`onboarding_static/obj_XXXXXX_{up,down}/`).
    Static,
    /// The dynamic video, poses recovered by COLMAP (`onboarding_dynamic/obj_XXXXXX/`).
    Dynamic,
}

impl OnboardSource {
    pub fn as_str(self) -> &'static str {
        match self {
            OnboardSource::Static => "static",
            OnboardSource::Dynamic => "dynamic",
        }
    }
}

impl std::fmt::Display for OnboardSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Parameters of an `onboard` job (as planned by `x0 plan`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct OnboardParams {
    pub dataset: std::path::PathBuf,
    pub obj_id: u32,
    pub source: OnboardSource,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fit: Option<fit::FitConfig>,
    /// How COLMAP is run (dynamic onboarding only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sfm: Option<sfm::SfmConfig>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bank: Option<bank::BankConfig>,
}

impl OnboardParams {
    pub fn config(&self) -> OnboardConfig {
        OnboardConfig {
            fit: self.fit.clone().unwrap_or_default(),
            sfm: self.sfm.clone().unwrap_or_default(),
            bank: self.bank.clone().unwrap_or_default(),
        }
    }
}

/// Everything an onboarding run is configured by.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct OnboardConfig {
    pub fit: fit::FitConfig,
    /// Dynamic onboarding only.
    pub sfm: sfm::SfmConfig,
    pub bank: bank::BankConfig,
}

/// What one onboarding produced (also in `train.json`, `bank.json` and `sfm.json`).
#[derive(Clone, Debug)]
pub struct OnboardReport {
    pub fit: fit::FitReport,
    pub bank: bank::BankReport,
    pub sfm: Option<sfm::SfmReport>,
}

/// What the caller of an onboarding hears, and where its fit keeps its checkpoints.
pub struct Hooks<'a> {
    /// Polled while COLMAP runs (dynamic onboarding): true stops it.
    pub cancel: &'a dyn Fn() -> bool,
    /// Called every fit iteration with its number: false stops the fit (a drain).
    pub progress: &'a mut dyn FnMut(usize) -> bool,
    /// The job's checkpoints: the fit resumes from them and saves into them.
    pub resume: Option<fit::Resume<'a>>,
}

impl<'a> Hooks<'a> {
    /// Progress only: never cancelled, no checkpoints.
    pub fn progress(progress: &'a mut dyn FnMut(usize) -> bool) -> Self {
        Hooks {
            cancel: &|| false,
            progress,
            resume: None,
        }
    }
}

/// `static` where the dataset has static onboarding for `obj_id`, else `dynamic`.
pub fn default_source(layout: &DatasetLayout, obj_id: u32) -> Result<OnboardSource, OnboardError> {
    use x0_bop::layout::Side;
    if layout.onboarding_static_dir(obj_id, Side::Up).is_dir() {
        Ok(OnboardSource::Static)
    } else if layout.onboarding_dynamic_dir(obj_id).is_dir() {
        Ok(OnboardSource::Dynamic)
    } else {
        Err(OnboardError::BadInput(format!(
            "object {obj_id}: no onboarding_static/obj_{obj_id:06}_up/ or onboarding_dynamic/obj_{obj_id:06}/ in {}",
            layout.root.display()
        )))
    }
}

/// Static onboarding of one object: visual hull → initial Gaussians → fit → feature bank;
/// writes `gaussians.ply`, `train.json`, `bank.x0fb` and `bank.json` into `out_dir` (each
/// atomically).
pub fn onboard_static(
    engine: &Engine,
    layout: &DatasetLayout,
    obj_id: u32,
    cfg: &OnboardConfig,
    out_dir: &Path,
    hooks: Hooks,
) -> Result<OnboardReport, OnboardError> {
    let t = std::time::Instant::now();
    let views = hull::load_static_views(layout, obj_id)?;
    let load_ms = t.elapsed().as_secs_f64() * 1e3;
    let (fit, bank) = fit_and_write(engine, &views, obj_id, cfg, out_dir, hooks, load_ms)?;
    Ok(OnboardReport {
        fit,
        bank,
        sfm: None,
    })
}

/// Dynamic onboarding of one object: COLMAP on the masked video → poses in the object frame
/// and metric scale → the same hull and fit as static onboarding. Writes `sfm/` (COLMAP's log
/// and text model), `sfm.json`, `poses.json` (the recovered poses in `scene_gt.json` form),
/// `gaussians.ply`, `train.json`, `bank.x0fb` and `bank.json`. `hooks.cancel` is polled while
/// COLMAP runs.
pub fn onboard_dynamic(
    engine: &Engine,
    layout: &DatasetLayout,
    obj_id: u32,
    cfg: &OnboardConfig,
    out_dir: &Path,
    hooks: Hooks,
) -> Result<OnboardReport, OnboardError> {
    let t = std::time::Instant::now();
    let work = out_dir.join("sfm");
    let (views, poses, sreport) =
        sfm::recover_views(layout, obj_id, &cfg.sfm, &work, hooks.cancel)?;
    let sfm_ms = t.elapsed().as_secs_f64() * 1e3;
    write_json_atomic(&out_dir.join("sfm.json"), &sreport)?;
    x0_bop::scene::write_scene_gt(&out_dir.join("poses.json"), &poses)?;
    let (mut report, bank) = fit_and_write(engine, &views, obj_id, cfg, out_dir, hooks, 0.0)?;
    report.stage_ms.insert("sfm".into(), sfm_ms);
    write_json_atomic(&out_dir.join("train.json"), &report)?;
    Ok(OnboardReport {
        fit: report,
        bank,
        sfm: Some(sreport),
    })
}

fn write_json_atomic<T: Serialize>(path: &Path, v: &T) -> Result<(), OnboardError> {
    let json = serde_json::to_vec_pretty(v).expect("serialisable");
    x0_core::fsutil::atomic_write(path, &json)
        .map_err(|e| OnboardError::Bop(x0_bop::BopError::io(path, e)))
}

/// Hull → initial Gaussians → fit → `gaussians.ply` and `train.json` → feature bank.
fn fit_and_write(
    engine: &Engine,
    views: &[hull::View],
    obj_id: u32,
    all: &OnboardConfig,
    out_dir: &Path,
    hooks: Hooks,
    load_ms: f64,
) -> Result<(fit::FitReport, bank::BankReport), OnboardError> {
    let cfg = &all.fit;
    let (on_progress, resume) = (hooks.progress, hooks.resume.as_ref());
    // Opened first: a wrong weight file fails the job at once, not after minutes of fitting.
    let extractor = features::Extractor::open(&all.bank.features, engine)?;
    let t = std::time::Instant::now();
    let h = hull::carve(views, cfg.hull_resolution);
    if h.centers.is_empty() {
        return Err(OnboardError::BadInput(format!(
            "object {obj_id}: the masks carve the visual hull away entirely (do the poses and masks agree?)"
        )));
    }
    let init = hull::init_gaussians(&h, cfg.sh_degree);
    let hull_ms = t.elapsed().as_secs_f64() * 1e3;
    let extent = h.half;
    let fit::Fitted {
        gaussians: g,
        mut report,
        heldout_sheet,
    } = fit::fit(engine, views, init, extent, cfg, on_progress, resume).map_err(|e| match e {
        fit::FitError::Cancelled => OnboardError::Cancelled,
        fit::FitError::Failed(m) => OnboardError::Fit(m),
    })?;
    if let Some(sheet) = heldout_sheet {
        sheet.write_png(&out_dir.join("heldout.png"))?;
    }
    report.hull_voxel_mm = h.voxel;
    report.stage_ms.insert("load".into(), load_ms);
    report.stage_ms.insert("hull".into(), hull_ms);
    gsply::write(&out_dir.join("gaussians.ply"), &g)?;
    let t = std::time::Instant::now();
    let b = bank::build(
        engine,
        &g,
        obj_id,
        &all.bank,
        &extractor.at_stride(all.bank.stride),
    )?;
    let bytes = b.to_bytes();
    x0_core::fsutil::atomic_write(&out_dir.join("bank.x0fb"), &bytes)
        .map_err(|e| OnboardError::Bop(x0_bop::BopError::io(&out_dir.join("bank.x0fb"), e)))?;
    let bank_ms = t.elapsed().as_secs_f64() * 1e3;
    let breport = bank::BankReport {
        extractor: b.extractor.clone(),
        templates: b.templates.len(),
        patches: b.len(),
        dim: b.dim,
        gmm_components: b.gmm.k(),
        nll_quantiles: b.nll_quantiles,
        bytes: bytes.len(),
        ms: bank_ms,
    };
    write_json_atomic(&out_dir.join("bank.json"), &breport)?;
    report.stage_ms.insert("bank".into(), bank_ms);
    write_json_atomic(&out_dir.join("train.json"), &report)?;
    Ok((report, breport))
}

#[derive(Debug, thiserror::Error)]
pub enum OnboardError {
    #[error(transparent)]
    Bop(#[from] x0_bop::BopError),
    #[error("{0}")]
    BadInput(String),
    #[error("fitting failed: {0}")]
    Fit(String),
    /// A drain stopped the fit or COLMAP; the job is released, not failed.
    #[error("cancelled")]
    Cancelled,
    /// COLMAP could not run or crashed (the message carries its log tail).
    #[error("{0}")]
    Sfm(String),
    #[error("{0}")]
    Timeout(String),
    #[error(transparent)]
    Bank(#[from] bank::BankError),
}
