//! The job system with real processes, real HTTP and real SQLite: worker crashes, coordinator
//! crashes and resume, drains, permanent failures, many workers, and the API's auth and errors.

mod common;

use common::procs::*;
use common::*;
use std::path::Path;
use std::time::{Duration, Instant};
use x0_coordinator::db::{Db, QueueConfig};
use x0_protocol::rundir::RunDir;

/// Open the queue after the coordinator has exited (tests only).
fn open_db(run: &Path) -> (tokio::runtime::Runtime, Db) {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let cfg = RunDir::new(run).read_config().unwrap();
    let db = rt
        .block_on(Db::open(&cfg.db_path, false, QueueConfig::default()))
        .unwrap();
    (rt, db)
}

/// A worker registered straight in the database (leases go to registered workers only).
fn db_worker(rt: &tokio::runtime::Runtime, db: &Db) -> String {
    rt.block_on(db.register_worker(&x0_protocol::wire::RegisterRequest {
        host: "test".into(),
        pid: std::process::id(),
        device: serde_json::Value::Null,
        scheduler: Default::default(),
    }))
    .unwrap()
}

/// Every job done exactly once: one accepted completion, one artifact that matches its record.
fn assert_each_done_once(run: &Path, n: usize) {
    let (rt, db) = open_db(run);
    let st = rt.block_on(db.status()).unwrap();
    assert_eq!(st.counts["done"] as usize, n, "{:?}", st.counts);
    let attempts = rt.block_on(db.attempts()).unwrap();
    let mut done_per_job = std::collections::BTreeMap::<String, (usize, i64)>::new();
    for (key, attempt, outcome) in &attempts {
        if outcome.as_deref() == Some("done") {
            let e = done_per_job.entry(key.clone()).or_default();
            e.0 += 1;
            e.1 = *attempt;
        }
    }
    assert_eq!(done_per_job.len(), n);
    assert!(
        done_per_job.values().all(|(c, _)| *c == 1),
        "a job completed twice"
    );
    let arts = rt.block_on(db.artifacts()).unwrap();
    assert_eq!(arts.len(), n, "one artifact per job");
    for (key, path, size, sha) in &arts {
        let p = run.join(path);
        let bytes = std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        assert_eq!(bytes.len() as i64, *size);
        assert_eq!(
            &x0_core::fsutil::sha256_file(&p).unwrap(),
            sha,
            "{key}: artifact differs from its record"
        );
        let v: serde_json::Value = serde_json::from_slice(&bytes).expect("artifact not torn");
        assert_eq!(v["key"], key.as_str());
        assert_eq!(
            v["attempt"].as_i64().unwrap(),
            done_per_job[key].1,
            "{key}: the artifact is from the accepted attempt"
        );
    }
    let dirs = std::fs::read_dir(run.join("compute"))
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| !e.file_name().to_string_lossy().ends_with(".tmp"))
        .count();
    assert_eq!(dirs, n, "no duplicated job folders");
    rt.block_on(db.close());
}

#[test]
fn killed_worker_job_is_leased_again_and_completes_once() {
    let tmp = tempfile::tempdir().unwrap();
    let run = plan_compute(tmp.path(), 3, 1500);
    let coord = start_coordinator(&run, &["--lease-ttl-ms", "1000", "--backoff-ms", "50"]);
    let mut a = spawn(
        &["worker", "--run", run.to_str().unwrap()],
        &tmp.path().join("a.log"),
    );
    wait_for("a lease", Duration::from_secs(20), || {
        count(&status(&run), "leased") == 1
    });
    std::thread::sleep(Duration::from_millis(300));
    signal(&a, "KILL");
    wait_exit(&mut a, Duration::from_secs(5));
    let mut b = spawn(
        &["worker", "--run", run.to_str().unwrap()],
        &tmp.path().join("b.log"),
    );
    assert_eq!(
        wait_exit(&mut b, Duration::from_secs(60)),
        0,
        "{}",
        read(&tmp.path().join("b.log"))
    );
    stop_coordinator(coord);
    assert_each_done_once(&run, 3);
    let (rt, db) = open_db(&run);
    let outcomes: Vec<_> = rt
        .block_on(db.attempts())
        .unwrap()
        .into_iter()
        .filter(|a| a.0 == "c000001")
        .map(|a| a.2)
        .collect();
    assert_eq!(
        outcomes,
        vec![Some("expired".to_string()), Some("done".to_string())]
    );
    assert!(
        run.join("snapshots").read_dir().unwrap().count() >= 1,
        "final snapshot"
    );
}

