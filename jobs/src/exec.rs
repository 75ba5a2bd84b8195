//! The runner for every built-in job kind: `onboard` (x0-onboard), `eval` (x0-localize) and
//! `compute` (burn a given CPU time, write a small artifact: the load for queue tests and the
//! scaling benchmark).

use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};
use x0_protocol::job::{ErrorClass, JobContext, JobError, JobKind, JobOutcome, JobRunner, JobSpec};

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
        match spec.kind.parse::<JobKind>() {
            Ok(JobKind::Compute) => run_compute(spec, ctx),
            Ok(JobKind::Onboard) => run_onboard(&self.engine, spec, ctx),
            Ok(JobKind::Eval) => run_eval(&self.engine, spec, ctx),
            Err(message) => Err(JobError::new(ErrorClass::BadInput, message)),
        }
    }
}

fn run_onboard(
    engine: &x0_kernels::engine::Engine,
    spec: &JobSpec,
    ctx: &JobContext,
) -> Result<JobOutcome, JobError> {
    let p: x0_onboard::OnboardParams = serde_json::from_value(spec.params.clone())
        .map_err(|e| JobError::new(ErrorClass::BadInput, format!("onboard job parameters: {e}")))?;
    let cfg = p.config();
    ctx.log(&format!(
        "onboarding object {} ({}) from {} on {} ({} iterations)",
        p.obj_id,
        p.source,
        p.dataset.display(),
        engine.info().device,
        cfg.fit.iterations
    ));
    let layout = x0_bop::layout::DatasetLayout::new(&p.dataset);
    let total = cfg.fit.iterations as u64;
    let mut progress = |it: usize| {
        if it.is_multiple_of(500) {
            ctx.log(&format!("iteration {it}"));
        }
        if it.is_multiple_of(10) {
            ctx.set_progress("fit", it as u64, total);
        }
        !ctx.cancelled()
    };
    let log = |l: &str| ctx.log(l);
    let hooks = x0_onboard::Hooks {
        cancel: &|| ctx.cancelled(),
        progress: &mut progress,
        resume: (ctx.checkpoints()).map(|store| x0_onboard::fit::Resume { store, log: &log }),
    };
    let result = if p.source == x0_onboard::OnboardSource::Dynamic {
        ctx.log(&format!(
            "recovering poses with COLMAP ({}, {} matcher); its log is sfm/colmap.log",
            cfg.sfm.colmap.display(),
            cfg.sfm.matcher
        ));
        x0_onboard::onboard_dynamic(
            engine,
            &layout,
            p.obj_id,
            &cfg,
            &ctx.out_dir,
            hooks,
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
        x0_onboard::onboard_static(engine, &layout, p.obj_id, &cfg, &ctx.out_dir, hooks)
    };
    let report = result.map_err(|e| match e {
        x0_onboard::OnboardError::Cancelled => {
            JobError::new(ErrorClass::Interrupted, "interrupted by a drain")
        }
        x0_onboard::OnboardError::Bop(b) => bop_error(&b),
        x0_onboard::OnboardError::BadInput(m) => JobError::new(ErrorClass::BadInput, m),
        x0_onboard::OnboardError::Timeout(m) => JobError::new(ErrorClass::Timeout, m),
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
    use x0_localize::scene::EvalError;
    let p: x0_localize::scene::EvalParams = serde_json::from_value(spec.params.clone())
        .map_err(|e| JobError::new(ErrorClass::BadInput, format!("eval job parameters: {e}")))?;
    let onboarding = p
        .onboarding
        .clone()
        .unwrap_or_else(|| ctx.run_dir.join("onboarding"));
    let hooks = x0_localize::scene::Hooks {
        cancel: &|| ctx.cancelled(),
        log: &|l| ctx.log(l),
        progress: &|done, total| ctx.set_progress("images", done as u64, total as u64),
        checkpoints: ctx.checkpoints(),
    };
    let stats = x0_localize::scene::eval_scene(engine, &p, &onboarding, &ctx.out_dir, &hooks)
        .map_err(|e| match e {
            EvalError::Cancelled => {
                JobError::new(ErrorClass::Interrupted, "interrupted by a drain")
            }
            EvalError::Bop(b) => bop_error(&b),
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
    let mut reported = 0u64;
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
        // Its progress in ms burnt, as the real kinds report theirs (heartbeats carry it),
        // recorded every 10 ms rather than every pass of this hot loop.
        let burnt = (start.elapsed().as_millis() as u64).min(p.ms);
        if burnt / 10 != reported / 10 {
            reported = burnt;
            ctx.set_progress("compute ms", burnt, p.ms);
        }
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

/// A dataset or artifact error as a job error: `storage` (retried) where the storage failed,
/// `bad_input` (never retried, dependents cancelled) where the content is at fault.
fn bop_error(b: &x0_bop::BopError) -> JobError {
    let class = if b.is_transient() {
        ErrorClass::Storage
    } else {
        ErrorClass::BadInput
    };
    JobError::new(class, b.to_string())
}

#[cfg(test)]
mod error_class_tests {
    use super::*;

    #[test]
    fn a_full_disk_is_retried_and_a_bad_file_is_not() {
        let p = std::path::Path::new("results.csv");
        let full = x0_bop::BopError::io(p, std::io::Error::from_raw_os_error(28));
        assert_eq!(bop_error(&full).class, ErrorClass::Storage);
        assert!(bop_error(&full).class.retryable());
        let bad = x0_bop::BopError::invalid(p, "not a CSV");
        assert_eq!(bop_error(&bad).class, ErrorClass::BadInput);
        assert!(!bop_error(&bad).class.retryable());
    }
}
