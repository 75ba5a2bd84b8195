//! `x0 bench`: measurements reported as numbers, never as timed tests.

use std::time::{Duration, Instant};
use x0_coordinator::db::{Db, NewJob, QueueConfig};
use x0_protocol::rundir::{RunConfig, RunDir};
use x0_protocol::wire::*;

#[derive(clap::Subcommand)]
pub enum Bench {
    /// Full lease → heartbeat → complete cycles of no-op jobs over loopback HTTP against one
    /// in-process coordinator: jobs/s and lease latency percentiles.
    Queue(QueueArgs),
    /// The same workload at several worker counts (real worker processes; compute jobs that
    /// wait, standing for GPU time): speedup and efficiency. Then simulated workers (64–1,024
    /// lightweight tasks) against one coordinator, to show where it saturates.
    Scaling(ScalingArgs),
    /// 3DGS render forward+backward (10k/100k Gaussians at 256x256) and top-5 cosine retrieval
    /// (100k x 384 bank, 1,024 queries): the GPU backend against the CPU reference, same run.
    Kernels(super::bench_kernels::Args),
    /// Static onboarding of one object (fit + feature bank) on the GPU backend and on the CPU
    /// reference in the same run: seconds per object, iterations/s, Gaussians, held-out PSNR.
    Onboard(super::bench_onboard::Args),
    /// The RANSAC PnP solver alone: a problem file (JSONL in, JSONL out) or the synthetic
    /// success/time table, optionally against poselib in the same run.
    Pnp(super::bench_pnp::Args),
    /// DINOv2 describing crops (batched) on the selected engine and on the CPU reference in
    /// the same run, against the built-in descriptor on the same crops: ms per crop, per bank,
    /// per image.
    Features(super::bench_features::Args),
}

#[derive(clap::Args)]
pub struct ScalingArgs {
    /// Worker counts for the real-process runs.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4,8")]
    workers: Vec<usize>,
    /// Use this dataset's real workload (its onboard and eval jobs, planned afresh for each
    /// worker count) instead of `--jobs` compute jobs.
    #[arg(long)]
    dataset: Option<std::path::PathBuf>,
    /// With --dataset: 3DGS iterations per object.
    #[arg(long, default_value_t = 1000)]
    onboard_iterations: usize,
    /// With --dataset: onboarding image downscale.
    #[arg(long, default_value_t = 2)]
    onboard_downscale: u32,
    /// Jobs per run (compute jobs that wait `--job-ms`, standing for GPU time).
    #[arg(long, default_value_t = 64)]
    jobs: usize,
    /// Simulated GPU time per job.
    #[arg(long, default_value_t = 500)]
    job_ms: u64,
    /// Simulated worker counts (0 to skip).
    #[arg(long, value_delimiter = ',', default_value = "64,256,1024")]
    simulate: Vec<usize>,
    /// Simulated job length.
    #[arg(long, default_value_t = 1000)]
    simulate_job_ms: u64,
    /// Also write DIR/scaling.json and DIR/scaling.svg (throughput and efficiency against the
    /// worker count); `x0 report RUN` plots RUN/scaling.json when present.
    #[arg(long)]
    out: Option<std::path::PathBuf>,
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args)]
pub struct QueueArgs {
    /// Concurrent workers (lightweight tasks, one HTTP client each), at least 1.
    #[arg(long, default_value_t = 32, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    workers: usize,
    /// No-op jobs to run, at least 1.
    #[arg(long, default_value_t = 5000, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    jobs: usize,
    /// Print `jobs_per_s`, `lease_p50_ms`, `lease_p99_ms` (and more) as JSON.
    #[arg(long)]
    json: bool,
    /// Serve HTTPS (the run's own certificate, pinned by the workers), as a coordinator bound
    /// beyond loopback does; compare with a run without it.
    #[arg(long)]
    tls: bool,
}

pub fn run(b: Bench) -> anyhow::Result<u8> {
    match b {
        Bench::Queue(a) => queue(a),
        Bench::Scaling(a) => scaling(a),
        Bench::Kernels(a) => super::bench_kernels::run(a),
        Bench::Onboard(a) => super::bench_onboard::run(a),
        Bench::Pnp(a) => super::bench_pnp::run(a),
        Bench::Features(a) => super::bench_features::run(a),
    }
}

