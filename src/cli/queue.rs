//! Job-system commands: plan, coordinator, worker, run, resume, status, retry, logs, and the
//! queue benchmark.

use anyhow::{Context, bail};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};
use x0_coordinator::db::{Db, NewJob, QueueConfig};
use x0_coordinator::{CoordinatorConfig, start};
use x0_protocol::rundir::{RunConfig, RunDir};
use x0_protocol::wire::Status;

#[derive(clap::Args, Clone)]
pub struct PlanArgs {
    /// Run folder (created; shared storage on a cluster).
    #[arg(long)]
    pub run: PathBuf,
    /// Plan onboarding and evaluation of this BOP dataset.
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    #[arg(long, default_value = "test")]
    pub split: String,
    /// bop19 (localization) or bop24 (detection): which targets file gives the scenes.
    #[arg(long, value_enum, default_value_t = x0_bop::Task::Bop19)]
    pub task: x0_bop::Task,
    /// Plan COUNT `compute` benchmark jobs instead of (or besides) a dataset.
    #[arg(long, value_name = "COUNT")]
    pub compute: Option<usize>,
    /// CPU time each compute job burns.
    #[arg(long, default_value_t = 100)]
    pub compute_ms: u64,
    /// Make the first K compute jobs fail on every attempt (for failure-path tests).
    #[arg(long, default_value_t = 0)]
    pub compute_fail: usize,
    /// Compute jobs wait instead of burning CPU (simulated GPU time).
    #[arg(long)]
    pub compute_sleep: bool,
    /// 3DGS training iterations per onboarded object.
    #[arg(long, default_value_t = x0_onboard::fit::FitConfig::default().iterations)]
    pub onboard_iterations: usize,
    /// Onboarding source: `static` (given poses), `dynamic` (poses from COLMAP, needs depth)
    /// or `auto` (static where the dataset has it, else dynamic).
    #[arg(long, value_enum, default_value_t = x0_jobs::plan::OnboardingChoice::Auto)]
    pub onboarding: x0_jobs::plan::OnboardingChoice,
    /// Eval jobs use the GT visible masks as detections (diagnostics; default: the dataset's
    /// default detections).
    #[arg(long)]
    pub oracle_masks: bool,
    /// Onboarding images are downscaled by this factor for training.
    #[arg(long, default_value_t = 1)]
    pub onboard_downscale: u32,
    /// The feature banks' template edge, pixels (default 128; a DINOv2 bank wants 224 or more:
    /// 16 × 16 patches).
    #[arg(long, value_name = "PX")]
    pub template_size: Option<u32>,
    /// Attempts per job before it is failed.
    #[arg(long, default_value_t = 3)]
    pub max_attempts: i64,
    /// Queue database on this host's local disk (default: $TMPDIR/x0-queue-HASH/queue.db).
    #[arg(long)]
    pub db: Option<PathBuf>,
    /// Detections file (BOP default detections JSON, e.g. cnos-fastsam_ycbv-test_....json)
    /// for every eval job, instead of DATASET/default_detections/*-SPLIT.json; it may live
    /// outside the (read-only) dataset.
    #[arg(long, conflicts_with = "oracle_masks")]
    pub detections: Option<PathBuf>,
    #[command(flatten)]
    pub eval: super::localize::EvalConfigArgs,
    /// Jobs planned before with other parameters (another --route, --detections, onboarding
    /// iterations, ...) are re-queued with the new ones, with every finished job that depends
    /// on them; the history keeps the change (`invalidations`, cause `replan`).
    #[arg(long)]
    pub replan: bool,
}

/// The typed plan request of the command's options.
fn plan_request(a: &PlanArgs) -> anyhow::Result<x0_jobs::plan::PlanRequest> {
    let detections = match &a.detections {
        Some(d) => Some(d.canonicalize().with_context(|| {
            format!(
                "--detections {}: expected a BOP detections JSON file",
                d.display()
            )
        })?),
        None => None,
    };
    Ok(x0_jobs::plan::PlanRequest {
        detections,
        eval_config: a.eval.config()?,
        features: a.eval.features.spec()?,
        dataset: a.dataset.clone(),
        split: a.split.clone(),
        task: a.task,
        onboarding: a.onboarding,
        onboard_iterations: a.onboard_iterations,
        onboard_downscale: a.onboard_downscale,
        template_size: a.template_size,
        oracle_masks: a.oracle_masks,
        compute: a.compute,
        compute_ms: a.compute_ms,
        compute_fail: a.compute_fail,
        compute_sleep: a.compute_sleep,
        max_attempts: a.max_attempts,
    })
}

