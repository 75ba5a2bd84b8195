//! One attempt of a job on this worker: prepare its folder and log, heartbeat beside it, run it
//! on a blocking thread, let a drain finish or interrupt it, then complete, fail or release it.

use crate::artifacts::{log_tail, manifest};
use crate::client::{CallError, Client};
use crate::shutdown::Shutdown;
use crate::{WorkerConfig, exit};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use x0_protocol::job::{ErrorClass, JobContext, JobRunner, JobSpec};
use x0_protocol::wire::*;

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

impl JobAttempt<'_> {
    /// Run the attempt to its end and report it: completed with its artifacts, failed with
    /// its class and log tail, or released after a drain. `Err` is the worker's exit code
    /// when the coordinator is gone.
    pub(crate) async fn run(
        &self,
        runner: &Arc<dyn JobRunner>,
        shutdown: &Shutdown,
    ) -> Result<(), i32> {
        let (cfg, client, job, r) = (self.cfg, self.client, self.job, self.r);
        tracing::info!(kind = %job.kind, key = %job.key, attempt = job.attempt, "running");
        let out_dir = cfg.run_dir.join(&job.out_dir);
        let log_path = cfg.run_dir.join(&job.log_path);
        let _ = std::fs::remove_dir_all(&out_dir);
        let cancel = Arc::new(AtomicBool::new(false));
        let ctx = match JobContext::new(
            cfg.run_dir.clone(),
            out_dir.clone(),
            log_path.clone(),
            cancel.clone(),
        ) {
            Ok(c) => c,
            Err(e) => {
                let f = fail_request(
                    r,
                    ErrorClass::Internal,
                    format!("cannot prepare {}: {e}", out_dir.display()),
                    String::new(),
                );
                let _ = client.call::<_, serde_json::Value>("/fail", Some(&f)).await;
                return Ok(());
            }
        };
        // Heartbeats.
        let lost = Arc::new(AtomicBool::new(false));
        let hb = {
            let (client, r, lost, cancel) =
                (client.clone(), r.clone(), lost.clone(), cancel.clone());
            let every = Duration::from_millis(self.heartbeat_ms.min(job.lease_ttl_ms / 3).max(50));
            tokio::spawn(async move {
                loop {
                    tokio::time::sleep(every).await;
                    match client
                        .call::<_, serde_json::Value>("/heartbeat", Some(&r))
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
        };
        let spec = JobSpec {
            kind: job.kind.clone(),
            key: job.key.clone(),
            params: job.params.clone(),
            attempt: job.attempt,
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
        let result = tokio::select! {
            r = &mut handle => r,
            _ = shutdown.requested() => {
                tracing::warn!(grace_s = cfg.grace.as_secs_f64(), "drain: letting the current job finish within the grace period");
                match tokio::time::timeout(cfg.grace, &mut handle).await {
                    Ok(r) => r,
                    Err(_) => {
                        cancel.store(true, Ordering::SeqCst);
                        (&mut handle).await
                    }
                }
            }
        };
        hb.abort();
        let result = result.unwrap_or_else(|e| {
            Err(x0_protocol::job::JobError::new(
                ErrorClass::Internal,
                format!("job panicked: {e}"),
            ))
        });
        if lost.load(Ordering::SeqCst) {
            let _ = std::fs::remove_dir_all(&out_dir);
            return Ok(());
        }
        match result {
            Ok(outcome) => {
                let arts = match manifest(&out_dir) {
                    Ok(a) => a,
                    Err(e) => {
                        let f = fail_request(
                            r,
                            ErrorClass::Internal,
                            format!("reading artifacts in {}: {e}", out_dir.display()),
                            log_tail(&log_path, 64 * 1024),
                        );
                        let _ = client.call::<_, serde_json::Value>("/fail", Some(&f)).await;
                        return Ok(());
                    }
                };
                let c = CompleteRequest {
                    worker_id: r.worker_id.clone(),
                    job_id: r.job_id,
                    attempt: r.attempt,
                    artifacts: arts,
                    stage_ms: outcome.stage_ms,
                };
                match client
                    .call::<_, serde_json::Value>("/complete", Some(&c))
                    .await
                {
                    Ok(_) => tracing::info!(key = %job.key, "done"),
                    Err(CallError::Stale) => {
                        tracing::warn!(key = %job.key, "completion refused: the lease is stale (another attempt owns the job)");
                        let _ = std::fs::remove_dir_all(&out_dir);
                    }
                    Err(CallError::Unreachable(e)) => {
                        tracing::error!("complete: {e}");
                        return Err(exit::TRANSIENT);
                    }
                    Err(e) => {
                        tracing::error!(key = %job.key, "completion refused: {e}");
                        let f = fail_request(
                            r,
                            ErrorClass::Internal,
                            e.to_string(),
                            log_tail(&log_path, 64 * 1024),
                        );
                        let _ = client.call::<_, serde_json::Value>("/fail", Some(&f)).await;
                    }
                }
            }
            Err(e) if e.class == ErrorClass::Interrupted => {
                let _ = std::fs::remove_dir_all(&out_dir);
                match client
                    .call::<_, serde_json::Value>("/release", Some(r))
                    .await
                {
                    Ok(_) => tracing::info!(key = %job.key, "released (drain)"),
                    Err(e) => tracing::warn!("release: {e}"),
                }
            }
            Err(e) => {
                let _ = std::fs::remove_dir_all(&out_dir);
                tracing::warn!(key = %job.key, "failed: {e}");
                let f = fail_request(
                    r,
                    e.class,
                    e.message.clone(),
                    log_tail(&log_path, 64 * 1024),
                );
                if let Err(err) = client.call::<_, serde_json::Value>("/fail", Some(&f)).await {
                    tracing::warn!("fail: {err}");
                }
            }
        }
        Ok(())
    }
}

fn fail_request(r: &JobRef, class: ErrorClass, message: String, log_tail: String) -> FailRequest {
    FailRequest {
        worker_id: r.worker_id.clone(),
        job_id: r.job_id,
        attempt: r.attempt,
        error_class: class,
        message,
        log_tail,
    }
}