#[test]
fn killed_coordinator_resumes_without_losing_or_repeating_jobs() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let db = tmp.path().join("db/q.db");
    let mut r = spawn(
        &[
            "run",
            "--run",
            run.to_str().unwrap(),
            "--compute",
            "30",
            "--compute-ms",
            "150",
            "--workers",
            "2",
            "--db",
            db.to_str().unwrap(),
        ],
        &tmp.path().join("run1.log"),
    );
    wait_for("some jobs done", Duration::from_secs(60), || {
        run.join("coordinator.json").is_file() && {
            let o = run_x0(&["status", run.to_str().unwrap(), "--json"]);
            o.status.success()
                && serde_json::from_str::<serde_json::Value>(&stdout(&o))
                    .map(|s| count(&s, "done") >= 5)
                    .unwrap_or(false)
        }
    });
    signal(&r, "KILL");
    wait_exit(&mut r, Duration::from_secs(5));
    // The orphaned workers keep retrying and find the new coordinator through coordinator.json.
    let o = run_x0(&["resume", run.to_str().unwrap(), "--workers", "2"]);
    assert!(o.status.success(), "resume: {}{}", stdout(&o), stderr(&o));
    assert!(stdout(&o).contains("30 done"), "{}", stdout(&o));
    // Let orphans notice the drained queue and leave.
    std::thread::sleep(Duration::from_millis(500));
    assert_each_done_once(&run, 30);
}

#[test]
fn drain_releases_without_consuming_an_attempt_and_exits_0() {
    let tmp = tempfile::tempdir().unwrap();
    let run = plan_compute(tmp.path(), 2, 5000);
    let mut coord = start_coordinator(&run, &[]);
    for sig in ["USR1", "TERM"] {
        let mut w = spawn(
            &["worker", "--run", run.to_str().unwrap(), "--grace", "0.2"],
            &tmp.path().join(format!("{sig}.log")),
        );
        wait_for("a lease", Duration::from_secs(20), || {
            count(&status(&run), "leased") == 1
        });
        signal(&w, sig);
        assert_eq!(
            wait_exit(&mut w, Duration::from_secs(10)),
            0,
            "{}",
            read(&tmp.path().join(format!("{sig}.log")))
        );
        let s = status(&run);
        assert_eq!((count(&s, "pending"), count(&s, "leased")), (2, 0));
    }
    signal(&coord, "TERM");
    wait_exit(&mut coord, Duration::from_secs(20));
    let (rt, db) = open_db(&run);
    let outcomes: Vec<_> = rt
        .block_on(db.attempts())
        .unwrap()
        .into_iter()
        .map(|a| a.2)
        .collect();
    assert_eq!(
        outcomes,
        vec![Some("released".to_string()), Some("released".to_string())]
    );
    // Released attempts were not consumed: the next lease is attempt 1 of 3 again.
    let w = db_worker(&rt, &db);
    let job = match rt.block_on(db.lease(&w)).unwrap() {
        x0_coordinator::db::LeaseOutcome::Job(j) => j,
        _ => panic!("expected a job"),
    };
    assert_eq!((job.attempt, job.attempts_used), (3, 1));
}

#[test]
fn a_job_within_grace_finishes_before_the_worker_exits() {
    let tmp = tempfile::tempdir().unwrap();
    let run = plan_compute(tmp.path(), 3, 800);
    let mut coord = start_coordinator(&run, &[]);
    let mut w = spawn(
        &["worker", "--run", run.to_str().unwrap(), "--grace", "20"],
        &tmp.path().join("w.log"),
    );
    wait_for("a lease", Duration::from_secs(20), || {
        count(&status(&run), "leased") == 1
    });
    signal(&w, "TERM");
    assert_eq!(wait_exit(&mut w, Duration::from_secs(20)), 0);
    let s = status(&run);
    assert_eq!(
        (count(&s, "done"), count(&s, "pending")),
        (1, 2),
        "finished the current job, took no new one"
    );
    signal(&coord, "TERM");
    wait_exit(&mut coord, Duration::from_secs(20));
}