fn plan_jobs(a: &PlanArgs) -> anyhow::Result<Vec<NewJob>> {
    let jobs = x0_jobs::plan::plan(&plan_request(a)?)?;
    Ok(jobs
        .into_iter()
        .map(|j| NewJob {
            kind: j.kind.to_string(),
            key: j.key,
            params: j.params,
            max_attempts: j.max_attempts,
            priority: j.priority,
            deps: j
                .deps
                .into_iter()
                .map(|(k, key)| (k.to_string(), key))
                .collect(),
        })
        .collect())
}

/// Planned jobs whose parameters changed since they were first planned: re-queued with the new
/// ones under `--replan`, else kept as they were, said loudly.
async fn replan_changed(
    db: &Db,
    jobs: &[NewJob],
    changed: &[(String, String)],
    replan: bool,
) -> anyhow::Result<()> {
    if changed.is_empty() {
        return Ok(());
    }
    let names: Vec<String> = changed
        .iter()
        .map(|(k, key)| format!("{k} {key}"))
        .collect();
    if !replan {
        eprintln!(
            "warning: {} planned jobs have other parameters than this plan gives them ({}); they keep their old ones. Pass --replan to re-queue them (and what depends on them) with the new ones",
            changed.len(),
            names.join(", ")
        );
        return Ok(());
    }
    let mut requeued = Vec::new();
    for (kind, key) in changed {
        let job = jobs
            .iter()
            .find(|j| &j.kind == kind && &j.key == key)
            .expect("changed jobs come from the plan");
        requeued.extend(db.replan(kind, key, &job.params).await?);
    }
    requeued.sort();
    requeued.dedup();
    println!(
        "re-planned {} jobs with new parameters; pending again: {}",
        changed.len(),
        requeued.join(", ")
    );
    Ok(())
}

/// Create or extend the run. Returns the run config.
pub async fn plan(a: &PlanArgs) -> anyhow::Result<RunConfig> {
    let run = RunDir::new(&a.run);
    std::fs::create_dir_all(&a.run).with_context(|| format!("creating {}", a.run.display()))?;
    run.ensure_token()?;
    // The run's TLS pair, beside the token: what a coordinator serving HTTPS presents and
    // every client pins (a coordinator makes it too, for runs planned before it existed).
    x0_tls::Identity::in_dir(&run.tls_dir()).ensure(&[x0_protocol::rundir::hostname()])?;
    let cfg = match run.read_config() {
        Ok(c) => c,
        Err(_) => {
            let features = a.eval.features.spec()?;
            let cfg = RunConfig {
                dataset: a.dataset.as_ref().map(|d| d.display().to_string()),
                split: Some(a.split.clone()),
                task: Some(a.task.to_string()),
                db_path: a.db.clone().unwrap_or_else(|| run.default_db_path()),
                created_at_ms: x0_coordinator::db::now_ms(),
                features: Some(features.features.as_str().to_string()),
                weights: features.weights,
                layer: features.layer,
                grid: (features.grid != Default::default())
                    .then(|| features.grid.as_str().to_string()),
                pca: features.pca,
                template_size: a.template_size,
            };
            // A new run whose queue path already holds a database: the leftover of an earlier
            // run at the same path (its folder deleted). Keep it aside, never extend it.
            if cfg.db_path.exists() {
                let aside = cfg
                    .db_path
                    .with_extension(format!("db.stale-{}", cfg.created_at_ms));
                std::fs::rename(&cfg.db_path, &aside).with_context(|| {
                    format!("moving the stale queue {} aside", cfg.db_path.display())
                })?;
                // Its write-ahead log and shared-memory index go with it: SQLite would
                // otherwise replay the old log into the new database (a disk I/O error).
                for suffix in ["-wal", "-shm"] {
                    let side = |p: &Path| {
                        let mut s = p.as_os_str().to_owned();
                        s.push(suffix);
                        PathBuf::from(s)
                    };
                    let from = side(&cfg.db_path);
                    if from.exists() {
                        std::fs::rename(&from, side(&aside)).with_context(|| {
                            format!("moving the stale queue's {} aside", from.display())
                        })?;
                    }
                }
                eprintln!(
                    "warning: {} held the queue of an earlier run at this path; moved it to {}",
                    cfg.db_path.display(),
                    aside.display()
                );
            }
            cfg
        }
    };
    let jobs = plan_jobs(a)?;
    if let Some(p) = cfg.db_path.parent() {
        std::fs::create_dir_all(p)?;
    }
    let db = Db::open(&cfg.db_path, true, QueueConfig::default()).await?;
    let canon = a.run.canonicalize()?;
    if let Some(owner) = db.run_dir().await?
        && Path::new(&owner)
            .canonicalize()
            .unwrap_or_else(|_| PathBuf::from(&owner))
            != canon
    {
        bail!(
            "the queue database {} belongs to the run {owner}; give this run its own --db",
            cfg.db_path.display()
        );
    }
    db.init_run(
        &canon.display().to_string(),
        cfg.dataset.as_deref(),
        cfg.split.as_deref(),
        cfg.task.as_deref(),
    )
    .await?;
    let changed = db.changed_params(&jobs).await?;
    let (added, existing) = db.add_jobs(&jobs).await?;
    replan_changed(&db, &jobs, &changed, a.replan).await?;
    // A snapshot lets a coordinator on another host (a Slurm batch node) start from the plan.
    x0_coordinator::snapshot(&db, &run).await?;
    db.close().await;
    run.write_config(&cfg)?;
    println!(
        "planned {}: {added} new jobs, {existing} already planned (queue {})",
        a.run.display(),
        cfg.db_path.display()
    );
    Ok(cfg)
}

