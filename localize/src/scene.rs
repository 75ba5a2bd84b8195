//! The `eval` job: one test scene. Per target image and detection: the coarse pose (Agent A,
//! [`super::coarse`]), the signals C (confidence: silhouette IoU of the coarse pose times the
//! square root of its colour NCC), U (spread of the candidates that verify about as well as
//! the chosen one, and the disagreement with the temporal prediction) and S (novelty: the
//! crop's mean descriptor NLL above the bank's own 90th percentile), the route of Algorithm 1
//! (fast if C ≥ ε and U ≤ η; refine if S ≤ τ_s; else keep the coarse pose and flag it), and the
//! refinement (Agent B, [`super::refine`]). Writes the scene's BOP CSV (`results.csv`, the
//! image's wall time on every row), `routes.jsonl` and `stats.json`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use x0_kernels::engine::Engine;
use x0_kernels::splat::Gaussians;

use super::coarse::{Coarse, CoarseConfig, CoarseObject, Detection, Symmetry, coarse_pose};
use super::refine::{RefineConfig, refine};
use super::temporal::TemporalMode;
use x0_bop::Task;
use x0_bop::image::{Gray16Image, Mask, RgbImage};
use x0_bop::layout::{DatasetLayout, SceneLayout};
use x0_bop::results::Estimate;
use x0_bop::scene::{SceneCamera, camera_k, read_scene_camera, read_scene_gt};
use x0_onboard::bank::{FeatureBank, GradientColour};

/// Which detections go to the refinement.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum RoutePolicy {
    /// Algorithm 1: fast where confident and certain, refine where familiar, else flag.
    #[default]
    Adaptive,
    /// Refine every detection (ablation).
    Always,
    /// Coarse only (ablation).
    Never,
}

impl std::str::FromStr for RoutePolicy {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "adaptive" => Ok(RoutePolicy::Adaptive),
            "always" => Ok(RoutePolicy::Always),
            "never" => Ok(RoutePolicy::Never),
            other => Err(format!(
                "route `{other}`: expected adaptive, always or never"
            )),
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalConfig {
    pub coarse: CoarseConfig,
    pub refine: RefineConfig,
    pub route: RoutePolicy,
    /// ε: confidence needed for the fast path.
    pub eps_c: f64,
    /// η: candidate spread (rad) allowed on the fast path.
    pub eta_u: f64,
    /// τ_s: novelty (NLL above the bank's 90th percentile) up to which refinement is trusted.
    pub tau_s: f64,
    /// Detections kept per target object and image: inst_count + this many extra.
    pub extra_detections: usize,
    /// Adaptive routing's fast path starts in the coarse stage: a detection whose best
    /// proposed candidate already has C ≥ ε and U ≤ η skips the turns, the polish and the
    /// refinement (off: only the refinement is skipped).
    pub early_exit: bool,
    /// The fast path's confidence bar per object, calibrated in the scene: once an object has
    /// `calibration_min` detections that went the whole coarse path, its ε is
    /// `eps_relative` × their median C, within [`eps_min`, ε]. C depends on the object and on
    /// how well it was onboarded (a correct pose's C is 0.8–0.95), so one absolute ε lets one
    /// object's detections through and holds another's back. `None`: ε alone.
    ///
    /// [`eps_min`]: EvalConfig::eps_min
    pub eps_relative: Option<f64>,
    /// The calibrated ε never goes below this: an object whose detections reach only a low C
    /// (occluded, poorly onboarded) is the one that needs the refinement.
    pub eps_min: f64,
    /// Full-path detections of an object before its ε is calibrated.
    pub calibration_min: usize,
    /// The temporal block (video scenes).
    pub temporal: super::temporal::TemporalConfig,
    /// Use the scene's depth images where it has them (translation and verification).
    pub use_depth: bool,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            coarse: CoarseConfig::default(),
            refine: RefineConfig::default(),
            route: RoutePolicy::Adaptive,
            eps_c: 0.85,
            eta_u: 0.35,
            tau_s: 200.0,
            extra_detections: 1,
            early_exit: true,
            eps_relative: Some(0.97),
            eps_min: 0.7,
            calibration_min: 3,
            temporal: Default::default(),
            use_depth: true,
        }
    }
}