#[test]
fn an_always_failing_job_fails_after_max_attempts_and_the_rest_completes() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let o = run_x0(&[
        "run",
        "--run",
        run.to_str().unwrap(),
        "--compute",
        "6",
        "--compute-ms",
        "10",
        "--compute-fail",
        "1",
        "--workers",
        "2",
        "--backoff-ms",
        "20",
        "--db",
        tmp.path().join("db/q.db").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}{}", stdout(&o), stderr(&o));
    let s = status(&run);
    assert_eq!((count(&s, "done"), count(&s, "failed")), (5, 1));
    let f = &s["failures"][0];
    assert_eq!(f["key"], "c000001");
    assert_eq!(f["error_class"], "internal");
    assert_eq!(f["attempts_used"], 3);
    let (rt, db) = open_db(&run);
    let (_, attempt, tail) = rt.block_on(db.attempt_log("c000001", None)).unwrap();
    assert_eq!(attempt, 3);
    assert!(tail.unwrap().contains("failing on purpose"));
    rt.block_on(db.close());
    let o = run_x0(&[
        "logs",
        run.to_str().unwrap(),
        "--job",
        "c000001",
        "--attempt",
        "2",
    ]);
    assert!(
        stdout(&o).contains("attempt 2") && stdout(&o).contains("failing on purpose"),
        "{}",
        stdout(&o)
    );
    // Retry puts it back; it fails again (params say so) but the command works.
    let o = run_x0(&["retry", run.to_str().unwrap(), "--job", "c000001"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(count(&status(&run), "pending"), 1);
}

#[test]
fn sixteen_workers_run_two_thousand_jobs_exactly_once() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let o = run_x0(&[
        "run",
        "--run",
        run.to_str().unwrap(),
        "--compute",
        "2000",
        "--compute-ms",
        "0",
        "--workers",
        "16",
        "--db",
        tmp.path().join("db/q.db").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}{}", stdout(&o), stderr(&o));
    assert_each_done_once(&run, 2000);
    // Re-planning is idempotent.
    plan(&run, &["--compute", "2000", "--compute-ms", "0"]);
    assert_eq!(status(&run)["total"], 2000);
}

#[test]
fn requests_need_the_token_and_well_formed_bodies() {
    let tmp = tempfile::tempdir().unwrap();
    let run = plan_compute(tmp.path(), 2, 100);
    let mut coord = start_coordinator(&run, &[]);
    let rd = RunDir::new(&run);
    let url = rd.read_rendezvous().unwrap().url;
    let token = rd.read_token().unwrap();
    assert_eq!(
        std::fs::metadata(rd.token_path())
            .map(|m| {
                use std::os::unix::fs::PermissionsExt;
                m.permissions().mode() & 0o777
            })
            .unwrap(),
        0o600
    );
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let http = x0_tls::http_client("http://", None, None).unwrap();
        let before = status(&run);
        let lease = serde_json::json!({"worker_id": "x", "wait_ms": 0});
        for auth in [None, Some("wrong"), Some("")] {
            let mut req = http.post(format!("{url}/v1/lease")).json(&lease);
            if let Some(t) = auth {
                req = req.bearer_auth(t);
            }
            let r = req.send().await.unwrap();
            assert_eq!(r.status(), 401);
            let r = http.get(format!("{url}/v1/status")).send().await.unwrap();
            assert_eq!(r.status(), 401);
            let r = http.get(format!("{url}/metrics")).send().await.unwrap();
            assert_eq!(r.status(), 401);
        }
        assert_eq!(
            status(&run)["counts"],
            before["counts"],
            "no state change without the token"
        );
        assert_eq!(
            http.get(format!("{url}/healthz"))
                .send()
                .await
                .unwrap()
                .status(),
            200
        );
        // Malformed JSON: 400 with a message, nothing changed.
        let r = http
            .post(format!("{url}/v1/lease"))
            .bearer_auth(&token)
            .header("content-type", "application/json")
            .body("{\"worker_id\": ")
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 400);
        let body: serde_json::Value = r.json().await.unwrap();
        assert!(
            body["error"].as_str().unwrap().contains("malformed"),
            "{body}"
        );
        let r = http
            .post(format!("{url}/v1/complete"))
            .bearer_auth(&token)
            .json(&serde_json::json!({"job_id": "one"}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 400);
        // A stale fencing token: 409.
        let r = http
            .post(format!("{url}/v1/heartbeat"))
            .bearer_auth(&token)
            .json(&serde_json::json!({"worker_id": "x", "job_id": 1, "attempt": 7, "lease_secret": "00"}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 409);
        // A worker id the coordinator never issued: no lease (403), nothing changed.
        let r = http
            .post(format!("{url}/v1/lease"))
            .bearer_auth(&token)
            .json(&lease)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 403);
        assert_eq!(status(&run)["counts"], before["counts"]);
        let m = http
            .get(format!("{url}/metrics"))
            .bearer_auth(&token)
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap();
        assert!(
            m.contains("x0_jobs{state=\"pending\"} 2")
                && m.contains("x0_unauthorized_total 9")
                && m.contains("x0_stale_total 1"),
            "{m}"
        );
    });
    signal(&coord, "TERM");
    wait_exit(&mut coord, Duration::from_secs(20));
}

