//! The `eval` job: one test scene. Per target image and detection: the coarse pose (Agent A,
//! [`super::coarse`]), the signals C (confidence: silhouette IoU of the coarse pose times the
//! square root of its colour NCC), U (spread of the candidates that verify about as well as
//! the chosen one, and the disagreement with the temporal prediction) and S (novelty: the
//! crop's mean descriptor NLL above the bank's own 90th percentile), the route of Algorithm 1
//! (fast if C ≥ ε and U ≤ η; refine if S ≤ τ_s; else keep the coarse pose and flag it), and the
//! refinement (Agent B, [`super::refine`]). Writes the scene's BOP CSV (`results.csv`, the
//! image's wall time on every row), `routes.jsonl` and `stats.json`.
//!
//! The steps, in [`eval_scene`]'s order: `detections` (targets, detections, depth), `run`
//! (each image's detections through coarse, route, refine and the temporal block), `closing`
//! (the closing pass on video), `output` (the files); `route` holds Algorithm 1's decision and
//! its record.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use x0_kernels::engine::{Engine, Model, SearchIndex};

use crate::coarse::{CoarseConfig, Symmetry};
use crate::refine::RefineConfig;
use crate::temporal::TemporalMode;
use x0_bop::Task;
use x0_bop::layout::DatasetLayout;
use x0_bop::scene::read_scene_camera;
use x0_onboard::bank::FeatureBank;
use x0_onboard::features::Extractor;

mod checkpoint;
mod closing;
mod detections;
mod output;
mod route;
mod run;

pub use detections::default_detections;
pub use route::{Route, RouteRecord, calibrated_eps};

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
    /// The refinement route also refines the coarse stage's rival (the best-verifying
    /// distinct candidate counted in U, [`crate::coarse::Coarse::rival`]) and keeps whichever
    /// refined pose verifies better.
    pub refine_rivals: bool,
    /// The descriptor crops are described with; it must be the one the banks were made with.
    pub features: x0_onboard::features::FeatureSpec,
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
            refine_rivals: true,
            features: Default::default(),
        }
    }
}

impl EvalConfig {
    /// An eval config from JSON (`x0 localize --eval-config`, `x0 plan --eval-config`): missing fields take their defaults,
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

pub use x0_protocol::artifacts::SceneStats;

pub(crate) struct ObjectModel {
    /// The 3DGS model, loaded once onto the engine's device for the whole scene.
    pub model: Model<'static>,
    pub bank: FeatureBank,
    /// The bank's descriptors made ready for search on the engine, once for the scene.
    pub index: SearchIndex,
    /// Found by rendering when the scene loads the object.
    pub symmetry: Symmetry,
}

fn load_object(
    engine: &Engine,
    dir: &Path,
    obj_id: u32,
    extractor: &Extractor,
) -> Result<ObjectModel, EvalError> {
    let d = dir.join(format!("obj_{obj_id:06}"));
    let ply = d.join("gaussians.ply");
    let bank = d.join("bank.x0fb");
    if !ply.is_file() || !bank.is_file() {
        return Err(EvalError::Missing(format!(
            "object {obj_id}: no onboarding artifacts in {} (expected gaussians.ply and bank.x0fb from its `onboard` job)",
            d.display()
        )));
    }
    let bank = FeatureBank::read(&bank).map_err(|e| EvalError::Missing(e.to_string()))?;
    if bank.obj_id != obj_id {
        return Err(EvalError::Missing(format!(
            "{}: the bank is of object {}, expected {obj_id}",
            d.display(),
            bank.obj_id
        )));
    }
    // Before any work on it: a bank of another extractor is refused.
    extractor
        .check(&bank)
        .map_err(|e| EvalError::BadInput(e.to_string()))?;
    let gaussians = x0_onboard::gsply::read(&ply).map_err(|e| EvalError::Missing(e.to_string()))?;
    let model = engine
        .load(std::borrow::Cow::Owned(gaussians))
        .map_err(|e| EvalError::Compute(format!("object {obj_id}: loading its model: {e}")))?;
    let index = engine
        .index(&bank.desc, bank.dim)
        .map_err(|e| EvalError::Compute(format!("object {obj_id}: indexing its bank: {e}")))?;
    Ok(ObjectModel {
        model,
        bank,
        index,
        symmetry: Symmetry::default(),
    })
}

/// What the caller of [`eval_scene`] hears while a scene runs.
pub struct Hooks<'a> {
    /// Polled before every image: true stops the scene (`EvalError::Cancelled`).
    pub cancel: &'a dyn Fn() -> bool,
    /// One line for the job's log.
    pub log: &'a dyn Fn(&str),
    /// After every image: (images done, images in the scene).
    pub progress: &'a dyn Fn(usize, usize),
    /// Where a record of every image done is kept, and an earlier attempt's are resumed
    /// from (a worker's `eval` job); `None`: the scene always starts at its first image.
    pub checkpoints: Option<&'a x0_core::checkpoint::Checkpoints>,
}