pub fn run_plan(a: PlanArgs) -> anyhow::Result<u8> {
    rt()?.block_on(plan(&a))?;
    Ok(super::exit::OK)
}

fn rt() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?)
}

#[derive(clap::Args, Clone)]
pub struct ServeArgs {
    /// Address to listen on (0.0.0.0 on a cluster so workers on other nodes reach it).
    #[arg(long, default_value = "127.0.0.1")]
    pub bind: std::net::IpAddr,
    /// Port; 0 picks a free one, published in RUN/coordinator.json.
    #[arg(long, default_value_t = 0)]
    pub port: u16,
    /// Lease lifetime without a heartbeat.
    #[arg(long, default_value_t = 30_000)]
    pub lease_ttl_ms: u64,
    /// First retry delay after a failure (doubles each attempt, up to 60 s).
    #[arg(long, default_value_t = 1_000)]
    pub backoff_ms: u64,
    /// Seconds between database snapshots to RUN/snapshots/.
    #[arg(long, default_value_t = 60)]
    pub snapshot_every_s: u64,
    /// Open HTTP connections at most (each worker keeps one); more are closed at once.
    #[arg(long, default_value_t = 4096, value_parser = clap::value_parser!(u64).range(1..))]
    pub max_connections: u64,
    /// Seconds a client has to send a request's headers before its connection is closed.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..))]
    pub header_timeout_s: u64,
    /// HTTPS: auto (on unless --bind is loopback), on, or off. The certificate is
    /// RUN/tls/cert.pem (made by `x0 plan` with the token), which workers pin.
    #[arg(long, value_enum, default_value_t = x0_coordinator::TlsMode::Auto)]
    pub tls: x0_coordinator::TlsMode,
    /// Serve this certificate (PEM) instead of RUN/tls/cert.pem, e.g. from a Kubernetes
    /// Secret; workers then pin the same file (`x0 worker --tls-cert`).
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// The private key (PEM) of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// A second bearer token, read from this file, that `/metrics` accepts and nothing else
    /// (for a Prometheus scrape that must not hold the run's token).
    #[arg(long)]
    pub metrics_token_file: Option<PathBuf>,
}