/// What each benchmark worker does with a job.
struct BenchWork {
    /// One HTTP client (connection pool) for all workers, instead of one each.
    shared_client: bool,
    heartbeat: bool,
    /// Simulated compute per job (a sleep).
    job_ms: u64,
    /// Pause before asking again when no job is ready.
    idle_ms: u64,
    /// The certificate to pin when the coordinator serves HTTPS.
    pin: Option<std::path::PathBuf>,
}

/// `n` workers as tasks: register, then lease → (heartbeat) → (sleep) → complete until the
/// queue is drained. Returns every lease latency in ms.
async fn bench_workers(
    url: &str,
    token: &str,
    n: usize,
    work: &BenchWork,
) -> anyhow::Result<Vec<f64>> {
    let client = || x0_tls::http_client(url, work.pin.as_deref(), None);
    let shared = client()?;
    let mut tasks = Vec::new();
    for w in 0..n {
        let http = if work.shared_client {
            shared.clone()
        } else {
            client()?
        };
        let (url, token) = (url.to_string(), token.to_string());
        let (heartbeat, job_ms, idle_ms) = (work.heartbeat, work.job_ms, work.idle_ms);
        tasks.push(tokio::spawn(async move {
            let post = |path: &str| http.post(format!("{url}/v1{path}")).bearer_auth(&token);
            let reg: RegisterResponse = post("/register")
                .json(&RegisterRequest {
                    host: "bench".into(),
                    pid: w as u32,
                    device: serde_json::Value::Null,
                    scheduler: Default::default(),
                })
                .send()
                .await?
                .json()
                .await?;
            let mut lat = Vec::new();
            loop {
                let t = Instant::now();
                let r: LeaseResponse = post("/lease")
                    .json(&LeaseRequest {
                        worker_id: reg.worker_id.clone(),
                        wait_ms: 0,
                    })
                    .send()
                    .await?
                    .json()
                    .await?;
                let Some(job) = r.job else {
                    if r.drained {
                        break;
                    }
                    if idle_ms > 0 {
                        tokio::time::sleep(Duration::from_millis(idle_ms)).await;
                    }
                    continue;
                };
                lat.push(t.elapsed().as_secs_f64() * 1e3);
                let jr = JobRef::of(&reg.worker_id, &job);
                if heartbeat {
                    let s = post("/heartbeat").json(&jr).send().await?.status();
                    anyhow::ensure!(s.is_success(), "heartbeat {s}");
                }
                if job_ms > 0 {
                    tokio::time::sleep(Duration::from_millis(job_ms)).await;
                }
                let s = post("/complete")
                    .json(&CompleteRequest {
                        lease: jr,
                        artifacts: vec![],
                        stage_ms: Default::default(),
                    })
                    .send()
                    .await?
                    .status();
                anyhow::ensure!(s.is_success(), "complete {s}");
            }
            Ok::<_, anyhow::Error>(lat)
        }));
    }
    let mut lat = Vec::new();
    for t in tasks {
        lat.extend(t.await??);
    }
    Ok(lat)
}

