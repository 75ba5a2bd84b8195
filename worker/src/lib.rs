//! x0 worker: one process per GPU. Registers, then loops lease → run (through
//! [`x0_protocol::job::JobRunner`]) → commit artifacts → complete, with a heartbeat beside every job.
//! SIGTERM, SIGINT and SIGUSR1 start a drain: no new leases; the current job finishes within the
//! grace period or is interrupted and released (its attempt is not consumed).

use reqwest::StatusCode;
use serde::Serialize;
use serde::de::DeserializeOwned;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use tokio::sync::Notify;
use x0_protocol::job::{ErrorClass, JobContext, JobRunner, JobSpec};
use x0_protocol::rundir::RunDir;
use x0_protocol::wire::*;

/// Worker exit codes (also in `x0 worker --help`).
pub mod exit {
    /// Drained: the queue is empty, or a drain signal was handled.
    pub const OK: i32 = 0;
    /// Configuration error (bad token, unreadable run folder): retrying will not help.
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

#[derive(Debug, thiserror::Error)]
enum CallError {
    #[error("unauthorized: the coordinator refused the token")]
    Unauthorized,
    #[error("stale lease")]
    Stale,
    #[error("coordinator answered {0}: {1}")]
    Status(StatusCode, String),
    #[error("coordinator unreachable: {0}")]
    Unreachable(String),
}

struct Client {
    http: reqwest::Client,
    cfg: WorkerConfig,
    url: tokio::sync::RwLock<(String, String)>,
}

impl Client {
    async fn locate(cfg: &WorkerConfig) -> Result<(String, String), String> {
        match &cfg.endpoint {
            Endpoint::Url { url, token } => Ok((url.clone(), token.clone())),
            Endpoint::RunDir => {
                let run = RunDir::new(&cfg.run_dir);
                let token = run.read_token().map_err(|e| e.to_string())?;
                let r = run.read_rendezvous().map_err(|e| e.to_string())?;
                Ok((r.url, token))
            }
        }
    }

    /// POST (or GET with `body = None`), retrying connection failures until `connect_timeout`.
    async fn call<B: Serialize, R: DeserializeOwned>(
        &self,
        path: &str,
        body: Option<&B>,
    ) -> Result<Option<R>, CallError> {
        let start = Instant::now();
        let mut delay = Duration::from_millis(100);
        loop {
            let (url, token) = self.url.read().await.clone();
            let req = match body {
                Some(b) => self.http.post(format!("{url}{API}{path}")).json(b),
                None => self.http.get(format!("{url}{API}{path}")),
            };
            match req.bearer_auth(&token).send().await {
                Ok(resp) => {
                    let code = resp.status();
                    if code == StatusCode::UNAUTHORIZED {
                        return Err(CallError::Unauthorized);
                    }
                    if code == StatusCode::CONFLICT {
                        return Err(CallError::Stale);
                    }
                    if code == StatusCode::NO_CONTENT {
                        return Ok(None);
                    }
                    if !code.is_success() {
                        let text = resp.text().await.unwrap_or_default();
                        return Err(CallError::Status(code, text));
                    }
                    return resp
                        .json::<R>()
                        .await
                        .map(Some)
                        .map_err(|e| CallError::Status(code, e.to_string()));
                }
                Err(e) => {
                    if start.elapsed() > self.cfg.connect_timeout {
                        return Err(CallError::Unreachable(e.to_string()));
                    }
                    tokio::time::sleep(delay).await;
                    delay = (delay * 2).min(Duration::from_secs(2));
                    // The coordinator may have restarted elsewhere: read the rendezvous again.
                    if let Ok(loc) = Self::locate(&self.cfg).await {
                        *self.url.write().await = loc;
                    }
                }
            }
        }
    }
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

fn manifest(dir: &Path) -> std::io::Result<Vec<ArtifactEntry>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d)? {
            let p = e?.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p
                    .strip_prefix(dir)
                    .expect("inside")
                    .to_string_lossy()
                    .into_owned();
                out.push(ArtifactEntry {
                    size: std::fs::metadata(&p)?.len(),
                    sha256: x0_core::fsutil::sha256_file(&p)?,
                    path: rel,
                });
            }
        }
    }
    out.sort_by(|a, b| a.path.cmp(&b.path));
    Ok(out)
}

fn log_tail(p: &Path, max: u64) -> String {
    use std::io::{Read, Seek, SeekFrom};
    let Ok(mut f) = std::fs::File::open(p) else {
        return String::new();
    };
    let len = f.metadata().map(|m| m.len()).unwrap_or(0);
    let _ = f.seek(SeekFrom::Start(len.saturating_sub(max)));
    let mut buf = Vec::new();
    let _ = f.read_to_end(&mut buf);
    String::from_utf8_lossy(&buf).into_owned()
}

