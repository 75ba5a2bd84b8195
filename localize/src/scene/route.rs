//! Algorithm 1's routing of one detection, from its signals C, U and S, the fast path's
//! per-object calibrated ε, and the record of each decision (`routes.jsonl`).

use super::{EvalConfig, RoutePolicy};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use x0_core::counts::DeviceCounts;

/// Where a detection went.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Route {
    /// Confident and certain: the coarse pose as it is.
    Fast,
    /// Familiar enough to refine: the refinement ran.
    Refine,
    /// Kept coarse and flagged (novel, or `--route never`).
    Flag,
    /// No pose.
    None,
}

impl Route {
    pub fn as_str(self) -> &'static str {
        match self {
            Route::Fast => "fast",
            Route::Refine => "refine",
            Route::Flag => "flag",
            Route::None => "none",
        }
    }

    /// The route of a detection with confidence C, uncertainty U and novelty S held to the
    /// fast-path bar `eps`: fast if C ≥ ε and U ≤ η, refine if S ≤ τ_s, else flag.
    pub fn choose(
        cfg: &EvalConfig,
        eps: f64,
        confidence: f64,
        uncertainty: f64,
        novelty: f64,
    ) -> Route {
        match cfg.route {
            RoutePolicy::Never => Route::Flag,
            RoutePolicy::Always => Route::Refine,
            RoutePolicy::Adaptive if confidence >= eps && uncertainty <= cfg.eta_u => Route::Fast,
            RoutePolicy::Adaptive if novelty <= cfg.tau_s => Route::Refine,
            RoutePolicy::Adaptive => Route::Flag,
        }
    }
}

/// The fast path's confidence bar for an object whose detections that went the whole coarse
/// path so far had confidences `full_path_c` ([`EvalConfig::eps_relative`]).
pub fn calibrated_eps(cfg: &EvalConfig, full_path_c: &[f64]) -> f64 {
    match cfg.eps_relative {
        Some(rel) if full_path_c.len() >= cfg.calibration_min.max(1) => {
            let mut v = full_path_c.to_vec();
            v.sort_by(f64::total_cmp);
            (rel * v[v.len() / 2]).clamp(cfg.eps_min.min(cfg.eps_c), cfg.eps_c)
        }
        _ => cfg.eps_c,
    }
}

/// One route record (`routes.jsonl`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RouteRecord {
    pub scene_id: u32,
    pub im_id: u32,
    pub obj_id: u32,
    pub det_score: f64,
    pub confidence: f64,
    pub uncertainty: f64,
    pub novelty: f64,
    pub route: Route,
    pub source: String,
    pub inliers: usize,
    pub correspondences: usize,
    /// Colour NCC of the coarse pose's render against the crop.
    #[serde(default)]
    pub ncc_coarse: f64,
    pub iou_coarse: f64,
    pub iou_final: f64,
    pub refine_iterations: usize,
    /// Whether the coarse stage's rival, refined too, verified better than the refined
    /// chosen pose and was taken (`None`: no rival was refined).
    #[serde(default)]
    pub rival_won: Option<bool>,
    pub score: f64,
    /// The temporal block's action (`fused`, `replaced`, `kept` (an outlier the prediction
    /// explained worse), `restart`, `new`), when it is on.
    #[serde(default)]
    pub temporal: Option<String>,
    /// Rotation angle (rad) between the coarse pose and the temporal prediction.
    #[serde(default)]
    pub prediction_disagreement: Option<f64>,
    pub ms: BTreeMap<String, f64>,
    /// The coarse stage's steps (ms): `match`, `verify`, `turns`, `polish` (their sum is
    /// `ms.coarse`, less the crop).
    #[serde(default)]
    pub coarse_ms: BTreeMap<String, f64>,
    /// IoU·√NCC of the best proposed candidate, before the turns and the polish, and the
    /// rotation (deg) from it to the coarse pose.
    #[serde(default)]
    pub confidence_initial: f64,
    #[serde(default)]
    pub initial_change_deg: f64,
    /// The coarse stage stopped after its first verification (adaptive routing's fast path).
    #[serde(default)]
    pub early_exit: bool,
    /// It had stopped early, but the track's prediction contradicted it: it ran again, whole.
    #[serde(default)]
    pub early_exit_retracted: bool,
    /// The fast path's confidence bar this detection met or missed (ε, or its object's
    /// calibrated one: `EvalConfig.eps_relative`).
    #[serde(default)]
    pub eps: f64,
    /// What the engine did for this detection: renders, and on a GPU kernel launches,
    /// uploads and device-to-host reads with their bytes.
    #[serde(default)]
    pub device: DeviceCounts,
    /// The descriptor the crop was described with (its bank's, which the scene checked
    /// against its own): e.g. `gradient-colour-v1/s4`, or the DINOv2 model, layer and
    /// weights' SHA-256.
    #[serde(default)]
    pub features: String,
}

impl RouteRecord {
    /// The record of a detection the coarse stage found no pose for.
    pub fn unlocalised(
        (scene_id, im_id, obj_id): (u32, u32, u32),
        det_score: f64,
        ms: BTreeMap<String, f64>,
        eps: f64,
        early_exit_retracted: bool,
    ) -> RouteRecord {
        RouteRecord {
            scene_id,
            im_id,
            obj_id,
            det_score,
            confidence: 0.0,
            uncertainty: f64::NAN,
            novelty: f64::NAN,
            route: Route::None,
            source: "none".into(),
            inliers: 0,
            correspondences: 0,
            ncc_coarse: 0.0,
            iou_coarse: 0.0,
            iou_final: 0.0,
            refine_iterations: 0,
            rival_won: None,
            score: 0.0,
            temporal: None,
            prediction_disagreement: None,
            ms,
            coarse_ms: BTreeMap::new(),
            confidence_initial: 0.0,
            initial_change_deg: 0.0,
            early_exit: false,
            early_exit_retracted,
            eps,
            device: DeviceCounts::default(),
            features: String::new(),
        }
    }
}