impl EvalConfig {
    /// An eval config from JSON (`x0 localize --config`): missing fields take their defaults,
    /// an unknown or mistyped one is an error naming its JSON path.
    pub fn from_json(text: &str) -> Result<EvalConfig, ConfigError> {
        let de = &mut serde_json::Deserializer::from_str(text);
        serde_path_to_error::deserialize(de).map_err(|e| ConfigError {
            json_path: e.path().to_string(),
            message: e.into_inner().to_string(),
        })
    }
}

/// A bad eval config: where in the JSON, and what was wrong.
#[derive(Debug, thiserror::Error)]
#[error("at JSON path `{json_path}`: {message}")]
pub struct ConfigError {
    pub json_path: String,
    pub message: String,
}

/// Parameters of an `eval` job (as planned by `x0 plan`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalParams {
    pub dataset: PathBuf,
    #[serde(default = "default_split")]
    pub split: String,
    pub scene_id: u32,
    /// `bop19` (localisation: the targets' objects and instance counts) or `bop24`
    /// (detection: every detection).
    #[serde(default)]
    pub task: Task,
    /// Detections JSON (COCO-style, BOP default detections); default: the dataset's
    /// `default_detections/*_{split}.json`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub detections: Option<PathBuf>,
    /// Use the GT visible masks as detections (diagnostics only).
    #[serde(default)]
    pub oracle_masks: bool,
    /// Where the objects' `onboard` artifacts are (default `RUN/onboarding`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub onboarding: Option<PathBuf>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub config: Option<EvalConfig>,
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