fn coordinator_config(run: &Path, s: &ServeArgs) -> anyhow::Result<CoordinatorConfig> {
    let rc = RunDir::new(run)
        .read_config()
        .with_context(|| format!("{} is not a planned run (x0 plan --run {0})", run.display()))?;
    let mut c = CoordinatorConfig::new(run.to_path_buf(), rc.db_path);
    c.bind = s.bind;
    c.port = s.port;
    c.queue = QueueConfig {
        lease_ttl_ms: s.lease_ttl_ms,
        backoff_base_ms: s.backoff_ms,
        backoff_max_ms: 60_000,
    };
    c.snapshot_every = Duration::from_secs(s.snapshot_every_s.max(1));
    c.limits = x0_coordinator::serve::ServerLimits {
        max_connections: s.max_connections as usize,
        header_timeout: Duration::from_secs(s.header_timeout_s),
    };
    c.heartbeat_ms = (s.lease_ttl_ms / 4).clamp(50, 5_000);
    c.tls = s.tls;
    if let Some(f) = &s.metrics_token_file {
        c.metrics_token = Some(x0_protocol::rundir::read_token_file(f)?);
    }
    if let (Some(cert), Some(key)) = (&s.tls_cert, &s.tls_key) {
        if s.tls == x0_coordinator::TlsMode::Off {
            bail!("--tls off with --tls-cert: say which one you mean");
        }
        c.tls = x0_coordinator::TlsMode::On;
        c.tls_identity = Some(x0_tls::Identity {
            cert: cert.clone(),
            key: key.clone(),
        });
    }
    Ok(c)
}

#[derive(clap::Args)]
pub struct CoordinatorArgs {
    #[arg(long)]
    pub run: PathBuf,
    /// Queue database on this host's local disk (default: the one in run.toml). Restored from
    /// the newest snapshot when missing.
    #[arg(long)]
    pub db: Option<PathBuf>,
    #[command(flatten)]
    pub serve: ServeArgs,
    /// Put failed jobs back to pending first.
    #[arg(long)]
    pub retry_failed: bool,
}

/// `x0 coordinator`: serve until SIGTERM/SIGINT/SIGUSR1, then snapshot and exit.
pub fn run_coordinator(a: CoordinatorArgs) -> anyhow::Result<u8> {
    rt()?.block_on(async {
        let mut cfg = coordinator_config(&a.run, &a.serve)?;
        if let Some(db) = &a.db {
            cfg.db_path = db.clone();
        }
        let c = start(cfg).await?;
        if a.retry_failed {
            let n = c.state.db.retry(None).await?;
            println!("retrying {n} failed jobs");
        }
        println!("coordinator {} for {}", c.url, a.run.display());
        wait_signal().await;
        c.shutdown().await?;
        Ok::<_, anyhow::Error>(())
    })?;
    Ok(super::exit::OK)
}

async fn wait_signal() {
    use tokio::signal::unix::{SignalKind, signal};
    let mut t = signal(SignalKind::terminate()).expect("signal");
    let mut i = signal(SignalKind::interrupt()).expect("signal");
    let mut u = signal(SignalKind::user_defined1()).expect("signal");
    tokio::select! { _ = t.recv() => {}, _ = i.recv() => {}, _ = u.recv() => {} }
}

#[derive(clap::Args)]
pub struct WorkerArgs {
    /// Run folder: read coordinator.json and token from it.
    #[arg(long)]
    pub run: PathBuf,
    /// Coordinator URL instead of RUN/coordinator.json.
    #[arg(long, requires = "token_file")]
    pub coordinator: Option<String>,
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// The coordinator's certificate (PEM) to pin when --coordinator is an https:// URL (with
    /// the run folder, RUN/tls/cert.pem is pinned).
    #[arg(long, requires = "coordinator")]
    pub tls_cert: Option<PathBuf>,
    /// Seconds the current job may run on after a drain signal before it is interrupted.
    #[arg(long, default_value_t = 30.0)]
    pub grace: f64,
    /// Seconds to keep trying to reach the coordinator.
    #[arg(long, default_value_t = 120.0)]
    pub connect_timeout: f64,
    #[command(flatten)]
    pub select: super::devices::DeviceArgs,
}

