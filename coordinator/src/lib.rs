//! x0 coordinator: the run's job queue. It alone opens the SQLite database (on local disk) and
//! serves workers over HTTP: register, lease (long-poll), heartbeat, complete, fail, release,
//! status, Prometheus metrics. Leases carry a fencing token (the job's attempt number); a stale
//! completion is refused with 409 and changes nothing.
//!
//! Layers: `x0_protocol::wire` (wire types) → [`api`] (HTTP, auth) → [`db`] (state machine,
//! SQLite); `x0_protocol::rundir` is the run folder on shared storage. The crate is the queue
//! only: it links neither the kernels nor the localisation.

#![forbid(unsafe_code)]

pub mod api;
pub mod db;
pub mod serve;

use db::{Db, QueueConfig};
use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;
use x0_protocol::rundir::{self, Rendezvous, RunDir};

#[derive(Debug, thiserror::Error)]
pub enum CoordinatorError {
    #[error(transparent)]
    Db(#[from] db::DbError),
    #[error(transparent)]
    RunDir(#[from] rundir::RunDirError),
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        source: std::io::Error,
    },
    #[error(transparent)]
    Tls(#[from] x0_tls::TlsError),
    #[error("{0}")]
    Other(String),
}

#[derive(Clone, Debug)]
pub struct CoordinatorConfig {
    pub run_dir: PathBuf,
    pub db_path: PathBuf,
    pub bind: IpAddr,
    /// 0: pick a free port and publish it in `coordinator.json`.
    pub port: u16,
    pub queue: QueueConfig,
    pub reap_every: Duration,
    pub snapshot_every: Duration,
    pub heartbeat_ms: u64,
    /// Connection cap and header timeout of the HTTP server.
    pub limits: serve::ServerLimits,
    /// HTTPS or plain HTTP ([`TlsMode::Auto`]: HTTPS unless bound to loopback).
    pub tls: TlsMode,
    /// A read-only token `/metrics` accepts besides the run's (for a Prometheus scrape).
    pub metrics_token: Option<String>,
    /// The certificate and key to serve; `None`: the run's own pair in `RUN/tls/` (made by
    /// `x0 plan`, or here when missing).
    pub tls_identity: Option<x0_tls::Identity>,
}

/// Whether the coordinator serves HTTPS.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum TlsMode {
    /// HTTPS when bound beyond loopback (a cluster network), plain HTTP on loopback.
    #[default]
    Auto,
    On,
    Off,
}

impl TlsMode {
    pub fn enabled(self, bind: IpAddr) -> bool {
        match self {
            TlsMode::Auto => !bind.is_loopback(),
            TlsMode::On => true,
            TlsMode::Off => false,
        }
    }
}

impl CoordinatorConfig {
    pub fn new(run_dir: PathBuf, db_path: PathBuf) -> Self {
        CoordinatorConfig {
            run_dir,
            db_path,
            bind: IpAddr::from([127, 0, 0, 1]),
            port: 0,
            queue: QueueConfig::default(),
            reap_every: Duration::from_millis(500),
            snapshot_every: Duration::from_secs(60),
            heartbeat_ms: 5_000,
            limits: serve::ServerLimits::default(),
            tls: TlsMode::Auto,
            tls_identity: None,
            metrics_token: None,
        }
    }
}

/// A running coordinator.
pub struct Coordinator {
    pub addr: SocketAddr,
    pub url: String,
    pub state: api::Shared,
    stop: tokio::sync::watch::Sender<bool>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
    run: RunDir,
}

/// Open the database (restoring the newest snapshot when the local file is missing), start
/// serving, the reaper and the snapshotter, and publish `coordinator.json`.
pub async fn start(cfg: CoordinatorConfig) -> Result<Coordinator, CoordinatorError> {
    let run = RunDir::new(&cfg.run_dir);
    let token = run.read_token()?;
    let epoch = run.next_epoch()?;
    let restored = !cfg.db_path.exists();
    if restored {
        if let Some(snap) = run.newest_snapshot() {
            tracing::info!(snapshot = %snap.display(), db = %cfg.db_path.display(), "database missing on this host: restoring the newest snapshot");
            if let Some(p) = cfg.db_path.parent() {
                std::fs::create_dir_all(p)
                    .map_err(|e| CoordinatorError::Other(format!("{}: {e}", p.display())))?;
            }
            x0_core::fsutil::atomic_copy(&snap, &cfg.db_path).map_err(|e| {
                CoordinatorError::Other(format!("restoring {}: {e}", snap.display()))
            })?;
        } else {
            return Err(CoordinatorError::Other(format!(
                "no queue database at {} and no snapshot in {}; run `x0 plan` first",
                cfg.db_path.display(),
                run.snapshots_dir().display()
            )));
        }
    }
    let db = Db::open(&cfg.db_path, false, cfg.queue.clone())
        .await?
        .with_epoch(epoch);
    if restored {
        db.fence_restored(epoch).await?;
        tracing::warn!(
            epoch,
            "restored from a snapshot: every lease token from before is fenced off; work done after the snapshot runs again"
        );
    }
    // Never serve another run's queue (job ids and temp paths repeat across clusters).
    if let Some(owner) = db.run_dir().await? {
        let canon = |p: &std::path::Path| p.canonicalize().unwrap_or_else(|_| p.to_path_buf());
        if canon(std::path::Path::new(&owner)) != canon(&cfg.run_dir) {
            db.close().await;
            return Err(CoordinatorError::Other(format!(
                "the queue database {} belongs to the run {owner}, not {}; pass --db for this run's own queue",
                cfg.db_path.display(),
                cfg.run_dir.display()
            )));
        }
    }
    let (stop, stop_rx) = tokio::sync::watch::channel(false);
    let state = Arc::new(api::AppState {
        db: db.clone(),
        token,
        run_dir: cfg.run_dir.clone(),
        notify: tokio::sync::Notify::new(),
        metrics: api::Metrics::default(),
        heartbeat_ms: cfg.heartbeat_ms,
        jobs: Default::default(),
        metrics_token: cfg.metrics_token.clone(),
        stopping: stop_rx.clone(),
    });
    let addr = SocketAddr::new(cfg.bind, cfg.port);
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|source| CoordinatorError::Bind { addr, source })?;
    let addr = listener
        .local_addr()
        .map_err(|source| CoordinatorError::Bind { addr, source })?;
    let host = rundir::hostname();
    let url_host = if cfg.bind.is_unspecified() {
        host.clone()
    } else {
        cfg.bind.to_string()
    };
    let tls = server_tls(&cfg, &run, &host)?;
    let scheme = if tls.is_some() { "https" } else { "http" };
    let url = format!("{scheme}://{url_host}:{}", addr.port());
    let mut tasks = Vec::new();
    let app = api::router(state.clone());
    let (rx, limits) = (stop_rx.clone(), cfg.limits);
    tasks.push(tokio::spawn(serve::serve(listener, app, rx, limits, tls)));
    // Reaper.
    let (st, mut rx) = (state.clone(), stop_rx.clone());
    let every = cfg.reap_every;
    tasks.push(tokio::spawn(async move {
        loop {
            tokio::select! {
                _ = tokio::time::sleep(every) => {}
                _ = rx.wait_for(|s| *s) => break,
            }
            match st.db.reap(db::now_ms()).await {
                Ok(n) if n > 0 => {
                    tracing::warn!(expired = n, "leases expired");
                    st.notify.notify_one();
                }
                Ok(_) => {}
                Err(e) => tracing::error!("reaper: {e}"),
            }
        }
    }));
    // Snapshotter.
    let (st, mut rx, run2) = (state.clone(), stop_rx.clone(), run.clone());
    let every = cfg.snapshot_every;
    tasks.push(tokio::spawn(async move {
        loop {
            tokio::select! {
                _ = tokio::time::sleep(every) => {}
                _ = rx.wait_for(|s| *s) => break,
            }
            if let Err(e) = snapshot(&st.db, &run2).await {
                tracing::error!("snapshot: {e}");
            }
        }
    }));
    run.write_rendezvous(&Rendezvous {
        url: url.clone(),
        host,
        port: addr.port(),
        pid: std::process::id(),
        started_at_ms: db::now_ms(),
        finished: false,
    })?;
    tracing::info!(%url, db = %cfg.db_path.display(), "coordinator listening");
    Ok(Coordinator {
        addr,
        url,
        state,
        stop,
        tasks,
        run,
    })
}