/// A throwaway run in $TMPDIR with `n` compute jobs and its coordinator, started in this process.
/// Returns the coordinator, the token and the folder to remove afterwards.
async fn bench_coordinator(
    name: &str,
    n: usize,
    params: &serde_json::Value,
    tls: bool,
) -> anyhow::Result<(x0_coordinator::Coordinator, String, std::path::PathBuf)> {
    let tmp = std::env::temp_dir().join(format!("x0-bench-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let run = RunDir::new(tmp.join("run"));
    std::fs::create_dir_all(&run.root)?;
    let token = run.ensure_token()?;
    let db_path = tmp.join("db/queue.db");
    std::fs::create_dir_all(db_path.parent().expect("has a parent"))?;
    run.write_config(&RunConfig {
        dataset: None,
        split: None,
        task: None,
        db_path: db_path.clone(),
        created_at_ms: 0,
        features: None,
        weights: None,
        layer: None,
        grid: None,
        pca: None,
        template_size: None,
    })?;
    let db = Db::open(&db_path, true, QueueConfig::default()).await?;
    let jobs: Vec<NewJob> = (0..n)
        .map(|i| NewJob {
            kind: "compute".into(),
            key: format!("c{i:07}"),
            params: params.clone(),
            max_attempts: 3,
            priority: 0,
            deps: vec![],
        })
        .collect();
    db.add_jobs(&jobs).await?;
    db.close().await;
    let mut cfg = x0_coordinator::CoordinatorConfig::new(run.root.clone(), db_path);
    cfg.snapshot_every = Duration::from_secs(3600);
    if tls {
        cfg.tls = x0_coordinator::TlsMode::On;
    }
    Ok((x0_coordinator::start(cfg).await?, token, tmp))
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        return f64::NAN;
    }
    v[((v.len() as f64 - 1.0) * p).round() as usize]
}

fn queue(a: QueueArgs) -> anyhow::Result<u8> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let params = serde_json::json!({"ms": 0});
        let (c, token, tmp) = bench_coordinator("queue", a.jobs, &params, a.tls).await?;
        let pin = a.tls.then(|| x0_tls::Identity::in_dir(&RunDir::new(tmp.join("run")).tls_dir()).cert);
        let t0 = Instant::now();
        let mut lat = bench_workers(&c.url, &token, a.workers, &BenchWork { shared_client: false, heartbeat: true, job_ms: 0, idle_ms: 0, pin }).await?;
        let secs = t0.elapsed().as_secs_f64();
        let st = c.state.db.status().await?;
        anyhow::ensure!(st.counts["done"] as usize == a.jobs, "only {} of {} jobs done", st.counts["done"], a.jobs);
        c.shutdown().await?;
        let _ = std::fs::remove_dir_all(&tmp);
        let jobs_per_s = a.jobs as f64 / secs;
        let (p50, p99) = (pct(&mut lat, 0.5), pct(&mut lat, 0.99));
        let out = serde_json::json!({
            "workers": a.workers, "jobs": a.jobs, "seconds": secs, "jobs_per_s": jobs_per_s,
            "lease_p50_ms": p50, "lease_p99_ms": p99, "coordinator_ms_per_job": secs * 1e3 / a.jobs as f64,
            "requests_per_job": 3, "tls": a.tls,
        });
        if a.json {
            println!("{}", serde_json::to_string_pretty(&out)?);
        } else {
            println!("{} no-op jobs (lease → heartbeat → complete over loopback {}), {} workers: {:.0} jobs/s, lease latency p50 {:.2} ms, p99 {:.2} ms, {:.3} ms of coordinator time per job", a.jobs, if a.tls { "HTTPS" } else { "HTTP" }, a.workers, jobs_per_s, p50, p99, secs * 1e3 / a.jobs as f64);
        }
        Ok::<_, anyhow::Error>(())
    })?;
    Ok(super::exit::OK)
}

/// Makespan of a finished run from its attempts: first start to last end, seconds.
/// (makespan in s, jobs) of a finished run.
async fn makespan(db_path: &std::path::Path) -> anyhow::Result<(f64, usize)> {
    let db = Db::open(db_path, false, QueueConfig::default()).await?;
    let st = db.status().await?;
    anyhow::ensure!(
        st.counts["done"] == st.total,
        "not every job finished: {:?}",
        st.counts
    );
    let (a, b) = db.done_span_ms().await?;
    db.close().await;
    Ok(((b - a) as f64 / 1000.0, st.total as usize))
}