/// `x0 worker`. Exit codes: 0 drained, 3 configuration error (do not retry), 4 transient.
pub fn run_worker(a: WorkerArgs) -> anyhow::Result<u8> {
    let endpoint = match (&a.coordinator, &a.token_file) {
        (Some(url), Some(tf)) => match x0_protocol::rundir::read_token_file(tf) {
            Ok(token) => x0_worker::Endpoint::Url {
                url: url.clone(),
                token,
                tls_cert: a.tls_cert.clone(),
            },
            Err(e) => {
                eprintln!("error: {e}");
                return Ok(x0_worker::exit::CONFIG as u8);
            }
        },
        _ => x0_worker::Endpoint::RunDir,
    };
    // The device is pinned before the first lease: an assigned GPU that is missing is a
    // configuration error (exit 3), never a silent fallback to another device.
    x0_kernels::engine::prepare_process_env();
    let engine = match x0_kernels::engine::Engine::open(&a.select.options()) {
        Ok(e) => e,
        Err(e) => {
            eprintln!("error: {e}");
            return Ok(x0_worker::exit::CONFIG as u8);
        }
    };
    tracing::info!(device = ?engine.info(), "worker device");
    let cfg = x0_worker::WorkerConfig {
        run_dir: a.run.clone(),
        endpoint,
        grace: Duration::from_secs_f64(a.grace),
        connect_timeout: Duration::from_secs_f64(a.connect_timeout),
        lease_wait_ms: 2_000,
        device: serde_json::to_value(engine.info())?,
    };
    let runner = Arc::new(x0_jobs::exec::DefaultRunner::new(engine));
    let code = rt()?.block_on(async move {
        // Installed before the first lease, so a drain signal never kills a job mid-write.
        let drain = x0_worker::shutdown::drain_signals();
        x0_worker::run(cfg, runner, drain).await
    });
    Ok(code as u8)
}

#[derive(clap::Args)]
pub struct RunArgs {
    #[command(flatten)]
    pub plan: PlanArgs,
    /// Local worker processes.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    #[command(flatten)]
    pub serve: ServeArgs,
    /// Seconds a worker's current job may run on after Ctrl-C.
    #[arg(long, default_value_t = 30.0)]
    pub grace: f64,
}

#[derive(clap::Args)]
pub struct ResumeArgs {
    pub run: PathBuf,
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Put failed jobs back to pending.
    #[arg(long)]
    pub retry_failed: bool,
    #[command(flatten)]
    pub serve: ServeArgs,
    #[arg(long, default_value_t = 30.0)]
    pub grace: f64,
}

pub fn run_run(a: RunArgs) -> anyhow::Result<u8> {
    let rt = rt()?;
    if a.plan.dataset.is_some() || a.plan.compute.is_some() {
        rt.block_on(plan(&a.plan))?;
    }
    rt.block_on(local_run(&a.plan.run, a.workers, &a.serve, a.grace, false))
}

pub fn run_resume(a: ResumeArgs) -> anyhow::Result<u8> {
    rt()?.block_on(local_run(
        &a.run,
        a.workers,
        &a.serve,
        a.grace,
        a.retry_failed,
    ))
}