/// The TLS configuration to serve, when [`CoordinatorConfig::tls`] asks for it: the given
/// pair, or the run's own (made now if missing, before the rendezvous names an HTTPS URL).
fn server_tls(
    cfg: &CoordinatorConfig,
    run: &RunDir,
    host: &str,
) -> Result<Option<Arc<x0_tls::ServerConfig>>, CoordinatorError> {
    if !cfg.tls.enabled(cfg.bind) {
        return Ok(None);
    }
    let id = match &cfg.tls_identity {
        Some(id) => id.clone(),
        None => {
            let id = x0_tls::Identity::in_dir(&run.tls_dir());
            id.ensure(&[host.to_string(), cfg.bind.to_string()])?;
            id
        }
    };
    tracing::info!(cert = %id.cert.display(), "serving HTTPS");
    Ok(Some(x0_tls::server_config(&id)?))
}

/// Copy the database to `RUN/snapshots/queue-<time>.db`, keeping the newest three.
pub async fn snapshot(db: &Db, run: &RunDir) -> Result<PathBuf, CoordinatorError> {
    let dir = run.snapshots_dir();
    std::fs::create_dir_all(&dir)
        .map_err(|e| CoordinatorError::Other(format!("{}: {e}", dir.display())))?;
    let dest = dir.join(format!("queue-{:015}.db", db::now_ms()));
    db.snapshot(&dest).await?;
    let mut all: Vec<PathBuf> = std::fs::read_dir(&dir)
        .map(|r| {
            r.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|e| e == "db"))
                .collect()
        })
        .unwrap_or_default();
    all.sort();
    while all.len() > 3 {
        let _ = std::fs::remove_file(all.remove(0));
    }
    Ok(dest)
}

impl Coordinator {
    /// Stop serving, take a final snapshot, close the database. With the queue drained, the
    /// rendezvous is marked finished, so that workers starting later exit at once.
    pub async fn shutdown(self) -> Result<(), CoordinatorError> {
        let _ = self.stop.send(true);
        for t in self.tasks {
            let _ = t.await;
        }
        snapshot(&self.state.db, &self.run).await?;
        if self.state.db.status().await?.settled() {
            let mut r = self.run.read_rendezvous()?;
            if r.pid == std::process::id() {
                r.finished = true;
                self.run.write_rendezvous(&r)?;
            }
        }
        self.state.db.close().await;
        Ok(())
    }
}
