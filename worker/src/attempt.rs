//! One attempt of a job on this worker: prepare its folder and log, heartbeat beside it, run it
//! on a blocking thread, let a drain finish or interrupt it, then complete, fail or release it.

use crate::artifacts::{log_tail, manifest};
use crate::client::{CallError, Client};
use crate::shutdown::Shutdown;
use crate::{WorkerConfig, exit};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use x0_core::checkpoint::Checkpoints;
use x0_protocol::job::{
    ErrorClass, JobContext, JobError, JobOutcome, JobRunner, JobSpec, ProgressCell, checkpoint_dir,
};
use x0_protocol::wire::*;

/// How much of the attempt's log a failure carries.
const LOG_TAIL_BYTES: u64 = 64 * 1024;

/// One leased attempt of a job, from its lease to its report.
pub(crate) struct JobAttempt<'a> {
    /// The worker's settings (run folder, drain grace period).
    pub cfg: &'a WorkerConfig,
    /// The coordinator.
    pub client: &'a Arc<Client>,
    /// What the lease handed out.
    pub job: &'a LeasedJob,
    /// The fencing token every call about this attempt carries.
    pub r: &'a JobRef,
    /// How often to heartbeat (capped at a third of the lease's time to live).
    pub heartbeat_ms: u64,
}

/// The attempt's files in the run folder.
struct Paths {
    /// `KEY.attempt-N.tmp/`, promoted by the coordinator on completion.
    out_dir: PathBuf,
    log: PathBuf,
}

