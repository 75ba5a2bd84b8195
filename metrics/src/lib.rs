//! `x0 eval`: BOP metrics that agree with the official toolkit (`scripts/eval_bop19_pose.py`,
//! `eval_bop24_pose.py`): MSSD, MSPD and VSD errors, 6D localization recall and AR (bop19), 6D detection AP (bop24), with the
//! toolkit's target handling, top-n and top-100 rules, matching and quirks.

#![forbid(unsafe_code)]

mod errors;
pub mod jitter;
mod load;
pub mod pose_error;
mod recall;
pub mod score;

use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;
use x0_bop::BopError;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Bop(#[from] BopError),
    /// The results file is not valid (`x0 eval` exits 1, as `x0 validate` does).
    #[error("{0}")]
    Invalid(String),
    /// The dataset, the targets or the options cannot be scored as given (exit 2).
    #[error("{0}")]
    Input(String),
}

pub use x0_bop::Task;

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ErrorKind {
    Vsd,
    Mssd,
    Mspd,
}

impl ErrorKind {
    pub fn name(self) -> &'static str {
        match self {
            ErrorKind::Vsd => "vsd",
            ErrorKind::Mssd => "mssd",
            ErrorKind::Mspd => "mspd",
        }
    }
}

#[derive(Clone, Debug)]
pub struct EvalOptions {
    pub results: PathBuf,
    pub dataset: PathBuf,
    /// Default: the results file name's split (and split type).
    pub split: Option<String>,
    /// Default: the dataset's `test_targets_bop19.json` or `test_targets_bop24.json`.
    pub targets: Option<PathBuf>,
    pub task: Task,
    /// Default: vsd, mssd, mspd for bop19; mssd, mspd for bop24.
    pub errors: Option<Vec<ErrorKind>>,
    /// VSD δ in mm (default 15, 5 for itodd).
    pub vsd_delta: Option<f64>,
}

impl EvalOptions {
    /// Scores `results` against `dataset` for `task` with every default: the file name's
    /// split, the dataset's targets file, the task's errors, the dataset's VSD δ.
    pub fn new(results: &Path, dataset: &Path, task: Task) -> Self {
        EvalOptions {
            results: results.to_path_buf(),
            dataset: dataset.to_path_buf(),
            split: None,
            targets: None,
            task,
            errors: None,
            vsd_delta: None,
        }
    }
}

/// Thresholds as the toolkit makes them with `numpy.arange` (start + i·step in f64).
pub fn fraction_thresholds() -> Vec<f64> {
    (0..10).map(|i| 0.05 + i as f64 * 0.05).collect()
}
pub(crate) fn mspd_thresholds() -> Vec<f64> {
    (1..=10).map(|i| (5 * i) as f64).collect()
}
pub(crate) fn mssd_mm_thresholds() -> Vec<f64> {
    (1..=10).map(|i| (2 * i) as f64).collect()
}

/// Scores of one error type (for VSD: every τ × θ pair).
#[derive(Clone, Debug, Serialize)]
pub struct ErrorScores {
    /// `vsd`, `mssd`, `mspd` or `mssd_mm`.
    pub error: String,
    pub thresholds: Vec<f64>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub vsd_taus: Vec<f64>,
    /// bop19: pooled recall per (τ,) θ; bop24: mAP over objects per θ.
    pub per_threshold: Vec<f64>,
    /// AR (bop19) or mAP (bop24) of this error type.
    pub average: f64,
    /// Per object: mean recall (bop19) or mean AP (bop24) over the thresholds.
    pub per_object: BTreeMap<u32, f64>,
    /// Per scene: mean recall over the thresholds (bop19 only).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub per_scene: BTreeMap<u32, f64>,
    /// Valid GT instances per object (bop19) or GTs with visibility ≥ 0.1 (bop24).
    pub targets_per_object: BTreeMap<u32, usize>,
}

#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub results: PathBuf,
    pub result_name: String,
    pub dataset: String,
    pub split: String,
    pub task: Task,
    /// The toolkit's final keys (`scores_bop19.json` / `scores_bop24.json`).
    pub scores: BTreeMap<String, f64>,
    pub errors: Vec<ErrorScores>,
    pub estimates_loaded: usize,
    pub estimates_evaluated: usize,
    pub target_images: usize,
    /// Warnings (e.g. a dataset name the toolkit does not know).
    pub notes: Vec<String>,
    pub seconds: f64,
}

/// Evaluate a results file: [`load`] (validate, models, targets, annotations) → [`errors`]
/// (raw errors per estimate and GT) → [`recall`] (valid GTs, matching, bop19 recall or bop24
/// AP, the final keys).
pub fn evaluate(opts: &EvalOptions) -> Result<EvalReport, EvalError> {
    evaluate_with_progress(opts, &|_, _| {})
}

/// As [`evaluate`], calling `progress(done, total)` as the target images' errors are computed
/// (from the worker threads, in any order of images; `done` counts up to `total`).
pub fn evaluate_with_progress(
    opts: &EvalOptions,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<EvalReport, EvalError> {
    let start = Instant::now();
    let l = load::load(opts)?;
    let per_image = errors::raw_errors(&l, opts.task, progress)?;
    let raw: Vec<&errors::RawErrors> = per_image.iter().flatten().collect();
    let gt = recall::gt_status(&l, opts.task)?;
    let error_scores = recall::error_scores(&l, opts.task, &raw, &gt);
    let scores = recall::final_scores(opts.task, &error_scores, l.average_time);
    Ok(EvalReport {
        results: opts.results.clone(),
        result_name: l.result_name.clone(),
        dataset: l.name.dataset.clone(),
        split: l.split.clone(),
        task: opts.task,
        scores,
        errors: error_scores,
        estimates_loaded: l.estimates_loaded,
        estimates_evaluated: raw.len(),
        target_images: l.ordered.len(),
        notes: l.notes.clone(),
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Write `scores_bop19.json` / `scores_bop24.json` (the toolkit's keys) and `x0_eval.json`
/// (everything) into `dir`.
pub fn write_report(dir: &Path, report: &EvalReport) -> Result<Vec<PathBuf>, BopError> {
    let name = match report.task {
        Task::Bop19 => "scores_bop19.json",
        Task::Bop24 => "scores_bop24.json",
    };
    let a = dir.join(name);
    x0_bop::write_json(&a, &report.scores)?;
    let b = dir.join("x0_eval.json");
    let text =
        serde_json::to_string_pretty(report).map_err(|e| BopError::invalid(&b, e.to_string()))?;
    x0_core::fsutil::atomic_write(&b, text.as_bytes()).map_err(|e| BopError::io(&b, e))?;
    Ok(vec![a, b])
}
