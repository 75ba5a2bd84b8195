//! `x0 bench`: measurements reported as numbers, never as timed tests.

use std::sync::Arc;
use std::time::{Duration, Instant};
use x0_coordinator::db::{Db, NewJob, QueueConfig};
use x0_coordinator::protocol::*;
use x0_coordinator::rundir::{RunConfig, RunDir};

#[derive(clap::Subcommand)]
pub enum Bench {
    /// Full lease → heartbeat → complete cycles of no-op jobs over loopback HTTP against one
    /// in-process coordinator: jobs/s and lease latency percentiles.
    Queue(QueueArgs),
}

#[derive(clap::Args)]
pub struct QueueArgs {
    /// Concurrent workers (lightweight tasks, one HTTP client each).
    #[arg(long, default_value_t = 32)]
    workers: usize,
    /// No-op jobs to run.
    #[arg(long, default_value_t = 5000)]
    jobs: usize,
    /// Print `jobs_per_s`, `lease_p50_ms`, `lease_p99_ms` (and more) as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(b: Bench) -> anyhow::Result<u8> {
    match b {
        Bench::Queue(a) => queue(a),
    }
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
        let tmp = std::env::temp_dir().join(format!("x0-bench-queue-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        let run = RunDir::new(tmp.join("run"));
        std::fs::create_dir_all(&run.root)?;
        let token = run.ensure_token()?;
        let db_path = tmp.join("db/queue.db");
        std::fs::create_dir_all(db_path.parent().unwrap())?;
        run.write_config(&RunConfig { dataset: None, split: None, task: None, db_path: db_path.clone(), created_at_ms: 0 })?;
        let db = Db::open(&db_path, true, QueueConfig::default()).await?;
        let jobs: Vec<NewJob> = (0..a.jobs).map(|i| NewJob { kind: "compute".into(), key: format!("c{i:07}"), params: serde_json::json!({"ms": 0}), max_attempts: 3, priority: 0, deps: vec![] }).collect();
        db.add_jobs(&jobs).await?;
        db.close().await;
        let mut cfg = x0_coordinator::CoordinatorConfig::new(run.root.clone(), db_path);
        cfg.snapshot_every = Duration::from_secs(3600);
        let c = x0_coordinator::start(cfg).await?;
        let url = Arc::new(c.url.clone());
        let token = Arc::new(token);
        let t0 = Instant::now();
        let mut tasks = Vec::new();
        for w in 0..a.workers {
            let (url, token) = (url.clone(), token.clone());
            tasks.push(tokio::spawn(async move {
                let http = reqwest::Client::new();
                let post = |path: &str| http.post(format!("{url}/v1{path}")).bearer_auth(token.as_str());
                let reg: RegisterResponse = post("/register").json(&RegisterRequest { host: "bench".into(), pid: w as u32, device: serde_json::Value::Null, scheduler: Default::default() }).send().await?.json().await?;
                let mut lat = Vec::new();
                loop {
                    let t = Instant::now();
                    let r: LeaseResponse = post("/lease").json(&LeaseRequest { worker_id: reg.worker_id.clone(), wait_ms: 0 }).send().await?.json().await?;
                    let Some(job) = r.job else {
                        if r.drained { break; }
                        continue;
                    };
                    lat.push(t.elapsed().as_secs_f64() * 1e3);
                    let jr = JobRef { worker_id: reg.worker_id.clone(), job_id: job.job_id, attempt: job.attempt };
                    let s = post("/heartbeat").json(&jr).send().await?.status();
                    anyhow::ensure!(s.is_success(), "heartbeat {s}");
                    let s = post("/complete").json(&CompleteRequest { worker_id: jr.worker_id.clone(), job_id: jr.job_id, attempt: jr.attempt, artifacts: vec![], stage_ms: Default::default() }).send().await?.status();
                    anyhow::ensure!(s.is_success(), "complete {s}");
                }
                Ok::<_, anyhow::Error>(lat)
            }));
        }
        let mut lat = Vec::new();
        for t in tasks {
            lat.extend(t.await??);
        }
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
            "requests_per_job": 3,
        });
        if a.json {
            println!("{}", serde_json::to_string_pretty(&out)?);
        } else {
            println!("{} no-op jobs (lease → heartbeat → complete over loopback HTTP), {} workers: {:.0} jobs/s, lease latency p50 {:.2} ms, p99 {:.2} ms, {:.3} ms of coordinator time per job", a.jobs, a.workers, jobs_per_s, p50, p99, secs * 1e3 / a.jobs as f64);
        }
        Ok::<_, anyhow::Error>(())
    })?;
    Ok(super::exit::OK)
}
