//! How a worker runs a job: one [`JobRunner`] trait, implemented here for every job kind.
//! `compute` (burn a given CPU time, write a small artifact) is the load for queue tests and the
//! scaling benchmark; `onboard` and `eval` are filled in by their issues.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Why a job failed; decides retries (bad_input is never retried).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorClass {
    BadInput,
    Oom,
    DeviceError,
    Timeout,
    Internal,
    /// The worker was asked to stop (drain); the lease is released, not failed.
    Interrupted,
}

impl ErrorClass {
    pub fn as_str(self) -> &'static str {
        match self {
            ErrorClass::BadInput => "bad_input",
            ErrorClass::Oom => "oom",
            ErrorClass::DeviceError => "device_error",
            ErrorClass::Timeout => "timeout",
            ErrorClass::Internal => "internal",
            ErrorClass::Interrupted => "interrupted",
        }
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
}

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
        })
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

/// The runner for every built-in job kind, computing on the worker's pinned engine.
pub struct DefaultRunner {
    pub engine: std::sync::Arc<x0_kernels::engine::Engine>,
}

impl DefaultRunner {
    pub fn new(engine: x0_kernels::engine::Engine) -> Self {
        DefaultRunner {
            engine: std::sync::Arc::new(engine),
        }
    }
}

/// Parameters of a `compute` job.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ComputeParams {
    /// CPU time to burn, ms.
    pub ms: u64,
    /// Fail on every attempt (for failure-path tests).
    #[serde(default)]
    pub fail: bool,
    /// Wait instead of burning CPU: stands for time spent on a GPU (scaling benchmarks on
    /// machines with fewer cores than workers).
    #[serde(default)]
    pub sleep: bool,
}

impl JobRunner for DefaultRunner {
    fn run(&self, spec: &JobSpec, ctx: &JobContext) -> Result<JobOutcome, JobError> {
        match spec.kind.as_str() {
            "compute" => run_compute(spec, ctx),
            "onboard" => run_onboard(&self.engine, spec, ctx),
            "eval" => run_eval(&self.engine, spec, ctx),
            other => Err(JobError::new(
                ErrorClass::BadInput,
                format!("job kind `{other}`: expected onboard, eval or compute"),
            )),
        }
    }
}

fn run_onboard(
    engine: &x0_kernels::engine::Engine,
    spec: &JobSpec,
    ctx: &JobContext,
) -> Result<JobOutcome, JobError> {
    let p: crate::onboard::OnboardParams = serde_json::from_value(spec.params.clone())
        .map_err(|e| JobError::new(ErrorClass::BadInput, format!("onboard job parameters: {e}")))?;
    if p.source != "static" && p.source != "dynamic" {
        return Err(JobError::new(
            ErrorClass::BadInput,
            format!(
                "object {}: onboarding source {:?}; expected \"static\" or \"dynamic\"",
                p.obj_id, p.source
            ),
        ));
    }
    let cfg = p.config();
    ctx.log(&format!(
        "onboarding object {} ({}) from {} on {} ({} iterations)",
        p.obj_id,
        p.source,
        p.dataset.display(),
        engine.info().device,
        cfg.fit.iterations
    ));
    let layout = crate::bop::layout::DatasetLayout::new(&p.dataset);
    let mut progress = |it: usize| {
        if it.is_multiple_of(500) {
            ctx.log(&format!("iteration {it}"));
        }
        !ctx.cancelled()
    };
    let result = if p.source == "dynamic" {
        ctx.log(&format!(
            "recovering poses with COLMAP ({}, {} matcher); its log is sfm/colmap.log",
            cfg.sfm.colmap.display(),
            cfg.sfm.matcher
        ));
        crate::onboard::onboard_dynamic(
            engine,
            &layout,
            p.obj_id,
            &cfg,
            &ctx.out_dir,
            &|| ctx.cancelled(),
            &mut progress,
        )
        .inspect(|r| {
            if let Some(s) = &r.sfm {
                ctx.log(&format!(
                    "COLMAP registered {} of {} frames ({} points, {:.2} px mean reprojection error), scale {:.4} mm/unit from {} depth samples",
                    s.registered, s.frames, s.points, s.mean_reprojection_px, s.scale_mm_per_unit, s.scale_samples
                ));
            }
        })
    } else {
        crate::onboard::onboard_static(engine, &layout, p.obj_id, &cfg, &ctx.out_dir, &mut progress)
    };
    let report = result.map_err(|e| match e {
        crate::onboard::OnboardError::Fit(m) if m == "cancelled" => {
            JobError::new(ErrorClass::Interrupted, "interrupted by a drain")
        }
        crate::onboard::OnboardError::Bop(b) => JobError::new(ErrorClass::BadInput, b.to_string()),
        crate::onboard::OnboardError::BadInput(m) => JobError::new(ErrorClass::BadInput, m),
        crate::onboard::OnboardError::Timeout(m) => JobError::new(ErrorClass::Timeout, m),
        other => JobError::new(ErrorClass::Internal, other.to_string()),
    })?;
    ctx.log(&format!(
        "done: {} Gaussians, held-out PSNR {:.2} dB, SSIM {:.4}; feature bank: {} templates, {} patches",
        report.fit.gaussians_final,
        report.fit.heldout_psnr,
        report.fit.heldout_ssim,
        report.bank.templates,
        report.bank.patches
    ));
    Ok(JobOutcome {
        stage_ms: report.fit.stage_ms.clone(),
    })
}