/// Coordinator in this process, `workers` worker processes, a progress display; Ctrl-C drains.
async fn local_run(
    run: &Path,
    workers: usize,
    serve: &ServeArgs,
    grace: f64,
    retry_failed: bool,
) -> anyhow::Result<u8> {
    let cfg = coordinator_config(run, serve)?;
    let c = start(cfg).await?;
    if retry_failed {
        let n = c.state.db.retry(None).await?;
        println!("retrying {n} failed jobs");
    }
    let exe = std::env::current_exe()?;
    let logs = run.join("logs");
    std::fs::create_dir_all(&logs)?;
    let mut children = Vec::new();
    for i in 0..workers {
        let log = std::fs::File::create(logs.join(format!("worker-{i}.log")))?;
        let child = tokio::process::Command::new(&exe)
            .args(["worker", "--run"])
            .arg(run)
            .args(["--grace", &grace.to_string()])
            .env("X0_LOCAL_WORKER_INDEX", i.to_string())
            .stdout(log.try_clone()?)
            .stderr(log)
            .kill_on_drop(true)
            .spawn()
            .with_context(|| format!("starting worker {i}"))?;
        children.push(child);
    }
    let mp = indicatif::MultiProgress::new();
    let overall = mp.add(indicatif::ProgressBar::new(0));
    overall.set_style(
        indicatif::ProgressStyle::with_template(
            "{prefix:>8} [{elapsed_precise}] {wide_bar} {pos}/{len} {msg} (eta {eta})",
        )
        .expect("template"),
    );
    overall.set_prefix("jobs");
    let bars: Vec<indicatif::ProgressBar> = (0..workers)
        .map(|i| {
            let b = mp.add(indicatif::ProgressBar::new_spinner());
            b.set_prefix(format!("worker {i}"));
            b.set_style(
                indicatif::ProgressStyle::with_template("{prefix:>8} {spinner} {msg}")
                    .expect("template"),
            );
            b
        })
        .collect();
    let t0 = Instant::now();
    let mut interrupted = false;
    let mut sig = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::interrupt())?;
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
    let status = loop {
        let st: Status = c.state.db.status().await?;
        overall.set_length(st.total as u64);
        overall.set_position(
            (st.counts["done"] + st.counts["failed"] + st.counts["cancelled"]) as u64,
        );
        overall.set_message(format!(
            "done {} failed {} leased {}",
            st.counts["done"], st.counts["failed"], st.counts["leased"]
        ));
        for (i, w) in st.workers.iter().enumerate().take(bars.len()) {
            let progress = w
                .progress
                .as_ref()
                .map_or(String::new(), |p| format!(" [{p}]"));
            bars[i].set_message(format!(
                "{} {}{progress} ({} done)",
                w.worker_id,
                w.current_job.as_deref().unwrap_or("idle"),
                w.jobs_done
            ));
            bars[i].tick();
        }
        let mut alive = 0;
        for ch in children.iter_mut() {
            if ch.try_wait()?.is_none() {
                alive += 1;
            }
        }
        if alive == 0 {
            break st;
        }
        tokio::select! {
            _ = tokio::time::sleep(Duration::from_millis(200)) => {}
            _ = sig.recv(), if !interrupted => { interrupted = true; drain(&children); overall.set_message("draining (Ctrl-C)"); }
            _ = term.recv(), if !interrupted => { interrupted = true; drain(&children); }
        }
    };
    for b in &bars {
        b.finish_and_clear();
    }
    overall.finish_and_clear();
    let mut codes = Vec::new();
    for ch in children.iter_mut() {
        codes.push(ch.wait().await?.code().unwrap_or(-1));
    }
    c.shutdown().await?;
    let secs = t0.elapsed().as_secs_f64();
    println!(
        "run {}: {} done, {} failed, {} cancelled, {} pending of {} jobs in {:.1} s with {} workers{}",
        run.display(),
        status.counts["done"],
        status.counts["failed"],
        status.counts["cancelled"],
        status.counts["pending"] + status.counts["leased"],
        status.total,
        secs,
        workers,
        if interrupted {
            " (interrupted: `x0 resume` continues)"
        } else {
            ""
        }
    );
    for f in status.failures.iter().take(10) {
        println!(
            "  {} {} {}: {}",
            f.kind,
            f.key,
            f.error_class.map_or("-", |c| c.as_str()),
            f.message.as_deref().unwrap_or("")
        );
    }
    if codes.iter().any(|&c| c != 0) {
        println!(
            "  worker exit codes: {codes:?} (logs in {})",
            logs.display()
        );
    }
    Ok(
        if status.counts["failed"] + status.counts["cancelled"] > 0 {
            super::exit::INVALID
        } else {
            super::exit::OK
        },
    )
}

fn drain(children: &[tokio::process::Child]) {
    for ch in children {
        if let Some(pid) = ch.id() {
            // SIGTERM starts the worker's drain.
            send_signal(pid, "TERM");
        }
    }
}

fn send_signal(pid: u32, sig: &str) {
    let _ = std::process::Command::new("kill")
        .arg(format!("-{sig}"))
        .arg(pid.to_string())
        .status();
}

#[derive(clap::Args)]
pub struct StatusArgs {
    pub run: PathBuf,
    /// Print JSON: an object whose `counts` maps each state to its number.
    #[arg(long)]
    pub json: bool,
    /// Print again every SECS seconds until nothing is pending or leased (the screen is
    /// redrawn on a terminal).
    #[arg(long, value_name = "SECS")]
    pub watch: Option<f64>,
}

