//! How a run is planned: a dataset becomes one `onboard` job per object and one `eval` job per
//! test scene (waiting for the onboarding of the objects its targets name), and a benchmark
//! becomes N `compute` jobs. Each job's parameters are the typed parameters its runner reads
//! ([`OnboardParams`], [`EvalParams`], [`ComputeParams`]), serialised here and nowhere else.

use crate::exec::ComputeParams;
use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use x0_bop::layout::DatasetLayout;
use x0_bop::{BopError, Task};
use x0_localize::scene::EvalParams;
use x0_onboard::bank::BankConfig;
use x0_onboard::features::FeatureSpec;
use x0_onboard::fit::FitConfig;
use x0_onboard::{OnboardError, OnboardParams, OnboardSource};
use x0_protocol::job::JobKind;

/// Where the objects' onboarding poses come from, as the user chose it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum OnboardingChoice {
    /// Static where the dataset has the posed videos, else dynamic.
    #[default]
    Auto,
    Static,
    Dynamic,
}

impl OnboardingChoice {
    /// The source an object is onboarded from under this choice.
    pub fn resolve(
        self,
        layout: &DatasetLayout,
        obj_id: u32,
    ) -> Result<OnboardSource, OnboardError> {
        match self {
            OnboardingChoice::Auto => x0_onboard::default_source(layout, obj_id),
            OnboardingChoice::Static => Ok(OnboardSource::Static),
            OnboardingChoice::Dynamic => Ok(OnboardSource::Dynamic),
        }
    }
}

/// What to plan (the typed form of `x0 plan`'s options).
#[derive(Clone, Debug)]
pub struct PlanRequest {
    /// Onboard and evaluate this BOP dataset.
    pub dataset: Option<PathBuf>,
    pub split: String,
    /// Which targets file gives the scenes.
    pub task: Task,
    pub onboarding: OnboardingChoice,
    /// 3DGS training iterations per object.
    pub onboard_iterations: usize,
    /// Onboarding images are downscaled by this factor for training.
    pub onboard_downscale: u32,
    /// The banks' template edge, pixels (`None`: the bank's default).
    pub template_size: Option<u32>,
    /// Eval jobs use the GT visible masks as detections (diagnostics).
    pub oracle_masks: bool,
    /// This many `compute` jobs besides (or instead of) the dataset.
    pub compute: Option<usize>,
    pub compute_ms: u64,
    /// The first K compute jobs fail on every attempt.
    pub compute_fail: usize,
    pub compute_sleep: bool,
    /// Attempts per job before it is failed.
    pub max_attempts: i64,
    /// The eval jobs' detections file (default: the dataset's default detections).
    pub detections: Option<PathBuf>,
    /// The eval jobs' settings (default: `EvalConfig::default()` when the job runs).
    pub eval_config: Option<x0_localize::scene::EvalConfig>,
    /// The descriptor the onboarding jobs build banks with (the eval jobs' is in
    /// `eval_config`: the same, as `x0 plan` sets both from one set of flags).
    pub features: FeatureSpec,
}

/// One job of the plan, ready for the queue.
#[derive(Clone, Debug)]
pub struct PlannedJob {
    pub kind: JobKind,
    pub key: String,
    /// The kind's typed parameters as JSON.
    pub params: serde_json::Value,
    pub max_attempts: i64,
    /// Higher runs first: onboarding before evaluation.
    pub priority: i64,
    /// The jobs this one waits for.
    pub deps: Vec<(JobKind, String)>,
}

#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error(transparent)]
    Bop(#[from] BopError),
    #[error(transparent)]
    Onboard(#[from] OnboardError),
    #[error(
        "job {key}: its parameters cannot be written as JSON (is the dataset path UTF-8?): {source}"
    )]
    Params {
        key: String,
        source: serde_json::Error,
    },
    #[error("nothing to plan: give --dataset DIR and/or --compute COUNT")]
    Empty,
}

/// The jobs of a request, in the order they are added to the queue.
pub fn plan(req: &PlanRequest) -> Result<Vec<PlannedJob>, PlanError> {
    let mut jobs = Vec::new();
    if let Some(dataset) = &req.dataset {
        jobs.extend(plan_dataset(req, dataset)?);
    }
    if let Some(n) = req.compute {
        for i in 0..n {
            jobs.push(compute_job(req, i)?);
        }
    }
    if jobs.is_empty() {
        return Err(PlanError::Empty);
    }
    Ok(jobs)
}

fn plan_dataset(req: &PlanRequest, dataset: &PathBuf) -> Result<Vec<PlannedJob>, PlanError> {
    let layout = DatasetLayout::new(dataset);
    let mut info_path = layout.models_eval_dir().join("models_info.json");
    if !info_path.is_file() {
        info_path = layout.models_dir().join("models_info.json");
    }
    let info = x0_bop::models::read_models_info(&info_path)?;
    let mut jobs = Vec::new();
    for &obj_id in info.keys() {
        let source = req.onboarding.resolve(&layout, obj_id)?;
        jobs.push(onboard_job(req, dataset, obj_id, source)?);
    }
    let all_objects: BTreeSet<u32> = info.keys().copied().collect();
    for (scene_id, objs) in scene_objects(req.task, &layout, &all_objects)? {
        jobs.push(eval_job(req, dataset, scene_id, &objs)?);
    }
    Ok(jobs)
}

