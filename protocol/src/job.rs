//! What a job is to the worker that runs it: the [`JobKind`]s and where their artifacts and
//! logs go in the run folder, the [`JobSpec`] a lease hands out, the [`JobContext`] it runs in,
//! the [`JobRunner`] trait that runs it and the [`ErrorClass`] that decides retries. The kinds'
//! work is in `x0-jobs`; this crate holds only the contract, so the queue and the worker loop
//! link neither the kernels nor the localisation.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};

/// The kinds of job a run holds. Stored in the queue as [`JobKind::as_str`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JobKind {
    /// One object: fit its 3DGS model and build its feature bank.
    Onboard,
    /// One test scene: localise its detections into the scene's BOP CSV.
    Eval,
    /// Burn a given time and write a small artifact: the load for queue tests and benchmarks.
    Compute,
}

impl JobKind {
    pub const ALL: [JobKind; 3] = [JobKind::Onboard, JobKind::Eval, JobKind::Compute];

    pub fn as_str(self) -> &'static str {
        match self {
            JobKind::Onboard => "onboard",
            JobKind::Eval => "eval",
            JobKind::Compute => "compute",
        }
    }

    /// The run folder's area for this kind's artifacts (`onboarding/`, `eval/`, `compute/`).
    pub fn area(self) -> &'static str {
        match self {
            JobKind::Onboard => "onboarding",
            JobKind::Eval => "eval",
            JobKind::Compute => "compute",
        }
    }

    /// The key of an object's onboarding job (`obj_000001`).
    pub fn onboard_key(obj_id: u32) -> String {
        format!("obj_{obj_id:06}")
    }

    /// The key of a scene's eval job (`000001`).
    pub fn eval_key(scene_id: u32) -> String {
        format!("{scene_id:06}")
    }

    /// The key of the `i`-th compute job, from 0 (`c000001`).
    pub fn compute_key(i: usize) -> String {
        format!("c{:06}", i + 1)
    }
}

impl std::fmt::Display for JobKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for JobKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        JobKind::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| format!("job kind `{s}`: expected onboard, eval or compute"))
    }
}

/// A job's promoted artifact folder, relative to the run folder (`onboarding/obj_000001`,
/// `eval/000001`). A kind this version does not know keeps its own name as the area.
pub fn job_dir(kind: &str, key: &str) -> String {
    let area = kind.parse::<JobKind>().map(JobKind::area).unwrap_or(kind);
    format!("{area}/{key}")
}

/// Where an attempt writes its artifacts before the coordinator promotes them.
pub fn attempt_dir(kind: &str, key: &str, attempt: i64) -> String {
    format!("{}.attempt-{attempt}.tmp", job_dir(kind, key))
}

/// A job's checkpoint folder, relative to the run folder (`checkpoints/onboarding/obj_000001`):
/// each attempt writes into its own `attempt-N/` below it; removed once the job completes.
pub fn checkpoint_dir(kind: &str, key: &str) -> String {
    format!("checkpoints/{}", job_dir(kind, key))
}

/// An attempt's log file, relative to the run folder.
pub fn attempt_log(kind: &str, key: &str, attempt: i64) -> String {
    format!("logs/{kind}/{key}/attempt-{attempt}.log")
}

/// Why a job failed; decides retries (bad_input is never retried).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorClass {
    BadInput,
    /// The storage failed (disk or quota full, stale NFS handle, I/O error, timeout): retried
    /// with backoff, as the content may well be fine.
    Storage,
    Oom,
    DeviceError,
    Timeout,
    Internal,
    /// The worker was asked to stop (drain); the lease is released, not failed.
    Interrupted,
    /// Set by the coordinator on the jobs it cancels because one they depend on failed.
    DependencyFailed,
}

impl ErrorClass {
    pub fn as_str(self) -> &'static str {
        match self {
            ErrorClass::BadInput => "bad_input",
            ErrorClass::Storage => "storage",
            ErrorClass::Oom => "oom",
            ErrorClass::DeviceError => "device_error",
            ErrorClass::Timeout => "timeout",
            ErrorClass::Internal => "internal",
            ErrorClass::Interrupted => "interrupted",
            ErrorClass::DependencyFailed => "dependency_failed",
        }
    }

    /// Every class, in declaration order (so `ALL[c.index()] == c`).
    pub const ALL: [ErrorClass; 8] = [
        ErrorClass::BadInput,
        ErrorClass::Storage,
        ErrorClass::Oom,
        ErrorClass::DeviceError,
        ErrorClass::Timeout,
        ErrorClass::Internal,
        ErrorClass::Interrupted,
        ErrorClass::DependencyFailed,
    ];

    /// The class's place in [`ErrorClass::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }

    /// The class named `s` (its `as_str`), as the database stores it.
    pub fn parse(s: &str) -> Option<ErrorClass> {
        ErrorClass::ALL.into_iter().find(|c| c.as_str() == s)
    }
    pub fn retryable(self) -> bool {
        !matches!(self, ErrorClass::BadInput)
    }
}