/// Run the worker until drained. Returns the process exit code.
pub async fn run(cfg: WorkerConfig, runner: Arc<dyn JobRunner>) -> i32 {
    let drain = Arc::new(AtomicBool::new(false));
    let drain_notify = Arc::new(Notify::new());
    {
        use tokio::signal::unix::{SignalKind, signal};
        for kind in [
            SignalKind::terminate(),
            SignalKind::interrupt(),
            SignalKind::user_defined1(),
        ] {
            let (d, n) = (drain.clone(), drain_notify.clone());
            match signal(kind) {
                Ok(mut s) => {
                    tokio::spawn(async move {
                        while s.recv().await.is_some() {
                            tracing::warn!("drain requested by signal");
                            d.store(true, Ordering::SeqCst);
                            n.notify_waiters();
                        }
                    });
                }
                Err(e) => tracing::error!("cannot install a signal handler: {e}"),
            }
        }
    }
    // Wait for the rendezvous (the coordinator may start after us).
    let start = Instant::now();
    let loc = loop {
        match Client::locate(&cfg).await {
            Ok(l) => break l,
            Err(e) => {
                if matches!(cfg.endpoint, Endpoint::RunDir)
                    && RunDir::new(&cfg.run_dir).token_path().exists()
                    && start.elapsed() < cfg.connect_timeout
                {
                    tokio::time::sleep(Duration::from_millis(200)).await;
                    continue;
                }
                tracing::error!("cannot find the coordinator: {e}");
                return if start.elapsed() >= cfg.connect_timeout {
                    exit::TRANSIENT
                } else {
                    exit::CONFIG
                };
            }
        }
    };
    let client = Client {
        http: reqwest::Client::builder()
            .timeout(Duration::from_secs(90))
            .build()
            .expect("http client"),
        cfg: cfg.clone(),
        url: tokio::sync::RwLock::new(loc),
    };
    let host = x0_protocol::rundir::hostname();
    let reg = RegisterRequest {
        host: host.clone(),
        pid: std::process::id(),
        device: cfg.device.clone(),
        scheduler: scheduler_ids(),
    };
    let reg: RegisterResponse = match client.call("/register", Some(&reg)).await {
        Ok(Some(r)) => r,
        Ok(None) => return exit::TRANSIENT,
        Err(CallError::Unauthorized) => {
            tracing::error!("the coordinator refused the token: check RUN/token or --token-file");
            return exit::CONFIG;
        }
        Err(e) => {
            tracing::error!("register: {e}");
            return exit::TRANSIENT;
        }
    };
    let wid = reg.worker_id.clone();
    tracing::info!(worker = %wid, "registered");
    let client = Arc::new(client);
    loop {
        if drain.load(Ordering::SeqCst) {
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
            Err(CallError::Unauthorized) => return exit::CONFIG,
            Err(CallError::Unreachable(e)) => {
                tracing::error!("coordinator unreachable: {e}");
                return exit::TRANSIENT;
            }
            Err(e) => {
                tracing::warn!("lease: {e}");
                tokio::time::sleep(Duration::from_millis(500)).await;
                continue;
            }
        };
        if resp.drained {
            tracing::info!("queue drained; exiting");
            return exit::OK;
        }
        let Some(job) = resp.job else { continue };
        let r = JobRef {
            worker_id: wid.clone(),
            job_id: job.job_id,
            attempt: job.attempt,
        };
        if drain.load(Ordering::SeqCst) {
            let _ = client
                .call::<_, serde_json::Value>("/release", Some(&r))
                .await;
            continue;
        }
        if let Err(code) = run_one(
            &cfg,
            &client,
            &job,
            &r,
            &runner,
            &drain,
            &drain_notify,
            reg.heartbeat_ms,
        )
        .await
        {
            return code;
        }
    }
}

#[allow(clippy::too_many_arguments)]
async fn run_one(
    cfg: &WorkerConfig,
    client: &Arc<Client>,
    job: &LeasedJob,
    r: &JobRef,
    runner: &Arc<dyn JobRunner>,
    drain: &Arc<AtomicBool>,
    drain_notify: &Arc<Notify>,
    heartbeat_ms: u64,
) -> Result<(), i32> {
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
                "internal",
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
        let (client, r, lost, cancel) = (client.clone(), r.clone(), lost.clone(), cancel.clone());
        let every = Duration::from_millis(heartbeat_ms.min(job.lease_ttl_ms / 3).max(50));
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
        _ = wait_drain(drain, drain_notify) => {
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
                        "internal",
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
                    let f =
                        fail_request(r, "internal", e.to_string(), log_tail(&log_path, 64 * 1024));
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
                e.class.as_str(),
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

fn fail_request(r: &JobRef, class: &str, message: String, log_tail: String) -> FailRequest {
    FailRequest {
        worker_id: r.worker_id.clone(),
        job_id: r.job_id,
        attempt: r.attempt,
        error_class: class.into(),
        message,
        log_tail,
    }
}

async fn wait_drain(drain: &AtomicBool, n: &Notify) {
    loop {
        let notified = n.notified();
        tokio::pin!(notified);
        notified.as_mut().enable();
        if drain.load(Ordering::SeqCst) {
            return;
        }
        notified.await;
    }
}