/// Each target scene and the objects its eval job needs onboarded: the targets' objects
/// (bop19), or every object of the dataset (bop24, where any detection may be evaluated).
fn scene_objects(
    task: Task,
    layout: &DatasetLayout,
    all_objects: &BTreeSet<u32>,
) -> Result<BTreeMap<u32, BTreeSet<u32>>, BopError> {
    let targets = task.targets_path(layout);
    let mut scene_objs: BTreeMap<u32, BTreeSet<u32>> = BTreeMap::new();
    match task {
        Task::Bop19 => {
            for t in x0_bop::scene::read_targets_bop19(&targets)? {
                scene_objs.entry(t.scene_id).or_default().insert(t.obj_id);
            }
        }
        Task::Bop24 => {
            for t in x0_bop::scene::read_targets_bop24(&targets)? {
                scene_objs
                    .entry(t.scene_id)
                    .or_default()
                    .extend(all_objects.iter().copied());
            }
        }
    }
    if scene_objs.is_empty() {
        return Err(BopError::Invalid {
            path: targets,
            message: "the targets list is empty; expected the test images (and, for bop19, objects) to evaluate".into(),
        });
    }
    Ok(scene_objs)
}

fn onboard_job(
    req: &PlanRequest,
    dataset: &std::path::Path,
    obj_id: u32,
    source: OnboardSource,
) -> Result<PlannedJob, PlanError> {
    let params = OnboardParams {
        dataset: dataset.to_path_buf(),
        obj_id,
        source,
        fit: Some(FitConfig {
            iterations: req.onboard_iterations,
            downscale: req.onboard_downscale,
            ..Default::default()
        }),
        sfm: None,
        // Planned as before (no `bank` key) for the built-in descriptor at the default size,
        // so that a re-plan of an older run changes nothing.
        bank: (req.features != FeatureSpec::default() || req.template_size.is_some()).then(|| {
            let d = BankConfig::default();
            BankConfig {
                features: req.features.clone(),
                template_size: req.template_size.unwrap_or(d.template_size),
                ..d
            }
        }),
    };
    let key = JobKind::onboard_key(obj_id);
    Ok(PlannedJob {
        kind: JobKind::Onboard,
        params: to_json(&key, &params)?,
        key,
        max_attempts: req.max_attempts,
        priority: 1,
        deps: vec![],
    })
}

fn eval_job(
    req: &PlanRequest,
    dataset: &std::path::Path,
    scene_id: u32,
    objs: &BTreeSet<u32>,
) -> Result<PlannedJob, PlanError> {
    let params = EvalParams {
        dataset: dataset.to_path_buf(),
        split: req.split.clone(),
        scene_id,
        task: req.task,
        detections: req.detections.clone(),
        oracle_masks: req.oracle_masks,
        onboarding: None,
        config: req.eval_config.clone(),
    };
    let key = JobKind::eval_key(scene_id);
    Ok(PlannedJob {
        kind: JobKind::Eval,
        params: to_json(&key, &params)?,
        key,
        max_attempts: req.max_attempts,
        priority: 0,
        deps: objs
            .iter()
            .map(|&o| (JobKind::Onboard, JobKind::onboard_key(o)))
            .collect(),
    })
}

fn compute_job(req: &PlanRequest, i: usize) -> Result<PlannedJob, PlanError> {
    let params = ComputeParams {
        ms: req.compute_ms,
        fail: i < req.compute_fail,
        sleep: req.compute_sleep,
    };
    let key = JobKind::compute_key(i);
    Ok(PlannedJob {
        kind: JobKind::Compute,
        params: to_json(&key, &params)?,
        key,
        max_attempts: req.max_attempts,
        priority: 0,
        deps: vec![],
    })
}

/// Parameters as JSON; fails only for a path that is not UTF-8.
fn to_json<T: serde::Serialize>(key: &str, params: &T) -> Result<serde_json::Value, PlanError> {
    serde_json::to_value(params).map_err(|source| PlanError::Params {
        key: key.to_string(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn request(features: FeatureSpec, template_size: Option<u32>) -> PlanRequest {
        PlanRequest {
            dataset: None,
            split: "test".into(),
            task: Task::Bop19,
            onboarding: OnboardingChoice::Static,
            onboard_iterations: 100,
            onboard_downscale: 2,
            template_size,
            oracle_masks: false,
            compute: None,
            compute_ms: 0,
            compute_fail: 0,
            compute_sleep: false,
            max_attempts: 3,
            detections: None,
            eval_config: None,
            features,
        }
    }

    fn bank_of(req: &PlanRequest) -> serde_json::Value {
        let job = onboard_job(req, Path::new("ds"), 3, OnboardSource::Static).unwrap();
        job.params["bank"].clone()
    }

    #[test]
    fn an_onboard_job_carries_a_bank_only_where_one_was_asked_for() {
        assert!(bank_of(&request(FeatureSpec::default(), None)).is_null());
        let b = bank_of(&request(FeatureSpec::default(), Some(224)));
        assert_eq!(b["template_size"], 224);
        assert_eq!(b["features"]["features"], "gradient");
        let spec = FeatureSpec {
            features: x0_onboard::features::Features::Dinov2,
            weights: Some("w.pth".into()),
            grid: x0_onboard::features::Grid::Shifted,
            pca: Some(16),
            ..Default::default()
        };
        let b = bank_of(&request(spec, None));
        assert_eq!(b["template_size"], BankConfig::default().template_size);
        assert_eq!(b["features"]["grid"], "shifted");
        assert_eq!(b["features"]["pca"], 16);
    }
}