/// Send a request to the run's live coordinator (the rendezvous's URL and token, pinning
/// RUN/tls/cert.pem, 5 s): its answer, or `None` after saying why there was none (it may have
/// stopped), so that the caller reads the queue database instead.
async fn ask_coordinator(
    rd: &RunDir,
    request: impl FnOnce(&reqwest::Client, &str) -> reqwest::RequestBuilder,
) -> Option<reqwest::Response> {
    let (Ok(r), Ok(token)) = (rd.read_rendezvous(), rd.read_token()) else {
        return None;
    };
    if r.finished {
        return None;
    }
    let pin = x0_tls::Identity::in_dir(&rd.tls_dir()).cert;
    let sent = match x0_tls::http_client(&r.url, Some(&pin), Some(Duration::from_secs(5))) {
        Ok(http) => request(&http, &r.url).bearer_auth(&token).send().await,
        Err(e) => {
            not_answered(&r.url, &e.to_string());
            return None;
        }
    };
    match sent {
        Ok(resp) => Some(resp),
        Err(e) => {
            // Refused: the coordinator has stopped, the usual case after a run; say nothing.
            if !x0_tls::is_refused(&e) {
                not_answered(&r.url, &x0_tls::chain(&e));
            }
            None
        }
    }
}

/// Say that the coordinator named in the rendezvous did not answer.
fn not_answered(url: &str, why: &str) {
    eprintln!("note: the coordinator at {url} did not answer ({why}); reading the queue database");
}

/// Status from the live coordinator, else from the local database, else the newest snapshot.
async fn fetch_status(run: &Path) -> anyhow::Result<Status> {
    let rd = RunDir::new(run);
    let ask = |http: &reqwest::Client, url: &str| http.get(format!("{url}/v1/status"));
    if let Some(resp) = ask_coordinator(&rd, ask).await {
        if resp.status().is_success() {
            return Ok(resp.json().await?);
        }
        not_answered(resp.url().as_str(), &resp.status().to_string());
    }
    // The newer of this host's database and the newest snapshot (the coordinator may have run
    // on another node).
    let db = x0_results::records::open_newest(run)
        .await
        .with_context(|| format!("{} is not a run folder", run.display()))?
        .db;
    let s = db.status().await?;
    db.close().await;
    Ok(s)
}

pub fn run_status(a: StatusArgs) -> anyhow::Result<u8> {
    let rt = rt()?;
    let Some(every) = a.watch else {
        let s = rt.block_on(fetch_status(&a.run))?;
        print_status(&a, &s)?;
        return Ok(super::exit::OK);
    };
    use std::io::IsTerminal;
    let redraw = std::io::stdout().is_terminal() && !a.json;
    loop {
        let s = rt.block_on(fetch_status(&a.run))?;
        if redraw {
            print!("\x1b[2J\x1b[H");
        }
        print_status(&a, &s)?;
        if s.settled() {
            return Ok(super::exit::OK);
        }
        std::thread::sleep(Duration::from_secs_f64(every.max(0.1)));
    }
}