impl Hooks<'static> {
    /// Never cancelled, nothing logged, no progress.
    pub fn none() -> Self {
        Hooks {
            cancel: &|| false,
            log: &|_| {},
            progress: &|_, _| {},
            checkpoints: None,
        }
    }
}

/// Runs one scene; writes `results.csv`, `routes.jsonl` and `stats.json` into `out_dir`.
pub fn eval_scene(
    engine: &Engine,
    p: &EvalParams,
    onboarding_dir: &Path,
    out_dir: &Path,
    hooks: &Hooks,
) -> Result<SceneStats, EvalError> {
    let (cancel, log) = (hooks.cancel, hooks.log);
    let cfg = p.config.clone().unwrap_or_default();
    let layout = DatasetLayout::new(&p.dataset);
    let sl = layout.scene_layout(&p.split, p.scene_id);
    x0_bop::scene::refuse_unnamed_sensors(&sl)?;
    // Only the cameras: a challenge test split has no scene_gt.json. The GT is read for the
    // oracle masks alone.
    let camera = read_scene_camera(&sl.scene_camera())?;
    let targets = detections::scene_targets(p, &layout)?;
    let mut dets = detections::read_detections(p, &layout, &sl, &targets)?;
    let needed_objs = detections::keep_best(&mut dets, &targets, p.task, cfg.extra_detections);
    let extractor =
        Extractor::open(&cfg.features, engine).map_err(|e| EvalError::BadInput(e.to_string()))?;
    let models = load_models(engine, onboarding_dir, &needed_objs, &cfg, &extractor)?;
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
    let mut run = run::SceneRun {
        engine,
        p,
        cfg: &cfg,
        models: &models,
        extractor: &extractor,
        temporal_on: match cfg.temporal.mode {
            TemporalMode::On => true,
            TemporalMode::Off => false,
            TemporalMode::Auto => is_video(&layout),
        },
        temporal: crate::temporal::Temporal::new(cfg.temporal.clone()),
        estimates: Vec::new(),
        routes: Vec::new(),
        stats: SceneStats {
            scene_id: p.scene_id,
            ..Default::default()
        },
        tracked: Vec::new(),
        full_path_c: BTreeMap::new(),
    };
    let t_scene = Instant::now();
    let images: Vec<u32> = targets.keys().copied().collect();
    let ckpt = scene_checkpoints(p, onboarding_dir, &needed_objs, run.temporal_on, hooks)?;
    let resumed = (ckpt.as_ref())
        .map(|c| c.resume(&images, &mut run, log))
        .unwrap_or_default();
    let elapsed = || resumed.elapsed_s + t_scene.elapsed().as_secs_f64();
    for (k, &im_id) in images.iter().enumerate().skip(resumed.images) {
        if cancel() {
            return Err(EvalError::Cancelled);
        }
        let list = dets.remove(&im_id).unwrap_or_default();
        let n_dets = list.len();
        let mark = checkpoint::Mark::of(&run);
        run.image(im_id, list, &sl, &camera)?;
        if let Some(c) = &ckpt {
            c.save(im_id, &run, &mark, elapsed(), log);
        }
        progress(p.scene_id, k + 1, images.len(), n_dets, elapsed());
        (hooks.progress)(k + 1, images.len());
    }
    let run::SceneRun {
        mut estimates,
        routes,
        mut stats,
        tracked,
        ..
    } = run;
    if !tracked.is_empty() {
        closing::close(engine, &cfg, &models, &tracked, &mut estimates, &mut stats);
    }
    stats.estimates = estimates.len();
    stats.seconds_per_image = elapsed() / stats.images.max(1) as f64;
    for r in &routes {
        for (k, v) in &r.ms {
            *stats.stage_ms.entry(k.clone()).or_default() += v;
        }
    }
    log(&device_summary(&stats));
    output::write(out_dir, &estimates, &routes, &stats)?;
    Ok(stats)
}