/// A video scene: `x0 synth --video` datasets say so in `x0_synth.json`.
fn is_video(layout: &DatasetLayout) -> bool {
    std::fs::read_to_string(layout.root.join("x0_synth.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v["config"]["video"].as_bool())
        .unwrap_or(false)
}

fn default_split() -> String {
    "test".into()
}

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Bop(#[from] x0_bop::BopError),
    #[error("{0}")]
    BadInput(String),
    #[error("{0}")]
    Missing(String),
    #[error("{0}")]
    Compute(String),
    #[error("cancelled")]
    Cancelled,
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
    /// `fast`, `refine`, `flag` (kept coarse), or `none` (no pose).
    pub route: String,
    pub source: String,
    pub inliers: usize,
    pub correspondences: usize,
    /// Colour NCC of the coarse pose's render against the crop.
    #[serde(default)]
    pub ncc_coarse: f64,
    pub iou_coarse: f64,
    pub iou_final: f64,
    pub refine_iterations: usize,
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
}

pub use x0_protocol::artifacts::SceneStats;

struct ObjectModel {
    gaussians: Gaussians,
    bank: FeatureBank,
    /// Found by rendering when the scene loads the object.
    symmetry: Symmetry,
}

fn load_object(dir: &Path, obj_id: u32) -> Result<ObjectModel, EvalError> {
    let d = dir.join(format!("obj_{obj_id:06}"));
    let ply = d.join("gaussians.ply");
    let bank = d.join("bank.x0fb");
    if !ply.is_file() || !bank.is_file() {
        return Err(EvalError::Missing(format!(
            "object {obj_id}: no onboarding artifacts in {} (expected gaussians.ply and bank.x0fb from its `onboard` job)",
            d.display()
        )));
    }
    let gaussians = x0_onboard::gsply::read(&ply).map_err(|e| EvalError::Missing(e.to_string()))?;
    let bank = FeatureBank::read(&bank).map_err(|e| EvalError::Missing(e.to_string()))?;
    if bank.obj_id != obj_id {
        return Err(EvalError::Missing(format!(
            "{}: the bank is of object {}, expected {obj_id}",
            d.display(),
            bank.obj_id
        )));
    }
    Ok(ObjectModel {
        gaussians,
        bank,
        symmetry: Symmetry::default(),
    })
}

/// A detection with its mask, before localisation.
struct Det {
    obj_id: u32,
    score: f64,
    bbox: [f64; 4],
    mask: Vec<bool>,
}

/// The default detections file of `split`, e.g. `default_detections/..._test.json`.
pub fn default_detections(layout: &DatasetLayout, split: &str) -> Result<PathBuf, EvalError> {
    let dir = layout.default_detections_dir();
    let mut found: Vec<PathBuf> = std::fs::read_dir(&dir)
        .map_err(|e| {
            EvalError::BadInput(format!(
                "{}: {e}; give the detections file explicitly, or use oracle masks",
                dir.display()
            ))
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().is_some_and(|x| x == "json")
                && p.file_stem()
                    .is_some_and(|s| s.to_string_lossy().ends_with(&format!("-{split}")))
        })
        .collect();
    found.sort();
    found.into_iter().next().ok_or_else(|| {
        EvalError::BadInput(format!(
            "{}: no detections file ending in -{split}.json",
            dir.display()
        ))
    })
}

/// Runs one scene; writes `results.csv`, `routes.jsonl` and `stats.json` into `out_dir`.
/// The image's depth in mm (0 = no reading) if the scene has a depth image for it: the raw
/// 16-bit values times the image's `depth_scale` from scene_camera.json.
fn read_depth(
    sl: &SceneLayout,
    camera: &SceneCamera,
    im_id: u32,
    width: u32,
    height: u32,
) -> Result<Option<Vec<f32>>, EvalError> {
    let Ok(path) = sl.find_image("depth", im_id) else {
        return Ok(None);
    };
    let d = Gray16Image::read_png(&path)?;
    if (d.width, d.height) != (width, height) {
        return Err(EvalError::BadInput(format!(
            "{}: a {}x{} depth image for a {width}x{height} RGB image",
            path.display(),
            d.width,
            d.height
        )));
    }
    let Some(scale) = camera.get(&im_id).and_then(|c| c.depth_scale) else {
        return Err(EvalError::BadInput(format!(
            "{}: image {im_id} has a depth image but no depth_scale (expected a positive \
             number, mm per depth unit)",
            sl.scene_camera().display()
        )));
    };
    Ok(Some(
        d.data.iter().map(|&v| (v as f64 * scale) as f32).collect(),
    ))
}

pub fn eval_scene(
    engine: &Engine,
    p: &EvalParams,
    onboarding_dir: &Path,
    out_dir: &Path,
    cancel: &dyn Fn() -> bool,
    log: &dyn Fn(&str),
) -> Result<SceneStats, EvalError> {
    let cfg = p.config.clone().unwrap_or_default();
    let layout = DatasetLayout::new(&p.dataset);
    let scene_dir = layout.scene_dir(&p.split, p.scene_id);
    let sl = SceneLayout::new(&scene_dir);
    // Only the cameras: a challenge test split has no scene_gt.json. The GT is read for the
    // oracle masks alone.
    let camera = read_scene_camera(&sl.scene_camera())?;
    // Targets of this scene: image → (object → instance count).
    let mut targets: BTreeMap<u32, BTreeMap<u32, u32>> = BTreeMap::new();
    match p.task {
        Task::Bop19 => {
            for t in x0_bop::scene::read_targets_bop19(&layout.targets_bop19_path())? {
                if t.scene_id == p.scene_id {
                    targets
                        .entry(t.im_id)
                        .or_default()
                        .insert(t.obj_id, t.inst_count);
                }
            }
        }
        Task::Bop24 => {
            for t in x0_bop::scene::read_targets_bop24(&layout.targets_bop24_path())? {
                if t.scene_id == p.scene_id {
                    targets.entry(t.im_id).or_default();
                }
            }
        }
    }
    // Detections per image.
    let mut dets: BTreeMap<u32, Vec<Det>> = BTreeMap::new();
    if p.oracle_masks {
        for (im_id, insts) in &read_scene_gt(&sl.scene_gt())? {
            if !targets.contains_key(im_id) {
                continue;
            }
            for (gt_id, g) in insts.iter().enumerate() {
                let mp = sl.mask_visib(*im_id, gt_id);
                let m = Mask::read_png(&mp)?;
                if let Some(bbox) = super::coarse::bbox_of(&m.data, m.width) {
                    dets.entry(*im_id).or_default().push(Det {
                        obj_id: g.obj_id,
                        score: 1.0,
                        bbox,
                        mask: m.data,
                    });
                }
            }
        }
    } else {
        let path = match &p.detections {
            Some(d) => d.clone(),
            None => default_detections(&layout, &p.split)?,
        };
        for (i, d) in x0_bop::detections::read_detections(&path)?
            .into_iter()
            .enumerate()
        {
            if d.scene_id != p.scene_id || !targets.contains_key(&d.image_id) {
                continue;
            }
            let Some(seg) = &d.segmentation else {
                return Err(EvalError::BadInput(format!(
                    "{}: [{i}] has no segmentation; x0 needs detection masks",
                    path.display()
                )));
            };
            let mask = seg
                .decode()
                .map_err(|m| EvalError::BadInput(format!("{}: [{i}]: {m}", path.display())))?;
            dets.entry(d.image_id).or_default().push(Det {
                obj_id: d.category_id,
                score: d.score,
                bbox: d.bbox,
                mask,
            });
        }
    }
    // Keep, per image and target object, the best inst_count + extra detections.
    let mut needed_objs = std::collections::BTreeSet::new();
    for (im_id, list) in dets.iter_mut() {
        let want = &targets[im_id];
        list.sort_by(|a, b| b.score.total_cmp(&a.score));
        let mut kept: BTreeMap<u32, usize> = BTreeMap::new();
        list.retain(|d| {
            let limit = match p.task {
                Task::Bop19 => match want.get(&d.obj_id) {
                    Some(n) => *n as usize + cfg.extra_detections,
                    None => 0,
                },
                Task::Bop24 => usize::MAX,
            };
            let c = kept.entry(d.obj_id).or_default();
            *c += 1;
            *c <= limit
        });
        needed_objs.extend(list.iter().map(|d| d.obj_id));
    }
    let mut models = BTreeMap::new();
    for &o in &needed_objs {
        let mut m = load_object(onboarding_dir, o)?;
        m.symmetry = Symmetry::of_model(engine, &m.gaussians, &m.bank, &cfg.coarse);
        tracing::info!(
            obj = o,
            turns = m.symmetry.turns.len(),
            axes = m.symmetry.axes.len(),
            "symmetries of the model"
        );
        models.insert(o, m);
    }
    log(&format!(
        "scene {}: {} images, {} detections of {} objects ({})",
        p.scene_id,
        targets.len(),
        dets.values().map(Vec::len).sum::<usize>(),
        needed_objs.len(),
        if p.oracle_masks {
            "oracle masks"
        } else {
            "detections file"
        }
    ));
    let mut estimates = Vec::new();
    let mut routes = Vec::new();
    let mut stats = SceneStats {
        scene_id: p.scene_id,
        ..Default::default()
    };
    let temporal_on = match cfg.temporal.mode {
        TemporalMode::On => true,
        TemporalMode::Off => false,
        TemporalMode::Auto => is_video(&layout),
    };
    let mut temporal = super::temporal::Temporal::new(cfg.temporal.clone());
    // For the closing smoothing pass: each tracked estimate's frame, its index in
    // `estimates`, and its detection's coarse result (the crop it is checked against).
    let mut track_frames: Vec<(super::temporal::TrackFrame, usize, Coarse, u32)> = Vec::new();
    let early_exit = cfg.route == RoutePolicy::Adaptive && cfg.early_exit;
    // Per object: the C of its detections that went the whole coarse path (ε's calibration).
    let mut full_path_c: BTreeMap<u32, Vec<f64>> = BTreeMap::new();
    let t_scene = Instant::now();
    for &im_id in targets.keys() {
        if cancel() {
            return Err(EvalError::Cancelled);
        }
        let t_img = Instant::now();
        let list = dets.remove(&im_id).unwrap_or_default();
        stats.images += 1;
        if list.is_empty() {
            continue;
        }
        let img = RgbImage::read(&sl.find_image("rgb", im_id)?)?;
        let k = camera_k(&sl.scene_camera(), &camera, im_id)?;
        let depth = if cfg.use_depth {
            read_depth(&sl, &camera, im_id, img.width, img.height)?
        } else {
            None
        };
        let mut img_est = Vec::new();
        let mut taken: Vec<usize> = Vec::new();
        for (di, d) in list.iter().enumerate() {
            if d.mask.len() != (img.width * img.height) as usize {
                return Err(EvalError::BadInput(format!(
                    "scene {} image {im_id}: a detection mask of {} pixels for a {}x{} image",
                    p.scene_id,
                    d.mask.len(),
                    img.width,
                    img.height
                )));
            }
            stats.detections += 1;
            let model = &models[&d.obj_id];
            let extractor = GradientColour {
                engine,
                stride: model.bank.stride,
            };
            let mut ms = BTreeMap::new();
            let t = Instant::now();
            let eps = calibrated_eps(&cfg, full_path_c.get(&d.obj_id).map_or(&[], Vec::as_slice));
            let run_coarse = |exit: Option<(f64, f64)>| {
                coarse_pose(
                    engine,
                    &CoarseObject {
                        model: &model.gaussians,
                        bank: &model.bank,
                        symmetry: &model.symmetry,
                    },
                    &extractor,
                    &Detection {
                        rgb: &img.data,
                        width: img.width,
                        height: img.height,
                        k,
                        mask: &d.mask,
                        bbox: d.bbox,
                        depth: depth.as_deref(),
                    },
                    &CoarseConfig {
                        early_exit: exit,
                        ..cfg.coarse.clone()
                    },
                    (p.scene_id as u64) << 32 | (im_id as u64) << 8 | di as u64,
                )
                .map_err(EvalError::Compute)
            };
            let to_na = |p: &x0_kernels::splat::Pose| {
                (
                    nalgebra::Matrix3::from_fn(|i, j| p.r[i][j]),
                    nalgebra::Vector3::new(p.t[0], p.t[1], p.t[2]),
                )
            };
            // The temporal prediction for a coarse pose's instance (nearest track of the
            // object), and its rotation from the pose up to symmetry (a symmetric twin of the
            // prediction agrees with it).
            let follow = |c: &Coarse| {
                let (r, t) = to_na(&c.pose);
                let track = temporal_on
                    .then(|| temporal.associate(d.obj_id, &t, &taken))
                    .flatten();
                let prediction = track.and_then(|i| temporal.predict(i, im_id as f64));
                let disagreement = prediction.as_ref().map(|pr| {
                    x0_core::geom::rotation_angle_between(&model.symmetry.nearest(&r, &pr.r), &pr.r)
                });
                (track, disagreement)
            };
            let mut coarse = run_coarse(early_exit.then_some((eps, cfg.eta_u)))?;
            // A fast answer that the track's prediction contradicts goes the whole coarse path
            // after all: the early exit never saw the turned candidates.
            let retracted = coarse
                .as_ref()
                .is_some_and(|c| c.early_exit && follow(c).1.is_some_and(|a| a > cfg.eta_u));
            if retracted {
                coarse = run_coarse(None)?;
            }
            if let Some(c) = coarse.as_ref().filter(|c| !c.early_exit) {
                full_path_c
                    .entry(d.obj_id)
                    .or_default()
                    .push(c.confidence());
            }
            ms.insert("coarse".to_string(), t.elapsed().as_secs_f64() * 1e3);
            let Some(c) = coarse else {
                routes.push(RouteRecord {
                    scene_id: p.scene_id,
                    im_id,
                    obj_id: d.obj_id,
                    det_score: d.score,
                    confidence: 0.0,
                    uncertainty: f64::NAN,
                    novelty: f64::NAN,
                    route: "none".into(),
                    source: "none".into(),
                    inliers: 0,
                    correspondences: 0,
                    ncc_coarse: 0.0,
                    iou_coarse: 0.0,
                    iou_final: 0.0,
                    refine_iterations: 0,
                    score: 0.0,
                    temporal: None,
                    prediction_disagreement: None,
                    ms,
                    coarse_ms: BTreeMap::new(),
                    confidence_initial: 0.0,
                    initial_change_deg: 0.0,
                    early_exit: false,
                    early_exit_retracted: retracted,
                    eps,
                });
                continue;
            };
            let (cr, _) = to_na(&c.pose);
            let (track, disagreement) = follow(&c);
            let confidence = c.confidence();
            // U: the spread of the hypotheses, and the disagreement with the prediction.
            let uncertainty = c.spread_rad.max(disagreement.unwrap_or(0.0));
            let novelty = c.novelty - model.bank.nll_quantiles[1] as f64;
            let route = match cfg.route {
                RoutePolicy::Never => "flag",
                RoutePolicy::Always => "refine",
                RoutePolicy::Adaptive if confidence >= eps && uncertainty <= cfg.eta_u => "fast",
                RoutePolicy::Adaptive if novelty <= cfg.tau_s => "refine",
                RoutePolicy::Adaptive => "flag",
            };
            let (mut pose, mut iou_final, mut iters) = (c.pose, c.iou, 0);
            if route == "refine" {
                let t = Instant::now();
                let (p2, rep) = refine(engine, &model.gaussians, &c.target(), &c.pose, &cfg.refine)
                    .map_err(EvalError::Compute)?;
                pose = p2;
                iters = rep.iterations;
                if rep.improved {
                    iou_final = rep.iou;
                }
                ms.insert("refine".to_string(), t.elapsed().as_secs_f64() * 1e3);
            }
            let mut temporal_action = None;
            let mut tracked = None;
            if temporal_on {
                let (r, t) = to_na(&pose);
                let conf = confidence.max(iou_final);
                let (idx, f) =
                    temporal.update(d.obj_id, track, im_id as f64, (r, t), conf, &model.symmetry);
                tracked = Some((idx, r, t, conf));
                taken.push(idx);
                let mut action = f.action;
                let predicted = x0_kernels::splat::Pose { r: f.r, t: f.t };
                // An outlier is replaced only when the prediction also explains this frame
                // better (render-and-compare on the crop): the track may be the one that is
                // wrong (a box's flip can win the window's majority).
                if action == "replaced" {
                    let target = c.target();
                    let g = &model.gaussians;
                    let ncc_w = cfg.coarse.ncc_weight;
                    let l_meas =
                        super::refine::render_score(engine, g, &target, &pose, 1.0, ncc_w).0;
                    let l_pred =
                        super::refine::render_score(engine, g, &target, &predicted, 1.0, ncc_w).0;
                    if l_meas <= l_pred {
                        action = "kept";
                    }
                }
                if action != "kept" {
                    pose = predicted;
                }
                temporal_action = Some(action.to_string());
            }
            let finite = pose
                .r
                .iter()
                .flatten()
                .chain(&pose.t)
                .all(|v| v.is_finite());
            let score = d.score * (0.25 + 0.75 * iou_final);
            if finite && pose.t[2] > 0.0 {
                let r = nalgebra::Matrix3::from_fn(|i, j| pose.r[i][j]);
                let (r, _) = x0_core::geom::nearest_rotation(&r);
                if let Some((track, mr, mt, confidence)) = tracked
                    && cfg.temporal.smooth
                {
                    let frame = super::temporal::TrackFrame {
                        track,
                        tau: im_id as f64,
                        r: mr,
                        t: mt,
                        confidence,
                        anchor_r: r,
                        symmetry: &model.symmetry,
                    };
                    let index = estimates.len() + img_est.len();
                    track_frames.push((frame, index, c.clone(), d.obj_id));
                }
                img_est.push(Estimate {
                    scene_id: p.scene_id,
                    im_id,
                    obj_id: d.obj_id,
                    score,
                    r: std::array::from_fn(|i| r[(i / 3, i % 3)]),
                    t: pose.t,
                    time: 0.0,
                });
            }
            *stats.routes.entry(route.to_string()).or_default() += 1;
            routes.push(RouteRecord {
                scene_id: p.scene_id,
                im_id,
                obj_id: d.obj_id,
                det_score: d.score,
                confidence,
                uncertainty,
                novelty,
                route: route.into(),
                source: c.source.into(),
                inliers: c.inliers,
                correspondences: c.correspondences,
                ncc_coarse: c.ncc,
                iou_coarse: c.iou,
                iou_final,
                refine_iterations: iters,
                score,
                temporal: temporal_action,
                prediction_disagreement: disagreement,
                ms,
                coarse_ms: c
                    .stage_ms
                    .iter()
                    .map(|(k, v)| (k.to_string(), *v))
                    .collect(),
                confidence_initial: c.initial_confidence,
                initial_change_deg: x0_core::geom::rotation_angle_between(
                    &to_na(&c.initial_pose).0,
                    &cr,
                )
                .to_degrees(),
                early_exit: c.early_exit,
                early_exit_retracted: retracted,
                eps,
            });
        }
        let secs = t_img.elapsed().as_secs_f64();
        for e in &mut img_est {
            e.time = secs;
        }
        estimates.extend(img_est);
    }
    if !track_frames.is_empty() {
        // The closing pass: each tracked frame's pose from its track's past and future
        // measurements, kept where it explains the frame's crop about as well.
        let frames: Vec<_> = track_frames.iter().map(|f| f.0.clone()).collect();
        let smoothed = super::temporal::smooth(&frames, &cfg.temporal);
        let mut extra_s: BTreeMap<u32, f64> = BTreeMap::new();
        let (mut kept, mut total) = (0usize, 0usize);
        let (mut overruled, mut overrules) = (0usize, 0usize);
        for ((frame, index, c, obj_id), sm) in track_frames.iter().zip(smoothed) {
            let (r, t) = (sm.r, sm.t);
            let t0 = Instant::now();
            let g = &models[obj_id].gaussians;
            let e = &mut estimates[*index];
            let current = x0_kernels::splat::Pose {
                r: std::array::from_fn(|i| std::array::from_fn(|j| e.r[i * 3 + j])),
                t: e.t,
            };
            let candidate = x0_kernels::splat::Pose {
                r: std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)])),
                t: [t[0], t[1], t[2]],
            };
            let target = c.target();
            let w = cfg.coarse.ncc_weight;
            let l_cur = super::refine::render_score(engine, g, &target, &current, 1.0, w).0;
            let l_new = super::refine::render_score(engine, g, &target, &candidate, 1.0, w).0;
            total += 1;
            overrules += usize::from(sm.overruled);
            let margin = if sm.overruled {
                cfg.temporal.smooth_overrule_margin
            } else {
                cfg.temporal.smooth_margin
            };
            tracing::debug!(
                im_id = frame.tau,
                obj_id,
                overruled = sm.overruled,
                l_cur,
                l_new,
                "closing pass"
            );
            if l_new.is_finite() && l_new <= l_cur + margin * l_cur.abs() {
                overruled += usize::from(sm.overruled);
                let (r, _) = x0_core::geom::nearest_rotation(&r);
                e.r = std::array::from_fn(|i| r[(i / 3, i % 3)]);
                e.t = candidate.t;
                kept += 1;
            }
            *extra_s.entry(frame.tau as u32).or_default() += t0.elapsed().as_secs_f64();
        }
        for e in &mut estimates {
            e.time += extra_s.get(&e.im_id).copied().unwrap_or(0.0);
        }
        stats.smoothed = Some((kept, total));
        stats.overruled = Some((overruled, overrules));
    }
    stats.estimates = estimates.len();
    stats.seconds_per_image = t_scene.elapsed().as_secs_f64() / stats.images.max(1) as f64;
    for r in &routes {
        for (k, v) in &r.ms {
            *stats.stage_ms.entry(k.clone()).or_default() += v;
        }
    }
    x0_bop::results::write_results(&out_dir.join("results.csv"), &estimates)?;
    let mut jl = String::new();
    for r in &routes {
        jl.push_str(&serde_json::to_string(r).expect("serialisable"));
        jl.push('\n');
    }
    let io = |p: &Path, e: std::io::Error| EvalError::Bop(x0_bop::BopError::io(p, e));
    x0_core::fsutil::atomic_write(&out_dir.join("routes.jsonl"), jl.as_bytes())
        .map_err(|e| io(&out_dir.join("routes.jsonl"), e))?;
    x0_core::fsutil::atomic_write(
        &out_dir.join("stats.json"),
        &serde_json::to_vec_pretty(&stats).expect("serialisable"),
    )
    .map_err(|e| io(&out_dir.join("stats.json"), e))?;
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_eval_config_refuses_unknown_keys_and_names_their_path() {
        let ok =
            EvalConfig::from_json(r#"{"coarse": {"turn_seeds": 0}, "route": "never"}"#).unwrap();
        assert_eq!(ok.route, RoutePolicy::Never);
        assert_eq!(ok.coarse.turn_seeds, 0);
        let typo = EvalConfig::from_json(r#"{"coarse": {"turn_sedes": 0}}"#).unwrap_err();
        assert_eq!(typo.json_path, "coarse");
        assert!(typo.message.contains("turn_sedes"), "{typo}");
        let mode = EvalConfig::from_json(r#"{"temporal": {"mode": "sometimes"}}"#).unwrap_err();
        assert_eq!(mode.json_path, "temporal.mode");
        let route = EvalConfig::from_json(r#"{"route": "fast"}"#).unwrap_err();
        assert_eq!(route.json_path, "route");
    }

    #[test]
    fn the_fast_path_bar_follows_the_object_once_calibrated() {
        let cfg = EvalConfig::default();
        // Too few full-path detections: ε itself.
        assert_eq!(calibrated_eps(&cfg, &[0.8, 0.81]), cfg.eps_c);
        // An object whose correct poses reach C ≈ 0.82: 0.97 of its median.
        let e = calibrated_eps(&cfg, &[0.83, 0.2, 0.82, 0.81]);
        assert!((e - 0.97 * 0.82).abs() < 1e-12, "{e}");
        // One that reaches more keeps ε: calibration never raises the bar.
        assert_eq!(calibrated_eps(&cfg, &[0.95, 0.96, 0.94]), cfg.eps_c);
        // One that reaches little is held to the floor.
        assert_eq!(calibrated_eps(&cfg, &[0.36, 0.6, 0.35]), cfg.eps_min);
        let off = EvalConfig {
            eps_relative: None,
            ..Default::default()
        };
        assert_eq!(calibrated_eps(&off, &[0.5, 0.5, 0.5]), cfg.eps_c);
    }
}
