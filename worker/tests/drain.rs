//! A drain, in-process: the worker runs against a real coordinator (SQLite, HTTP on loopback),
//! the drain future resolves while a job runs, the job is interrupted after the grace period
//! and released (pending again, its attempt given back), no other job is leased, and the
//! worker exits 0.

use std::sync::Arc;
use std::sync::mpsc;
use std::time::{Duration, Instant};
use x0_coordinator::db::{Db, NewJob, QueueConfig};
use x0_coordinator::{CoordinatorConfig, start};
use x0_protocol::job::{ErrorClass, JobContext, JobError, JobOutcome, JobRunner, JobSpec};
use x0_protocol::rundir::{RunConfig, RunDir};
use x0_worker::{Endpoint, WorkerConfig, exit};

/// Runs until cancelled, telling the test which job it started.
struct Blocking {
    started: std::sync::Mutex<mpsc::Sender<String>>,
}

impl JobRunner for Blocking {
    fn run(&self, spec: &JobSpec, ctx: &JobContext) -> Result<JobOutcome, JobError> {
        let _ = self.started.lock().unwrap().send(spec.key.clone());
        let t = Instant::now();
        while !ctx.cancelled() {
            if t.elapsed() > Duration::from_secs(60) {
                return Err(JobError::new(ErrorClass::Internal, "never cancelled"));
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        Err(JobError::new(
            ErrorClass::Interrupted,
            "interrupted by a drain",
        ))
    }
}

async fn plan(run: &RunDir, db_path: &std::path::Path) {
    run.ensure_token().unwrap();
    let db = Db::open(db_path, true, QueueConfig::default())
        .await
        .unwrap();
    db.init_run(&run.root.display().to_string(), None, None, None)
        .await
        .unwrap();
    let job = |i: usize| NewJob {
        kind: "compute".into(),
        key: format!("c{i:06}"),
        params: serde_json::json!({"ms": 1}),
        max_attempts: 3,
        priority: 0,
        deps: vec![],
    };
    db.add_jobs(&[job(1), job(2)]).await.unwrap();
    db.close().await;
    run.write_config(&RunConfig {
        dataset: None,
        split: None,
        task: None,
        db_path: db_path.to_path_buf(),
        created_at_ms: 0,
        features: None,
        weights: None,
        layer: None,
        grid: None,
        pca: None,
        template_size: None,
    })
    .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_drain_releases_the_running_job_and_takes_no_new_lease() {
    let tmp = tempfile::tempdir().unwrap();
    let run = RunDir::new(tmp.path());
    let db_path = tmp.path().join("local").join("queue.db");
    std::fs::create_dir_all(db_path.parent().unwrap()).unwrap();
    plan(&run, &db_path).await;
    let mut ccfg = CoordinatorConfig::new(tmp.path().to_path_buf(), db_path.clone());
    ccfg.bind = "127.0.0.1".parse().unwrap();
    let coordinator = start(ccfg).await.unwrap();

    let (started_tx, started_rx) = mpsc::channel();
    let runner = Arc::new(Blocking {
        started: std::sync::Mutex::new(started_tx),
    });
    let (drain_tx, drain_rx) = tokio::sync::oneshot::channel::<()>();
    let cfg = WorkerConfig {
        run_dir: tmp.path().to_path_buf(),
        endpoint: Endpoint::RunDir,
        grace: Duration::from_millis(200),
        connect_timeout: Duration::from_secs(10),
        lease_wait_ms: 200,
        device: serde_json::json!({"backend": "test"}),
    };
    let worker = tokio::spawn(x0_worker::run(cfg, runner, async move {
        let _ = drain_rx.await;
    }));
    let key = tokio::task::spawn_blocking(move || started_rx.recv_timeout(Duration::from_secs(30)))
        .await
        .unwrap()
        .expect("the worker leased a job");
    drain_tx.send(()).unwrap();
    let code = tokio::time::timeout(Duration::from_secs(30), worker)
        .await
        .expect("the worker exits after a drain")
        .unwrap();
    assert_eq!(code, exit::OK);
    coordinator.shutdown().await.unwrap();

    let db = Db::open(&db_path, false, QueueConfig::default())
        .await
        .unwrap();
    let status = db.status().await.unwrap();
    assert_eq!(status.counts["pending"], 2, "both jobs pending: {status:?}");
    assert_eq!(status.counts["done"], 0);
    let attempts = db.attempts().await.unwrap();
    assert_eq!(
        attempts.len(),
        1,
        "one attempt, of {key}, and no lease after the drain: {attempts:?}"
    );
    assert_eq!(attempts[0].0, key);
    db.close().await;
}