#[derive(Debug, thiserror::Error)]
#[error("{class:?}: {message}")]
pub struct JobError {
    pub class: ErrorClass,
    pub message: String,
}

impl JobError {
    pub fn new(class: ErrorClass, message: impl Into<String>) -> Self {
        JobError {
            class,
            message: message.into(),
        }
    }
}

/// What the coordinator handed out.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct JobSpec {
    pub kind: String,
    pub key: String,
    pub params: serde_json::Value,
    pub attempt: i64,
}

/// Where and how a job runs: artifacts go into `out_dir` (a temporary folder the coordinator
/// promotes on completion), log lines into the attempt's log file.
pub struct JobContext {
    pub run_dir: PathBuf,
    pub out_dir: PathBuf,
    pub cancel: std::sync::Arc<AtomicBool>,
    log: Mutex<Option<std::fs::File>>,
    /// The job's latest progress, which the attempt's heartbeats carry to the coordinator.
    progress: std::sync::Arc<Mutex<Option<Progress>>>,
    started: std::time::Instant,
    /// The job's checkpoints, where the worker keeps them (a job resumes from them).
    checkpoints: Option<x0_core::checkpoint::Checkpoints>,
}

/// How far a running job is: `done` of `total` units of its current `stage` (`fit`:
/// iterations, `images`), `elapsed_s` since the attempt started.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Progress {
    pub stage: String,
    pub done: u64,
    pub total: u64,
    pub elapsed_s: f64,
}

impl Progress {
    /// Seconds left at the pace so far; `None` before the first unit is done.
    pub fn eta_s(&self) -> Option<f64> {
        (self.done > 0 && self.total >= self.done)
            .then(|| self.elapsed_s / self.done as f64 * (self.total - self.done) as f64)
    }
}

impl std::fmt::Display for Progress {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} {}/{}", self.stage, self.done, self.total)?;
        match self.eta_s() {
            Some(s) => write!(f, ", {:.0} s left", s),
            None => Ok(()),
        }
    }
}

/// Where a job's progress is read from while it runs (the attempt's heartbeat).
pub type ProgressCell = std::sync::Arc<Mutex<Option<Progress>>>;

impl JobContext {
    pub fn new(
        run_dir: PathBuf,
        out_dir: PathBuf,
        log_path: PathBuf,
        cancel: std::sync::Arc<AtomicBool>,
    ) -> std::io::Result<Self> {
        if let Some(p) = log_path.parent() {
            std::fs::create_dir_all(p)?;
        }
        std::fs::create_dir_all(&out_dir)?;
        let f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)?;
        Ok(JobContext {
            run_dir,
            out_dir,
            cancel,
            log: Mutex::new(Some(f)),
            progress: Default::default(),
            started: std::time::Instant::now(),
            checkpoints: None,
        })
    }

    /// Keep checkpoints for the next attempt in `checkpoints` (a worker's jobs do).
    pub fn with_checkpoints(mut self, checkpoints: x0_core::checkpoint::Checkpoints) -> Self {
        self.checkpoints = Some(checkpoints);
        self
    }

    /// Where this attempt saves its checkpoints and finds its predecessors'.
    pub fn checkpoints(&self) -> Option<&x0_core::checkpoint::Checkpoints> {
        self.checkpoints.as_ref()
    }

    /// Record that `done` of `total` units of `stage` are done.
    pub fn set_progress(&self, stage: &str, done: u64, total: u64) {
        if let Ok(mut g) = self.progress.lock() {
            *g = Some(Progress {
                stage: stage.to_string(),
                done,
                total,
                elapsed_s: self.started.elapsed().as_secs_f64(),
            });
        }
    }

    /// The cell the progress is kept in, for the heartbeat beside the job.
    pub fn progress_cell(&self) -> ProgressCell {
        self.progress.clone()
    }

    /// Append a line to the attempt's log.
    pub fn log(&self, line: &str) {
        if let Ok(mut g) = self.log.lock()
            && let Some(f) = g.as_mut()
        {
            let _ = writeln!(f, "{line}");
        }
    }

    pub fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }

    /// Write an artifact into the output folder (fsynced; promotion makes it visible).
    pub fn write_artifact(&self, name: &str, bytes: &[u8]) -> Result<(), JobError> {
        let p = self.out_dir.join(name);
        let mut f = std::fs::File::create(&p)
            .map_err(|e| JobError::new(ErrorClass::Internal, format!("{}: {e}", p.display())))?;
        f.write_all(bytes)
            .and_then(|_| f.sync_all())
            .map_err(|e| JobError::new(ErrorClass::Internal, format!("{}: {e}", p.display())))
    }
}

/// Per-stage wall times (ms) reported with the completion.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct JobOutcome {
    pub stage_ms: BTreeMap<String, f64>,
}

/// Runs one job. Implementations must stop soon after `ctx.cancelled()` turns true.
pub trait JobRunner: Send + Sync {
    fn run(&self, spec: &JobSpec, ctx: &JobContext) -> Result<JobOutcome, JobError>;
}
