//! x0 worker: one process per GPU. Registers, then loops lease → run (through
//! [`x0_protocol::job::JobRunner`]) → commit artifacts → complete, with a heartbeat beside every job.
//! A drain (the future given to [`run`]; the CLI gives it SIGTERM, SIGINT and SIGUSR1) stops new
//! leases; the current job finishes within the grace period or is interrupted and released (its
//! attempt is not consumed).
//!
//! Modules: `client` (the coordinator's API), `attempt` (one leased attempt, heartbeat
//! included), `artifacts` (manifest and log tail), [`shutdown`] (the drain).

#![forbid(unsafe_code)]

mod artifacts;
mod attempt;
mod backoff;
mod client;
pub mod shutdown;

use attempt::JobAttempt;
use client::{CallError, Client, Location};
use reqwest::StatusCode;
use shutdown::Shutdown;
use std::collections::BTreeMap;
use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};
use x0_protocol::job::JobRunner;
use x0_protocol::rundir::RunDir;
use x0_protocol::wire::*;

/// Worker exit codes (also in `x0 worker --help`).
pub mod exit {
    /// Drained: the queue is empty, or a drain signal was handled.
    pub const OK: i32 = 0;
    /// Configuration error (bad token, a certificate that is not the pinned one, unreadable run
    /// folder): retrying will not help.
    pub const CONFIG: i32 = 3;
    /// Transient: the coordinator stayed unreachable. Retrying later may help.
    pub const TRANSIENT: i32 = 4;
}

/// Where the coordinator is.
#[derive(Clone, Debug)]
pub enum Endpoint {
    /// Read `coordinator.json` and `token` from the run folder (re-read when the coordinator
    /// moves, e.g. after a restart).
    RunDir,
    Url {
        url: String,
        token: String,
        /// The certificate to pin when `url` is `https://`.
        tls_cert: Option<PathBuf>,
    },
}

#[derive(Clone, Debug)]
pub struct WorkerConfig {
    pub run_dir: PathBuf,
    pub endpoint: Endpoint,
    pub grace: Duration,
    /// How long to keep trying to reach the coordinator before giving up (exit 4).
    pub connect_timeout: Duration,
    pub lease_wait_ms: u64,
    pub device: serde_json::Value,
}

fn scheduler_ids() -> BTreeMap<String, String> {
    [
        "SLURM_JOB_ID",
        "SLURM_ARRAY_JOB_ID",
        "SLURM_ARRAY_TASK_ID",
        "SLURM_PROCID",
        "SLURM_LOCALID",
        "SLURM_NODEID",
        "SLURM_RESTART_COUNT",
        "JOB_COMPLETION_INDEX",
        "HOSTNAME",
    ]
    .iter()
    .filter_map(|k| std::env::var(k).ok().map(|v| (k.to_string(), v)))
    .collect()
}

/// Run the worker until the queue is drained or `drain` resolves (then no new lease is taken,
/// and the current job finishes within the grace period or is interrupted and released).
/// Returns the process exit code. The CLI passes [`shutdown::drain_signals`]; tests pass any
/// future, so a drain can be tested in-process.
pub async fn run(
    cfg: WorkerConfig,
    runner: Arc<dyn JobRunner>,
    drain: impl Future<Output = ()> + Send + 'static,
) -> i32 {
    let shutdown = Shutdown::new();
    shutdown.trigger_on(drain);
    let client = match wait_for_coordinator(&cfg).await {
        Ok(c) => c,
        Err(code) => return code,
    };
    let reg = match register(&client, &cfg).await {
        Ok(r) => r,
        Err(code) => return code,
    };
    let mut wid = reg.worker_id.clone();
    tracing::info!(worker = %wid, "registered");
    let client = Arc::new(client);
    // Failed leases back off (0.25 s doubling to 10 s, jittered), reset by an answer.
    let mut lease_backoff =
        backoff::Backoff::new(Duration::from_millis(250), Duration::from_secs(10));
    loop {
        if shutdown.is_requested() {
            tracing::info!("drained by signal; exiting");
            return exit::OK;
        }
        let req = LeaseRequest {
            worker_id: wid.clone(),
            wait_ms: cfg.lease_wait_ms,
        };
        // Not cancelled by a drain: a lease granted meanwhile must be seen (and released).
        let resp: LeaseResponse = match client.call::<_, LeaseResponse>("/lease", Some(&req)).await
        {
            Ok(Some(r)) => r,
            Ok(None) => continue,
            Err(CallError::Status(StatusCode::FORBIDDEN, e)) => {
                // A coordinator restored from a snapshot older than our registration does not
                // know us: register again, under a new id.
                tracing::warn!("lease refused ({e}); registering again");
                match register(&client, &cfg).await {
                    Ok(r) => wid = r.worker_id,
                    Err(code) => return code,
                }
                continue;
            }
            Err(e) => {
                if let Some(code) = e.end("lease") {
                    return code;
                }
                tracing::warn!("lease: {e}");
                tokio::time::sleep(lease_backoff.next_delay()).await;
                continue;
            }
        };
        lease_backoff.reset();
        if resp.drained {
            tracing::info!("queue drained; exiting");
            return exit::OK;
        }
        let Some(job) = resp.job else { continue };
        let r = JobRef::of(&wid, &job);
        if shutdown.is_requested() {
            let _ = client
                .call::<_, serde_json::Value>("/release", Some(&r))
                .await;
            continue;
        }
        let attempt = JobAttempt {
            cfg: &cfg,
            client: &client,
            job: &job,
            r: &r,
            heartbeat_ms: reg.heartbeat_ms,
        };
        if let Err(code) = attempt.run(&runner, &shutdown).await {
            return code;
        }
    }
}

/// Find the coordinator: wait for its rendezvous (and, for HTTPS, its certificate) while the
/// run folder has a token, since the coordinator may start after us. `Err` is the exit code.
async fn wait_for_coordinator(cfg: &WorkerConfig) -> Result<Client, i32> {
    let start = Instant::now();
    loop {
        let e = match Location::find(cfg) {
            Ok(at) if at.finished => {
                tracing::info!("{}; exiting", CallError::Finished);
                return Err(exit::OK);
            }
            Ok(at) => match Client::new(cfg, at) {
                Ok(c) => return Ok(c),
                Err(e) => e.to_string(),
            },
            Err(e) => e,
        };
        if matches!(cfg.endpoint, Endpoint::RunDir)
            && RunDir::new(&cfg.run_dir).token_path().exists()
            && start.elapsed() < cfg.connect_timeout
        {
            tokio::time::sleep(Duration::from_millis(200)).await;
            continue;
        }
        tracing::error!("cannot find the coordinator: {e}");
        return Err(if start.elapsed() >= cfg.connect_timeout {
            exit::TRANSIENT
        } else {
            exit::CONFIG
        });
    }
}

/// Register with the coordinator: the worker id that leases carry. `Err` is the exit code.
async fn register(client: &Client, cfg: &WorkerConfig) -> Result<RegisterResponse, i32> {
    let req = RegisterRequest {
        host: x0_protocol::rundir::hostname(),
        pid: std::process::id(),
        device: cfg.device.clone(),
        scheduler: scheduler_ids(),
    };
    match client.call("/register", Some(&req)).await {
        Ok(Some(r)) => Ok(r),
        Ok(None) => Err(exit::TRANSIENT),
        Err(e) => Err(e.end("register").unwrap_or_else(|| {
            tracing::error!("register: {e}");
            exit::TRANSIENT
        })),
    }
}