fn run_eval(
    engine: &x0_kernels::engine::Engine,
    spec: &JobSpec,
    ctx: &JobContext,
) -> Result<JobOutcome, JobError> {
    use crate::eval::scene::EvalError;
    let p: crate::eval::scene::EvalParams = serde_json::from_value(spec.params.clone())
        .map_err(|e| JobError::new(ErrorClass::BadInput, format!("eval job parameters: {e}")))?;
    let onboarding = p
        .onboarding
        .clone()
        .unwrap_or_else(|| ctx.run_dir.join("onboarding"));
    let stats = crate::eval::scene::eval_scene(
        engine,
        &p,
        &onboarding,
        &ctx.out_dir,
        &|| ctx.cancelled(),
        &|l| ctx.log(l),
    )
    .map_err(|e| match e {
        EvalError::Cancelled => JobError::new(ErrorClass::Interrupted, "interrupted by a drain"),
        EvalError::Bop(b) => JobError::new(ErrorClass::BadInput, b.to_string()),
        EvalError::BadInput(m) => JobError::new(ErrorClass::BadInput, m),
        other => JobError::new(ErrorClass::Internal, other.to_string()),
    })?;
    ctx.log(&format!(
        "done: {} images, {} detections, {} estimates, routes {:?}, {:.2} s/image",
        stats.images, stats.detections, stats.estimates, stats.routes, stats.seconds_per_image
    ));
    Ok(JobOutcome {
        stage_ms: stats.stage_ms.clone(),
    })
}

fn run_compute(spec: &JobSpec, ctx: &JobContext) -> Result<JobOutcome, JobError> {
    let p: ComputeParams = serde_json::from_value(spec.params.clone())
        .map_err(|e| JobError::new(ErrorClass::BadInput, format!("compute params: {e}")))?;
    ctx.log(&format!(
        "compute {} attempt {}: burning {} ms",
        spec.key, spec.attempt, p.ms
    ));
    let start = Instant::now();
    let mut acc = 0x9E37_79B9_7F4A_7C15u64;
    let mut iterations = 0u64;
    while start.elapsed() < Duration::from_millis(p.ms) {
        if p.sleep {
            std::thread::sleep(
                Duration::from_millis(2)
                    .min(Duration::from_millis(p.ms).saturating_sub(start.elapsed())),
            );
        } else {
            for _ in 0..10_000 {
                acc = acc.rotate_left(5) ^ acc.wrapping_mul(0x2545_F491_4F6C_DD1D);
            }
        }
        iterations += 1;
        if ctx.cancelled() {
            ctx.log("interrupted");
            return Err(JobError::new(ErrorClass::Interrupted, "drain requested"));
        }
    }
    if p.fail {
        ctx.log("failing on purpose (params.fail = true)");
        return Err(JobError::new(
            ErrorClass::Internal,
            format!("compute job {} fails on purpose", spec.key),
        ));
    }
    let body = serde_json::json!({ "key": spec.key, "attempt": spec.attempt, "ms": p.ms, "iterations": iterations, "checksum": format!("{acc:016x}") });
    ctx.write_artifact("result.json", body.to_string().as_bytes())?;
    let mut outcome = JobOutcome::default();
    outcome
        .stage_ms
        .insert("compute".into(), start.elapsed().as_secs_f64() * 1e3);
    Ok(outcome)
}
