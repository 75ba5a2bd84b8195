//! Onboarding: 3DGS object models from onboarding images.
//!
//! Built so far: static onboarding (COLMAP-free): [`hull`] (visual-hull initialisation),
//! [`fit`] (3DGS fitting), [`loss`] (L1 + D-SSIM, PSNR) and [`gsply`] (the standard 3DGS PLY).
//! Still to come: dynamic onboarding through COLMAP, and the feature bank.

// Image and voxel math reads best with explicit indices.
#![allow(clippy::needless_range_loop)]

pub mod fit;
pub mod gsply;
pub mod hull;
pub mod loss;

use std::path::Path;

use serde::{Deserialize, Serialize};
use x0_kernels::engine::Engine;

use crate::bop::layout::DatasetLayout;

/// Parameters of an `onboard` job (as planned by `x0 plan`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct OnboardParams {
    pub dataset: std::path::PathBuf,
    pub obj_id: u32,
    /// `static` (posed onboarding videos) or `dynamic` (SfM).
    pub source: String,
    #[serde(default)]
    pub fit: Option<fit::FitConfig>,
}

/// Static onboarding of one object: visual hull → initial Gaussians → fit; writes
/// `gaussians.ply` and `train.json` into `out_dir` (each atomically).
pub fn onboard_static(
    engine: &Engine,
    layout: &DatasetLayout,
    obj_id: u32,
    cfg: &fit::FitConfig,
    out_dir: &Path,
    on_progress: &mut dyn FnMut(usize) -> bool,
) -> Result<fit::FitReport, OnboardError> {
    let t = std::time::Instant::now();
    let views = hull::load_static_views(layout, obj_id)?;
    let load_ms = t.elapsed().as_secs_f64() * 1e3;
    let t = std::time::Instant::now();
    let h = hull::carve(&views, cfg.hull_resolution);
    if h.centers.is_empty() {
        return Err(OnboardError::BadInput(format!(
            "object {obj_id}: the masks carve the visual hull away entirely (do the poses and masks agree?)"
        )));
    }
    let init = hull::init_gaussians(&h, cfg.sh_degree);
    let hull_ms = t.elapsed().as_secs_f64() * 1e3;
    let extent = h.half;
    let (g, mut report) =
        fit::fit(engine, &views, init, extent, cfg, on_progress).map_err(OnboardError::Fit)?;
    report.hull_voxel_mm = h.voxel;
    report.stage_ms.insert("load".into(), load_ms);
    report.stage_ms.insert("hull".into(), hull_ms);
    gsply::write(&out_dir.join("gaussians.ply"), &g)?;
    let json = serde_json::to_vec_pretty(&report).expect("serialisable");
    crate::fsutil::atomic_write(&out_dir.join("train.json"), &json)
        .map_err(|e| crate::bop::BopError::io(&out_dir.join("train.json"), e))?;
    Ok(report)
}

#[derive(Debug, thiserror::Error)]
pub enum OnboardError {
    #[error(transparent)]
    Bop(#[from] crate::bop::BopError),
    #[error("{0}")]
    BadInput(String),
    #[error("fitting failed: {0}")]
    Fit(String),
}