fn scaling(a: ScalingArgs) -> anyhow::Result<u8> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let exe = std::env::current_exe()?;
    let base = std::env::temp_dir().join(format!("x0-bench-scaling-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let mut rows = Vec::new();
    let mut t1 = None;
    for &w in &a.workers {
        let run = base.join(format!("run-w{w}"));
        let db = base.join(format!("db-w{w}/queue.db"));
        let t = Instant::now();
        let mut cmd = std::process::Command::new(&exe);
        cmd.args(["run", "--run"]).arg(&run).args(["--db"]).arg(&db);
        match &a.dataset {
            Some(ds) => cmd.arg("--dataset").arg(ds).args([
                "--onboard-iterations",
                &a.onboard_iterations.to_string(),
                "--onboard-downscale",
                &a.onboard_downscale.to_string(),
            ]),
            None => cmd.args([
                "--compute",
                &a.jobs.to_string(),
                "--compute-ms",
                &a.job_ms.to_string(),
                "--compute-sleep",
            ]),
        };
        let o = cmd
            .args(["--workers", &w.to_string()])
            .env("RUST_LOG", "error")
            .output()?;
        anyhow::ensure!(
            o.status.success(),
            "x0 run with {w} workers failed: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let wall = t.elapsed().as_secs_f64();
        let (span, jobs) = rt.block_on(makespan(&db))?;
        // The ideal makespan is known for equal compute jobs only.
        let ideal = a
            .dataset
            .is_none()
            .then(|| (a.jobs as f64 / w as f64).ceil() * a.job_ms as f64 / 1000.0);
        // Speedup against the first worker count, scaled as if it were one worker.
        let t_one = *t1.get_or_insert(span * w as f64);
        let speedup = t_one / span;
        rows.push(serde_json::json!({"workers": w, "jobs": jobs, "makespan_s": span, "wall_s": wall, "ideal_s": ideal, "speedup": speedup, "efficiency": speedup / w as f64, "efficiency_vs_ideal": ideal.map(|i| i / span)}));
    }
    let mut sim = Vec::new();
    for &k in a.simulate.iter().filter(|&&k| k > 0) {
        sim.push(rt.block_on(simulate(k, a.simulate_job_ms))?);
    }
    let _ = std::fs::remove_dir_all(&base);
    let jobs = rows
        .first()
        .and_then(|r| r["jobs"].as_u64())
        .unwrap_or(a.jobs as u64);
    let workload = match &a.dataset {
        Some(d) => format!("dataset {}", d.display()),
        None => format!("{} compute jobs of {} ms", a.jobs, a.job_ms),
    };
    let out = serde_json::json!({"workload": workload, "jobs": jobs, "job_ms": a.dataset.is_none().then_some(a.job_ms), "runs": rows, "simulated": sim});
    if let Some(dir) = &a.out {
        let json = serde_json::to_string_pretty(&out)? + "\n";
        x0_core::fsutil::atomic_write(&dir.join("scaling.json"), json.as_bytes())?;
        let svg = x0_results::report::scaling_svg(&out)?;
        x0_core::fsutil::atomic_write(&dir.join("scaling.svg"), svg.as_bytes())?;
        eprintln!("wrote {0}/scaling.json and {0}/scaling.svg", dir.display());
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(super::exit::OK);
    }
    println!("{workload} ({jobs} jobs), real worker processes:");
    println!(
        "  {:>7} {:>10} {:>9} {:>8} {:>10} {:>10}",
        "workers", "makespan s", "ideal s", "speedup", "efficiency", "vs ideal"
    );
    for r in &rows {
        println!(
            "  {:>7} {:>10.2} {:>9.2} {:>8.2} {:>10.3} {:>10.3}",
            r["workers"],
            r["makespan_s"].as_f64().unwrap(),
            r["ideal_s"].as_f64().unwrap_or(f64::NAN),
            r["speedup"].as_f64().unwrap(),
            r["efficiency"].as_f64().unwrap(),
            r["efficiency_vs_ideal"].as_f64().unwrap_or(f64::NAN)
        );
    }
    if !sim.is_empty() {
        println!(
            "simulated workers (tasks sharing one HTTP client pool), {} ms jobs, one coordinator:",
            a.simulate_job_ms
        );
        println!(
            "  {:>7} {:>12} {:>12} {:>10} {:>12}",
            "workers", "demand job/s", "served job/s", "efficiency", "lease p99 ms"
        );
        for r in &sim {
            println!(
                "  {:>7} {:>12.0} {:>12.0} {:>10.3} {:>12.2}",
                r["workers"],
                r["demand_jobs_per_s"].as_f64().unwrap(),
                r["jobs_per_s"].as_f64().unwrap(),
                r["efficiency"].as_f64().unwrap(),
                r["lease_p99_ms"].as_f64().unwrap()
            );
        }
    }
    Ok(super::exit::OK)
}

/// `k` simulated workers, each doing 3 jobs of `job_ms` (tokio sleeps) through the real HTTP API.
async fn simulate(k: usize, job_ms: u64) -> anyhow::Result<serde_json::Value> {
    let n = 3 * k;
    let (c, token, tmp) = bench_coordinator(
        &format!("sim-{k}"),
        n,
        &serde_json::json!({"ms": job_ms, "sleep": true}),
        false,
    )
    .await?;
    let t0 = Instant::now();
    let mut lat = bench_workers(
        &c.url,
        &token,
        k,
        &BenchWork {
            shared_client: true,
            heartbeat: false,
            job_ms,
            idle_ms: 20,
            pin: None,
        },
    )
    .await?;
    let secs = t0.elapsed().as_secs_f64();
    c.shutdown().await?;
    let _ = std::fs::remove_dir_all(&tmp);
    let demand = k as f64 / (job_ms as f64 / 1000.0);
    let served = n as f64 / secs;
    Ok(
        serde_json::json!({"workers": k, "jobs": n, "seconds": secs, "demand_jobs_per_s": demand, "jobs_per_s": served, "efficiency": (3.0 * job_ms as f64 / 1000.0) / secs, "lease_p99_ms": pct(&mut lat, 0.99)}),
    )
}