/// One status, as text or JSON; with the jobs running now, per worker.
fn print_status(a: &StatusArgs, s: &Status) -> anyhow::Result<()> {
    if a.json {
        println!("{}", serde_json::to_string_pretty(s)?);
        return Ok(());
    }
    println!("{}: {} jobs", a.run.display(), s.total);
    for (k, n) in &s.counts {
        println!("  {k:<10} {n}");
    }
    for (kind, c) in &s.by_kind {
        let done = c.get("done").copied().unwrap_or(0);
        let total: i64 = c.values().sum();
        println!("  {kind:<10} {done}/{total} done");
    }
    if let Some(eta) = s.eta_s {
        println!(
            "  rate {:.2} jobs/s, eta {:.0} s",
            s.jobs_per_s.unwrap_or(0.0),
            eta
        );
    }
    for w in s.workers.iter().filter(|w| w.current_job.is_some()) {
        let progress = w
            .progress
            .as_ref()
            .map_or(String::new(), |p| format!(": {p}"));
        println!(
            "  running {} on {} ({}) for {:.0} s{progress}",
            w.current_job.as_deref().unwrap_or_default(),
            w.worker_id,
            w.host,
            w.last_heartbeat_ms_ago as f64 / 1000.0
        );
    }
    for f in &s.failures {
        println!(
            "  {} {} {} after {} attempts: {}",
            f.kind,
            f.key,
            f.error_class.map_or("-", |c| c.as_str()),
            f.attempts_used,
            f.message.as_deref().unwrap_or("")
        );
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct RetryArgs {
    pub run: PathBuf,
    /// Job key (e.g. obj_000001, 000048, c000001).
    #[arg(long)]
    pub job: String,
    /// Also re-queue a job that finished as done (its artifact changed or went missing), with
    /// every finished job that depends on it; recorded in the queue's history.
    #[arg(long)]
    pub force: bool,
}

pub fn run_retry(a: RetryArgs) -> anyhow::Result<u8> {
    rt()?.block_on(async {
        let rd = RunDir::new(&a.run);
        let body = serde_json::json!({"key": a.job, "force": a.force});
        let ask =
            |http: &reqwest::Client, url: &str| http.post(format!("{url}/v1/retry")).json(&body);
        if let Some(resp) = ask_coordinator(&rd, ask).await {
            if resp.status().is_success() {
                let v: serde_json::Value = resp.json().await.unwrap_or_default();
                match v["keys"].as_array() {
                    Some(keys) => println!("pending again: {}", join_keys(keys)),
                    None => println!("job {} is pending again", a.job),
                }
                return Ok(());
            }
            let t = resp.text().await.unwrap_or_default();
            bail!("retry {}: {t}", a.job);
        }
        let cfg = rd.read_config()?;
        let db = Db::open(&cfg.db_path, false, QueueConfig::default()).await?;
        if a.force {
            let keys = db.invalidate(&a.job).await?;
            println!("pending again: {}", keys.join(", "));
        } else {
            db.retry(Some(&a.job)).await?;
            println!("job {} is pending again", a.job);
        }
        db.close().await;
        Ok(())
    })?;
    Ok(super::exit::OK)
}

#[derive(clap::Args)]
pub struct LogsArgs {
    pub run: PathBuf,
    #[arg(long)]
    pub job: String,
    /// Attempt number (default: the latest).
    #[arg(long)]
    pub attempt: Option<i64>,
    /// Keep printing what the attempt writes while the job runs (`tail -f` until it ends).
    #[arg(long, short = 'f')]
    pub follow: bool,
}

pub fn run_logs(a: LogsArgs) -> anyhow::Result<u8> {
    let logs = a.run.join("logs");
    for kind in ["onboard", "eval", "compute"] {
        let dir = logs.join(kind).join(&a.job);
        if !dir.is_dir() {
            continue;
        }
        let attempt = match a.attempt {
            Some(n) => n,
            None => std::fs::read_dir(&dir)?
                .filter_map(|e| {
                    e.ok()?
                        .file_name()
                        .to_string_lossy()
                        .strip_prefix("attempt-")?
                        .strip_suffix(".log")?
                        .parse::<i64>()
                        .ok()
                })
                .max()
                .context("no attempt logs")?,
        };
        let p = dir.join(format!("attempt-{attempt}.log"));
        let text =
            std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
        println!("== {kind} {} attempt {attempt} ({})", a.job, p.display());
        print!("{text}");
        if a.follow {
            follow(&a.run, &a.job, &p, text.len() as u64)?;
        }
        return Ok(super::exit::OK);
    }
    bail!("no logs for job {} under {}", a.job, logs.display())
}

/// Print what is appended to `log` after `offset` while a worker runs job `key`, then the rest.
fn follow(run: &Path, key: &str, log: &Path, mut offset: u64) -> anyhow::Result<()> {
    use std::io::{Read, Seek, Write};
    let rt = rt()?;
    loop {
        let st = rt.block_on(fetch_status(run))?;
        let running = st
            .workers
            .iter()
            .any(|w| w.current_job.as_deref() == Some(key));
        let mut f =
            std::fs::File::open(log).with_context(|| format!("reading {}", log.display()))?;
        f.seek(std::io::SeekFrom::Start(offset))?;
        let mut new = Vec::new();
        f.read_to_end(&mut new)?;
        offset += new.len() as u64;
        std::io::stdout().write_all(&new)?;
        std::io::stdout().flush()?;
        if !running {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(300));
    }
}

fn join_keys(keys: &[serde_json::Value]) -> String {
    keys.iter()
        .filter_map(|k| k.as_str())
        .collect::<Vec<_>>()
        .join(", ")
}