#[test]
fn worker_exit_codes_for_configuration_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let run = plan_compute(tmp.path(), 1, 100);
    let mut coord = start_coordinator(&run, &[]);
    let url = RunDir::new(&run).read_rendezvous().unwrap().url;
    let bad = tmp.path().join("bad-token");
    std::fs::write(&bad, "nope").unwrap();
    let o = run_x0(&[
        "worker",
        "--run",
        run.to_str().unwrap(),
        "--coordinator",
        &url,
        "--token-file",
        bad.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(3), "{}", stderr(&o));
    let o = run_x0(&[
        "worker",
        "--run",
        run.to_str().unwrap(),
        "--coordinator",
        &url,
        "--token-file",
        tmp.path().join("missing").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(3));
    signal(&coord, "TERM");
    wait_exit(&mut coord, Duration::from_secs(20));
    // Nobody listening: transient.
    let o = worker_at(&run, "http://127.0.0.1:9", &["--connect-timeout", "1"]);
    assert_eq!(o.status.code(), Some(4), "{}", stderr(&o));
}

#[test]
fn planning_a_dataset_makes_onboard_and_eval_jobs_with_dependencies() {
    let ds = small_dataset();
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let db_path = tmp.path().join("db/q.db");
    let args = [
        "--dataset",
        ds.to_str().unwrap(),
        "--task",
        "bop19",
        "--db",
        db_path.to_str().unwrap(),
    ];
    plan(&run, &args);
    plan(&run, &args);
    let s = status(&run);
    assert_eq!(s["total"], 7, "5 objects + 2 scenes, planned once: {s}");
    assert_eq!(s["by_kind"]["onboard"]["pending"], 5);
    assert_eq!(s["by_kind"]["eval"]["pending"], 2);
    let (rt, db) = open_db(&run);
    // Onboarding first; an eval job waits until its objects are onboarded.
    let mut keys = Vec::new();
    let w = db_worker(&rt, &db);
    while let x0_coordinator::db::LeaseOutcome::Job(j) = rt.block_on(db.lease(&w)).unwrap() {
        keys.push(j.kind.clone());
    }
    assert_eq!(keys, vec!["onboard"; 5]);
    rt.block_on(db.close());
}

#[test]
fn scaling_benchmark_runs_and_reports() {
    let o = run_x0(&[
        "bench",
        "scaling",
        "--workers",
        "1,2",
        "--jobs",
        "8",
        "--job-ms",
        "100",
        "--simulate",
        "8",
        "--simulate-job-ms",
        "50",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let runs = v["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 2);
    for r in runs {
        let span = r["makespan_s"].as_f64().unwrap();
        // 8 jobs that wait 100 ms each: never faster than the ideal, and the queue's overhead
        // small beside the work (0.95 of the ideal at 1 and 2 workers when this was written).
        let ideal = r["ideal_s"].as_f64().unwrap();
        assert!(span >= ideal - 0.01, "{r}");
        let vs_ideal = r["efficiency_vs_ideal"].as_f64().unwrap();
        assert!(vs_ideal >= 0.6, "queue overhead dominates: {r}");
    }
    // The jobs wait rather than compute, so two workers halve the makespan whatever the load
    // of the machine: a speedup of 1.98 when this was written, asserted at 1.5.
    let speedup = runs[1]["speedup"].as_f64().unwrap();
    assert!(
        speedup >= 1.5,
        "2 workers gave a speedup of {speedup}: {}",
        runs[1]
    );
    assert_eq!(v["simulated"][0]["jobs"], 24);
}

/// A new run at the path of a deleted one must not inherit that run's queue.
#[test]
fn a_new_run_at_an_old_path_starts_with_its_own_queue() {
    let dir = tempfile::tempdir().unwrap();
    let run = plan_compute(dir.path(), 5, 1);
    std::fs::remove_dir_all(&run).unwrap();
    // A coordinator killed mid-run leaves its write-ahead log and shared-memory index beside
    // the database: they go aside with it (a new queue must never replay the old log).
    let db = dir.path().join("db/q.db");
    std::fs::write(db.with_extension("db-wal"), b"the old run's log").unwrap();
    std::fs::write(db.with_extension("db-shm"), b"the old run's index").unwrap();
    let run = plan_compute(dir.path(), 2, 1);
    let s = status(&run);
    let total: i64 = ["pending", "leased", "done", "failed", "cancelled"]
        .iter()
        .map(|st| count(&s, st))
        .sum();
    assert_eq!(total, 2, "the old run's jobs leaked into the new one: {s}");
    let aside: Vec<_> = std::fs::read_dir(dir.path().join("db"))
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".stale-"))
        .collect();
    let names: Vec<String> = aside
        .iter()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        aside.len(),
        3,
        "the old queue, its log and index are kept aside: {names:?}"
    );
    assert!(names.iter().any(|n| n.ends_with("-wal")), "{names:?}");
}

/// `x0 bench queue`: every no-op job runs exactly once through the real HTTP cycle (the bench
/// checks the queue's done count itself and fails otherwise), and the report has its numbers;
/// zero workers or jobs is a usage error, not a run that never ends or divides by zero.
#[test]
fn queue_benchmark_runs_every_job_and_reports() {
    let o = run_x0(&[
        "bench",
        "queue",
        "--workers",
        "4",
        "--jobs",
        "200",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["jobs"], 200);
    assert_eq!(v["workers"], 4);
    assert_eq!(v["requests_per_job"], 3);
    let p50 = v["lease_p50_ms"].as_f64().unwrap();
    let p99 = v["lease_p99_ms"].as_f64().unwrap();
    assert!(p50 > 0.0 && p50 <= p99, "{v}");
    let (secs, rate) = (
        v["seconds"].as_f64().unwrap(),
        v["jobs_per_s"].as_f64().unwrap(),
    );
    assert!((rate * secs - 200.0).abs() < 1e-6, "{v}");
    for bad in [["--workers", "0"], ["--jobs", "0"]] {
        let o = run_x0(&["bench", "queue", bad[0], bad[1]]);
        assert_eq!(o.status.code(), Some(2), "{bad:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(bad[0]), "{bad:?}: {}", stderr(&o));
    }
}

#[test]
fn a_pending_long_poll_does_not_hold_up_the_coordinators_shutdown() {
    // One job, leased by a first worker; a second worker's lease then waits (up to 60 s) for
    // work. SIGTERM must end that wait at once: before, the exit took 59 s, longer than a
    // Kubernetes grace period, and the final snapshot was lost.
    let tmp = tempfile::tempdir().unwrap();
    let run = plan_compute(tmp.path(), 1, 100);
    let coord = start_coordinator(&run, &[]);
    let rd = RunDir::new(&run);
    let url = rd.read_rendezvous().unwrap().url;
    let token = rd.read_token().unwrap();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async move {
        let http = x0_tls::http_client("http://", None, None).unwrap();
        let post = |path: &str, body: serde_json::Value| {
            http.post(format!("{url}/v1/{path}"))
                .bearer_auth(&token)
                .json(&body)
                .send()
        };
        let json = |r: reqwest::Response| async move { r.json::<serde_json::Value>().await.unwrap() };
        let register = serde_json::json!({"host": "t", "pid": 1, "device": null, "scheduler": {}});
        let w1 = json(post("register", register.clone()).await.unwrap()).await;
        let lease = |w: &serde_json::Value, wait: u64| {
            serde_json::json!({"worker_id": w["worker_id"], "wait_ms": wait})
        };
        let r = json(post("lease", lease(&w1, 0)).await.unwrap()).await;
        assert!(r["job"].is_object(), "{r}");
        let w2 = json(post("register", register).await.unwrap()).await;
        let waiting = tokio::spawn(post("lease", lease(&w2, 60_000)));
        // Let the long-poll start waiting, then stop the coordinator.
        tokio::time::sleep(Duration::from_millis(500)).await;
        let t0 = Instant::now();
        signal(&coord, "TERM");
        let mut coord = coord;
        let status = tokio::task::spawn_blocking(move || coord.wait().unwrap())
            .await
            .unwrap();
        let took = t0.elapsed();
        assert!(status.success(), "{status:?}");
        assert!(took < Duration::from_secs(10), "shutdown took {took:?}");
        let answer = waiting.await.unwrap().unwrap();
        assert_eq!(answer.status(), 200);
        let body = json(answer).await;
        assert!(body["job"].is_null(), "{body}");
    });
    // The final snapshot was written.
    assert!(std::fs::read_dir(rd.snapshots_dir()).unwrap().count() >= 1);
}

#[test]
fn a_coordinator_restored_from_an_older_snapshot_fences_off_every_earlier_token() {
    // Job 1 is done and in the snapshot the graceful stop writes; job 2 is leased by worker
    // w1 after it. The coordinator is then killed (no final snapshot) and its database lost:
    // the restart restores the older snapshot. Before, its counters went back: job 2 was
    // leased again as the same (job, attempt) -- the same attempt folder -- to a worker given
    // w1's very id, and w1's heartbeat was accepted (204).
    let tmp = tempfile::tempdir().unwrap();
    let run = plan_compute(tmp.path(), 2, 100);
    let db_path = RunDir::new(&run).read_config().unwrap().db_path;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let http = x0_tls::http_client("http://", None, None).unwrap();
    let call = |path: &str, body: serde_json::Value| {
        let rd = RunDir::new(&run);
        let (url, token) = (rd.read_rendezvous().unwrap().url, rd.read_token().unwrap());
        rt.block_on(async {
            let r = http
                .post(format!("{url}/v1/{path}"))
                .bearer_auth(token)
                .json(&body)
                .send()
                .await
                .unwrap();
            let code = r.status().as_u16();
            (
                code,
                r.json::<serde_json::Value>().await.unwrap_or_default(),
            )
        })
    };
    // The same host and pid for every registration: ids may differ only by what the
    // coordinator puts in them.
    let register = || {
        call(
            "register",
            serde_json::json!({"host": "t", "pid": 1, "device": null, "scheduler": {}}),
        )
        .1["worker_id"]
            .clone()
    };
    let lease = |w: &serde_json::Value| {
        let (code, r) = call("lease", serde_json::json!({"worker_id": w, "wait_ms": 0}));
        assert_eq!(code, 200, "{r}");
        r["job"].clone()
    };
    let token = |w: &serde_json::Value, j: &serde_json::Value| serde_json::json!({"worker_id": w, "job_id": j["job_id"], "attempt": j["attempt"], "lease_secret": j["lease_secret"]});
    let complete = |w: &serde_json::Value, j: &serde_json::Value| {
        let mut t = token(w, j);
        t["artifacts"] = serde_json::json!([]);
        t["stage_ms"] = serde_json::json!({});
        call("complete", t).0
    };

    let mut coord = start_coordinator(&run, &[]);
    let w0 = register();
    let j1 = lease(&w0);
    assert_eq!(complete(&w0, &j1), 204);
    signal(&coord, "TERM");
    assert!(coord.wait().unwrap().success());

    let mut coord = start_coordinator(&run, &[]);
    let w1 = register();
    let j2 = lease(&w1);
    assert_ne!(j2["job_id"], j1["job_id"]);
    signal(&coord, "KILL");
    let _ = coord.wait();
    for ext in ["", "-wal", "-shm"] {
        let _ = std::fs::remove_file(format!("{}{ext}", db_path.display()));
    }

    let mut coord = start_coordinator(&run, &[]);
    let w2 = register();
    assert_ne!(w2, w1, "a worker id issued again");
    let again = lease(&w2);
    assert_eq!(again["job_id"], j2["job_id"]);
    assert_ne!(
        again["attempt"], j2["attempt"],
        "the same token issued twice"
    );
    assert_ne!(
        again["out_dir"], j2["out_dir"],
        "two workers in one attempt folder"
    );
    // Every call with the pre-restore token: 409.
    assert_eq!(call("heartbeat", token(&w1, &j2)).0, 409);
    assert_eq!(complete(&w1, &j2), 409);
    // The re-leased job completes once; what the snapshot had done stays done.
    assert_eq!(complete(&w2, &again), 204);
    assert_eq!(complete(&w2, &again), 409);
    let s = status(&run);
    assert_eq!(count(&s, "done"), 2, "{s}");
    signal(&coord, "TERM");
    assert!(coord.wait().unwrap().success());
}

#[test]
fn idle_and_half_sent_connections_are_closed_and_workers_are_still_served() {
    // 300 sockets that never send a request, and one that sends half a header: before, they
    // stayed open (70 s and more) with no limit. Now each is closed after the header timeout,
    // and meanwhile the coordinator serves a worker; over the connection cap, a new socket is
    // closed at once.
    use std::io::{Read, Write};
    let tmp = tempfile::tempdir().unwrap();
    let run = plan_compute(tmp.path(), 1, 100);
    let mut coord = start_coordinator(
        &run,
        &["--header-timeout-s", "2", "--max-connections", "310"],
    );
    let rd = RunDir::new(&run);
    let url = rd.read_rendezvous().unwrap().url;
    let addr = url.trim_start_matches("http://").to_string();
    let mut idle: Vec<std::net::TcpStream> = (0..300)
        .map(|_| std::net::TcpStream::connect(&addr).unwrap())
        .collect();
    let mut half = std::net::TcpStream::connect(&addr).unwrap();
    half.write_all(b"POST /v1/lease HTTP/1.1\r\nHost: x\r\n")
        .unwrap();
    idle.push(half);
    // Served meanwhile: the status needs a request of its own.
    assert_eq!(count(&status(&run), "pending"), 1);
    // Over the cap: closed at once (the accepted connections above hold their slots).
    let extra: Vec<std::net::TcpStream> = (0..20)
        .map(|_| std::net::TcpStream::connect(&addr).unwrap())
        .collect();
    let closed_now = extra
        .into_iter()
        .filter(|s| {
            s.set_read_timeout(Some(Duration::from_millis(500)))
                .unwrap();
            let mut b = [0u8; 1];
            match (&*s).read(&mut b) {
                Ok(0) => true,
                Err(e) => e.kind() == std::io::ErrorKind::ConnectionReset,
                Ok(_) => false,
            }
        })
        .count();
    assert!(closed_now >= 10, "{closed_now} of 20 closed over the cap");
    // After the header timeout, every idle socket has been closed by the coordinator.
    std::thread::sleep(Duration::from_secs(3));
    for s in &mut idle {
        s.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let mut b = [0u8; 64];
        match s.read(&mut b) {
            Ok(0) => {}
            // A 408 before the close is fine too.
            Ok(_) => assert_eq!(s.read(&mut b).unwrap_or(0), 0),
            Err(e) => assert!(
                e.kind() == std::io::ErrorKind::ConnectionReset,
                "an idle socket still open: {e}"
            ),
        }
    }
    assert_eq!(count(&status(&run), "pending"), 1);
    signal(&coord, "TERM");
    assert!(coord.wait().unwrap().success());
}

#[test]
fn a_job_that_becomes_available_wakes_one_long_poll_not_all() {
    // Eight workers long-poll an empty queue; the one job comes back (a release). Before, every
    // waiter woke and queried the database (8 queries for 1 job); now one waiter wakes, takes
    // the job and passes the wake-up on to one more, which finds nothing.
    let tmp = tempfile::tempdir().unwrap();
    let run = plan_compute(tmp.path(), 1, 100);
    let coord = start_coordinator(&run, &[]);
    let rd = RunDir::new(&run);
    let (url, token) = (rd.read_rendezvous().unwrap().url, rd.read_token().unwrap());
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let http = x0_tls::http_client(&url, None, None).unwrap();
        let post = |path: &str, body: serde_json::Value| {
            let req = http.post(format!("{url}/v1/{path}")).bearer_auth(&token).json(&body);
            async move {
                let r = req.send().await.unwrap();
                r.json::<serde_json::Value>().await.unwrap_or_default()
            }
        };
        let queries = || {
            let req = http.get(format!("{url}/metrics")).bearer_auth(&token);
            async move {
                let text = req.send().await.unwrap().text().await.unwrap();
                text.lines()
                    .find_map(|l| l.strip_prefix("x0_lease_queries_total "))
                    .map(|n| n.parse::<u64>().unwrap())
                    .expect("x0_lease_queries_total")
            }
        };
        let reg = serde_json::json!({"host": "t", "pid": 1, "device": null, "scheduler": {}});
        let w0 = post("register", reg.clone()).await["worker_id"].clone();
        let job = post("lease", serde_json::json!({"worker_id": w0, "wait_ms": 0})).await["job"].clone();
        assert!(job.is_object(), "{job}");
        let mut waiters = tokio::task::JoinSet::new();
        for _ in 0..8 {
            let w = post("register", reg.clone()).await["worker_id"].clone();
            let lease = post("lease", serde_json::json!({"worker_id": w, "wait_ms": 8000}));
            waiters.spawn(lease);
        }
        let t0 = Instant::now();
        while queries().await < 9 {
            assert!(t0.elapsed() < Duration::from_secs(10), "the waiters never asked");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        // Settled: every waiter is waiting (the first lease's wake-up, with no one to take it,
        // may have given one waiter a second look).
        tokio::time::sleep(Duration::from_millis(300)).await;
        let before = queries().await;
        let release = serde_json::json!({"worker_id": w0, "job_id": job["job_id"], "attempt": job["attempt"], "lease_secret": job["lease_secret"]});
        post("release", release).await;
        let first = waiters.join_next().await.unwrap().unwrap();
        assert_eq!(first["job"]["job_id"], job["job_id"], "{first}");
        tokio::time::sleep(Duration::from_millis(300)).await;
        let woken = queries().await - before;
        assert!((1..=2).contains(&woken), "{woken} waiters queried for one job");
        waiters.abort_all();
    });
    stop_coordinator(coord);
}

#[test]
fn a_worker_that_starts_after_the_coordinator_finished_exits_0_at_once() {
    // A Slurm array task that starts once the queue is done: before, it found the old
    // rendezvous, waited --connect-timeout (120 s) for a coordinator that had exited, and
    // failed with 4. Now a coordinator that stops with nothing pending or leased marks the
    // rendezvous finished.
    let tmp = tempfile::tempdir().unwrap();
    let run = plan_compute(tmp.path(), 2, 20);
    let coord = start_coordinator(&run, &[]);
    let w = run_x0(&["worker", "--run", run.to_str().unwrap()]);
    assert_eq!(w.status.code(), Some(0), "{}", stderr(&w));
    stop_coordinator(coord);
    assert!(RunDir::new(&run).read_rendezvous().unwrap().finished);
    let t0 = Instant::now();
    let w = run_x0(&["worker", "--run", run.to_str().unwrap()]);
    assert_eq!(w.status.code(), Some(0), "{}", stderr(&w));
    assert!(t0.elapsed() < Duration::from_secs(10), "{:?}", t0.elapsed());
    assert!(stderr(&w).contains("finished"), "{}", stderr(&w));
    // Stopped with work left: not finished, and a worker keeps looking for it.
    plan(&run, &["--compute", "3", "--compute-ms", "20"]);
    let coord = start_coordinator(&run, &[]);
    stop_coordinator(coord);
    assert!(!RunDir::new(&run).read_rendezvous().unwrap().finished);
    let w = run_x0(&[
        "worker",
        "--run",
        run.to_str().unwrap(),
        "--connect-timeout",
        "1",
    ]);
    assert_eq!(w.status.code(), Some(4), "{}", stderr(&w));
}

#[test]
fn plan_takes_detections_and_eval_settings_and_replans_only_when_asked() {
    let ds = small_dataset();
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let db_path = tmp.path().join("db/q.db");
    let base = [
        "--dataset",
        ds.to_str().unwrap(),
        "--db",
        db_path.to_str().unwrap(),
    ];
    plan(&run, &base);
    // A detections file outside the dataset, named as the official ones are.
    let src = std::fs::read_dir(ds.join("default_detections"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let dets = tmp.path().join("cnos-fastsam_small11-test_0a1b2c3d.json");
    std::fs::copy(&src, &dets).unwrap();
    let cfg = tmp.path().join("eval.json");
    std::fs::write(&cfg, r#"{"eps_c": 0.5}"#).unwrap();
    let mut args = base.to_vec();
    args.extend([
        "--detections",
        dets.to_str().unwrap(),
        "--route",
        "never",
        "--eval-config",
        cfg.to_str().unwrap(),
    ]);
    let mut full = vec!["plan", "--run", run.to_str().unwrap()];
    full.extend_from_slice(&args);
    // Other parameters without --replan: said loudly, nothing changed.
    let o = run_x0(&full);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("--replan") && stderr(&o).contains("eval 000001"),
        "{}",
        stderr(&o)
    );
    let params = |kind: &str, key: &str| {
        let (rt, db) = open_db(&run);
        let p = rt.block_on(db.params(kind, key)).unwrap();
        rt.block_on(db.close());
        p
    };
    assert!(params("eval", "000001").get("detections").is_none());
    // --replan: the eval jobs take the new parameters; the onboarding is unchanged.
    full.push("--replan");
    let o = run_x0(&full);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("re-planned 2 jobs"), "{}", stdout(&o));
    let p = params("eval", "000001");
    assert_eq!(
        p["detections"],
        dets.canonicalize().unwrap().to_str().unwrap()
    );
    assert_eq!(p["config"]["route"], "never");
    assert_eq!(p["config"]["eps_c"], 0.5);
    // Planning the same again changes nothing and says nothing.
    let o = run_x0(&full);
    assert!(!stderr(&o).contains("warning"), "{}", stderr(&o));
    assert!(!stdout(&o).contains("re-planned"), "{}", stdout(&o));
    // Bad settings: exit 2, the file named.
    let missing = tmp.path().join("nope.json");
    let o = run_x0(&[
        "plan",
        "--run",
        run.to_str().unwrap(),
        "--dataset",
        ds.to_str().unwrap(),
        "--detections",
        missing.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("nope.json"), "{}", stderr(&o));
    std::fs::write(&cfg, r#"{"eps": 0.5}"#).unwrap();
    let o = run_x0(&[
        "plan",
        "--run",
        run.to_str().unwrap(),
        "--dataset",
        ds.to_str().unwrap(),
        "--eval-config",
        cfg.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("eval.json") && stderr(&o).contains("eps"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn metrics_show_durations_failures_and_liveness_to_a_scrape_token() {
    let tmp = tempfile::tempdir().unwrap();
    // One job fails on its only attempt.
    let fail_once = ["--compute-fail", "1", "--max-attempts", "1"];
    let run = plan_compute_with(tmp.path(), 4, 20, &fail_once);
    let scrape = tmp.path().join("scrape-token");
    std::fs::write(&scrape, "a-read-only-scrape-token\n").unwrap();
    let coord = start_coordinator(&run, &["--metrics-token-file", scrape.to_str().unwrap()]);
    let w = run_x0(&["worker", "--run", run.to_str().unwrap()]);
    assert_eq!(w.status.code(), Some(0), "{}", stderr(&w));
    let url = RunDir::new(&run).read_rendezvous().unwrap().url;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let (metrics, status) = rt.block_on(async {
        let http = x0_tls::http_client(&url, None, None).unwrap();
        let get = |path: &str| {
            http.get(format!("{url}{path}"))
                .bearer_auth("a-read-only-scrape-token")
                .send()
        };
        let m = get("/metrics").await.unwrap();
        assert_eq!(m.status(), 200);
        (
            m.text().await.unwrap(),
            get("/v1/status").await.unwrap().status(),
        )
    });
    // The scrape token reads the metrics and nothing else.
    assert_eq!(status, 401);
    for line in [
        "x0_job_duration_seconds_count{kind=\"compute\"} 3",
        "x0_job_duration_seconds_bucket{kind=\"compute\",le=\"+Inf\"} 3",
        "x0_failures_total{class=\"internal\"} 1",
        "x0_failures_total{class=\"bad_input\"} 0",
        "x0_workers_alive 1",
    ] {
        assert!(
            metrics.lines().any(|l| l == line),
            "no {line:?} in:\n{metrics}"
        );
    }
    assert!(
        metrics.contains("x0_worker_last_seen_seconds{worker=\"w0001-"),
        "{metrics}"
    );
    stop_coordinator(coord);
}

#[test]
fn status_watch_shows_the_running_jobs_until_the_queue_is_done() {
    let tmp = tempfile::tempdir().unwrap();
    let run = plan_compute(tmp.path(), 4, 400);
    // Heartbeats every 100 ms (a quarter of the lease), so each job reports its progress.
    let coord = start_coordinator(&run, &["--lease-ttl-ms", "400"]);
    let mut worker = spawn(
        &["worker", "--run", run.to_str().unwrap()],
        &tmp.path().join("w.log"),
    );
    let o = run_x0(&["status", run.to_str().unwrap(), "--watch", "0.2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(out.matches(" jobs\n").count() >= 2, "printed once:\n{out}");
    assert!(out.contains("  running c00000"), "{out}");
    // With the progress its heartbeats carried: "…: compute ms 180/400, 0 s left".
    assert!(out.contains(": compute ms "), "no progress shown:\n{out}");
    assert!(out.contains("/400, "), "no progress shown:\n{out}");
    let last = out.rsplit(": 4 jobs").next().unwrap();
    assert!(last.contains("  done       4"), "{last}");
    assert_eq!(wait_exit(&mut worker, Duration::from_secs(30)), 0);
    stop_coordinator(coord);
}

#[test]
fn logs_follow_prints_what_a_running_attempt_writes_until_it_ends() {
    let tmp = tempfile::tempdir().unwrap();
    // One job fails on its only attempt.
    let fail_once = ["--compute-fail", "1", "--max-attempts", "1"];
    let run = plan_compute_with(tmp.path(), 1, 1500, &fail_once);
    let coord = start_coordinator(&run, &[]);
    let mut worker = spawn(
        &["worker", "--run", run.to_str().unwrap()],
        &tmp.path().join("w.log"),
    );
    wait_for("the lease", Duration::from_secs(20), || {
        count(&status(&run), "leased") == 1
    });
    let log = run.join("logs/compute/c000001/attempt-1.log");
    wait_for("the attempt's log", Duration::from_secs(20), || {
        log.is_file()
    });
    let o = run_x0(&[
        "logs",
        run.to_str().unwrap(),
        "--job",
        "c000001",
        "--follow",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // The line written at the end of the attempt, after `logs` started.
    assert!(stdout(&o).contains("burning 1500 ms"), "{}", stdout(&o));
    assert!(stdout(&o).contains("failing on purpose"), "{}", stdout(&o));
    assert_eq!(wait_exit(&mut worker, Duration::from_secs(30)), 0);
    stop_coordinator(coord);
}