/// One log line: what the engine did per detection, on average over the scene.
fn device_summary(stats: &SceneStats) -> String {
    let (d, n) = (&stats.device, stats.detections.max(1) as f64);
    let mb = |b: u64| b as f64 / n / 1e6;
    format!(
        "scene {}: per detection {:.1} renders, {:.0} kernel launches, {:.1} uploads ({:.2} MB), {:.1} reads ({:.2} MB)",
        stats.scene_id,
        d.renders as f64 / n,
        d.launches as f64 / n,
        d.uploads as f64 / n,
        mb(d.upload_bytes),
        d.reads as f64 / n,
        mb(d.read_bytes),
    )
}

/// The scene's checkpoints where the caller keeps them, unless the temporal block is on
/// (its state is not saved: such a scene starts at its first image, and says so).
fn scene_checkpoints<'a>(
    p: &EvalParams,
    onboarding_dir: &Path,
    objects: &std::collections::BTreeSet<u32>,
    temporal_on: bool,
    hooks: &Hooks<'a>,
) -> Result<Option<checkpoint::SceneCheckpoints<'a>>, EvalError> {
    let Some(store) = hooks.checkpoints else {
        return Ok(None);
    };
    if temporal_on {
        (hooks.log)(
            "the temporal block is on: this video scene is not checkpointed and starts at its first image",
        );
        return Ok(None);
    }
    Ok(Some(checkpoint::SceneCheckpoints {
        store,
        fingerprint: checkpoint::fingerprint(p, onboarding_dir, objects)?,
    }))
}

/// Each needed object's onboarding artifacts, with its symmetries found by rendering.
fn load_models(
    engine: &Engine,
    onboarding_dir: &Path,
    objects: &std::collections::BTreeSet<u32>,
    cfg: &EvalConfig,
    extractor: &Extractor,
) -> Result<BTreeMap<u32, ObjectModel>, EvalError> {
    let mut models = BTreeMap::new();
    for &o in objects {
        let mut m = load_object(engine, onboarding_dir, o, extractor)?;
        m.symmetry = Symmetry::of_model(engine, &m.model, &m.bank, &cfg.coarse);
        tracing::info!(
            obj = o,
            turns = m.symmetry.turns.len(),
            axes = m.symmetry.axes.len(),
            near_axes = m.symmetry.near_axes.len(),
            shape_turns = m.symmetry.shape_turns.len(),
            "symmetries of the model"
        );
        models.insert(o, m);
    }
    Ok(models)
}

/// One line per image done, with the time left at the scene's pace so far (a scene of a
/// large dataset takes minutes to hours on a CPU), as a job's progress reads in `x0 status`.
fn progress(scene_id: u32, done: usize, total: usize, detections: usize, elapsed_s: f64) {
    let p = x0_protocol::job::Progress {
        stage: "images".into(),
        done: done as u64,
        total: total as u64,
        elapsed_s,
    };
    tracing::info!(
        scene = scene_id,
        detections,
        elapsed_s = format!("{elapsed_s:.0}"),
        "{p}"
    );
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
        assert_eq!(typo.json_path, "coarse.turn_sedes");
        assert!(typo.message.contains("unknown field"), "{typo}");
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