impl JobAttempt<'_> {
    /// Run the attempt to its end and report it: completed with its artifacts, failed with
    /// its class and log tail, or released after a drain. `Err` is the worker's exit code
    /// when the coordinator is gone.
    pub(crate) async fn run(
        &self,
        runner: &Arc<dyn JobRunner>,
        shutdown: &Shutdown,
    ) -> Result<(), i32> {
        let job = self.job;
        tracing::info!(kind = %job.kind, key = %job.key, attempt = job.attempt, "running");
        let paths = Paths {
            out_dir: self.cfg.run_dir.join(&job.out_dir),
            log: self.cfg.run_dir.join(&job.log_path),
        };
        let _ = std::fs::remove_dir_all(&paths.out_dir);
        let cancel = Arc::new(AtomicBool::new(false));
        let ctx = match JobContext::new(
            self.cfg.run_dir.clone(),
            paths.out_dir.clone(),
            paths.log.clone(),
            cancel.clone(),
        ) {
            Ok(c) => c.with_checkpoints(self.checkpoints()),
            Err(e) => {
                let message = format!("cannot prepare {}: {e}", paths.out_dir.display());
                self.fail(ErrorClass::Internal, message, String::new())
                    .await;
                return Ok(());
            }
        };
        let lost = Arc::new(AtomicBool::new(false));
        let hb = self.heartbeat(lost.clone(), cancel.clone(), ctx.progress_cell());
        let result = self.execute(runner, ctx, &cancel, shutdown).await;
        hb.abort();
        if lost.load(Ordering::SeqCst) {
            let _ = std::fs::remove_dir_all(&paths.out_dir);
            return Ok(());
        }
        self.report(result, &paths).await
    }

    /// Heartbeats, with the job's latest progress, until aborted; a stale lease (409) marks
    /// the attempt lost and cancels it.
    fn heartbeat(
        &self,
        lost: Arc<AtomicBool>,
        cancel: Arc<AtomicBool>,
        progress: ProgressCell,
    ) -> tokio::task::JoinHandle<()> {
        let (client, r) = (self.client.clone(), self.r.clone());
        let every = Duration::from_millis(self.heartbeat_ms.min(self.job.lease_ttl_ms / 3).max(50));
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(every).await;
                let body = HeartbeatRequest {
                    lease: r.clone(),
                    progress: progress.lock().ok().and_then(|p| p.clone()),
                };
                match client
                    .call::<_, serde_json::Value>("/heartbeat", Some(&body))
                    .await
                {
                    Ok(_) => {}
                    Err(CallError::Stale) => {
                        tracing::warn!(job = r.job_id, "lease lost; stopping the job");
                        lost.store(true, Ordering::SeqCst);
                        cancel.store(true, Ordering::SeqCst);
                        break;
                    }
                    Err(e) => tracing::warn!("heartbeat: {e}"),
                }
            }
        })
    }

    /// The job on a blocking thread. On a drain it gets the grace period to finish, then it is
    /// cancelled and awaited; a panic is an internal error.
    async fn execute(
        &self,
        runner: &Arc<dyn JobRunner>,
        ctx: JobContext,
        cancel: &AtomicBool,
        shutdown: &Shutdown,
    ) -> Result<JobOutcome, JobError> {
        let spec = JobSpec {
            kind: self.job.kind.clone(),
            key: self.job.key.clone(),
            params: self.job.params.clone(),
            attempt: self.job.attempt,
        };
        let handle = {
            let runner = runner.clone();
            tokio::task::spawn_blocking(move || {
                let r = runner.run(&spec, &ctx);
                drop(ctx);
                r
            })
        };
        tokio::pin!(handle);
        let grace = self.cfg.grace;
        let result = tokio::select! {
            r = &mut handle => r,
            _ = shutdown.requested() => {
                tracing::warn!(grace_s = grace.as_secs_f64(), "drain: letting the current job finish within the grace period");
                match tokio::time::timeout(grace, &mut handle).await {
                    Ok(r) => r,
                    Err(_) => {
                        cancel.store(true, Ordering::SeqCst);
                        (&mut handle).await
                    }
                }
            }
        };
        result.unwrap_or_else(|e| {
            Err(JobError::new(
                ErrorClass::Internal,
                format!("job panicked: {e}"),
            ))
        })
    }

    /// Tell the coordinator how the attempt ended.
    async fn report(&self, result: Result<JobOutcome, JobError>, paths: &Paths) -> Result<(), i32> {
        let key = &self.job.key;
        match result {
            Ok(outcome) => return self.complete(outcome, paths).await,
            Err(e) if e.class == ErrorClass::Interrupted => {
                let _ = std::fs::remove_dir_all(&paths.out_dir);
                match self
                    .client
                    .call::<_, serde_json::Value>("/release", Some(self.r))
                    .await
                {
                    Ok(_) => tracing::info!(key = %key, "released (drain)"),
                    Err(e) => tracing::warn!("release: {e}"),
                }
            }
            Err(e) => {
                let _ = std::fs::remove_dir_all(&paths.out_dir);
                tracing::warn!(key = %key, "failed: {e}");
                self.fail(
                    e.class,
                    e.message.clone(),
                    log_tail(&paths.log, LOG_TAIL_BYTES),
                )
                .await;
            }
        }
        Ok(())
    }

    /// Complete with the artifacts' manifest; a stale lease's folder is removed, an
    /// unreachable coordinator is the worker's transient exit.
    async fn complete(&self, outcome: JobOutcome, paths: &Paths) -> Result<(), i32> {
        let key = &self.job.key;
        let artifacts = match manifest(&paths.out_dir) {
            Ok(a) => a,
            Err(e) => {
                let message = format!("reading artifacts in {}: {e}", paths.out_dir.display());
                self.fail(
                    ErrorClass::Internal,
                    message,
                    log_tail(&paths.log, LOG_TAIL_BYTES),
                )
                .await;
                return Ok(());
            }
        };
        let c = CompleteRequest {
            lease: self.r.clone(),
            artifacts,
            stage_ms: outcome.stage_ms,
        };
        match self
            .client
            .call::<_, serde_json::Value>("/complete", Some(&c))
            .await
        {
            Ok(_) => {
                tracing::info!(key = %key, "done");
                // The job is done: no attempt will resume from its checkpoints.
                let _ = std::fs::remove_dir_all(&self.checkpoints().root);
            }
            Err(CallError::Stale) => {
                tracing::warn!(key = %key, "completion refused: the lease is stale (another attempt owns the job)");
                let _ = std::fs::remove_dir_all(&paths.out_dir);
            }
            Err(e @ (CallError::Unreachable(_) | CallError::Untrusted(_))) => {
                return Err(e.end("complete").unwrap_or(exit::TRANSIENT));
            }
            Err(e) => {
                tracing::error!(key = %key, "completion refused: {e}");
                self.fail(
                    ErrorClass::Internal,
                    e.to_string(),
                    log_tail(&paths.log, LOG_TAIL_BYTES),
                )
                .await;
            }
        }
        Ok(())
    }

    /// The job's checkpoint folder, as this attempt writes and reads it.
    fn checkpoints(&self) -> Checkpoints {
        let job = self.job;
        Checkpoints {
            root: (self.cfg.run_dir).join(checkpoint_dir(&job.kind, &job.key)),
            attempt: job.attempt,
        }
    }

    /// Report a failure (its class decides the retry); a failed report is logged.
    async fn fail(&self, class: ErrorClass, message: String, log_tail: String) {
        let f = FailRequest {
            lease: self.r.clone(),
            error_class: class,
            message,
            log_tail,
        };
        if let Err(err) = self
            .client
            .call::<_, serde_json::Value>("/fail", Some(&f))
            .await
        {
            tracing::warn!("fail: {err}");
        }
    }
}
