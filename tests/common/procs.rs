//! Real processes of the job system: spawn `x0` with a log, wait for a condition or an exit,
//! send a signal, plan a run of compute jobs, start a coordinator.

use super::{run, stderr, stdout, x0};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub fn spawn(args: &[&str], log: &Path) -> Child {
    let f = std::fs::File::create(log).unwrap();
    x0().args(args)
        .stdout(f.try_clone().unwrap())
        .stderr(f)
        .stdin(Stdio::null())
        .spawn()
        .expect("spawn x0")
}

pub fn wait_for(what: &str, timeout: Duration, mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(t.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

pub fn wait_exit(c: &mut Child, timeout: Duration) -> i32 {
    let t = Instant::now();
    loop {
        if let Some(s) = c.try_wait().unwrap() {
            return s.code().unwrap_or(-1);
        }
        if t.elapsed() > timeout {
            let _ = c.kill();
            panic!("process did not exit within {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

pub fn signal(c: &Child, sig: &str) {
    assert!(
        Command::new("kill")
            .args([&format!("-{sig}"), &c.id().to_string()])
            .status()
            .unwrap()
            .success()
    );
}

pub fn plan(run: &Path, extra: &[&str]) {
    let mut args = vec!["plan", "--run", run.to_str().unwrap()];
    args.extend_from_slice(extra);
    let o = run_x0(&args);
    assert!(o.status.success(), "plan: {}", stderr(&o));
}

/// A run of `n` compute jobs of `ms` each in `dir/run`, its queue in `dir/db`.
pub fn plan_compute(dir: &Path, n: usize, ms: u64) -> PathBuf {
    plan_compute_with(dir, n, ms, &[])
}

/// [`plan_compute`] with more `x0 plan` options (e.g. `--compute-fail 1`).
pub fn plan_compute_with(dir: &Path, n: usize, ms: u64, extra: &[&str]) -> PathBuf {
    let run = dir.join("run");
    let db = dir.join("db/q.db");
    let (n, ms) = (n.to_string(), ms.to_string());
    let mut args = vec![
        "--compute",
        &n,
        "--compute-ms",
        &ms,
        "--db",
        db.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    plan(&run, &args);
    run
}

pub fn run_x0(args: &[&str]) -> std::process::Output {
    run(args)
}

/// `x0 status RUN --json`.
pub fn status(run: &Path) -> serde_json::Value {
    let o = run_x0(&["status", run.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "status: {}", stderr(&o));
    serde_json::from_str(&stdout(&o)).unwrap()
}

pub fn count(s: &serde_json::Value, state: &str) -> i64 {
    s["counts"][state].as_i64().unwrap()
}

pub fn start_coordinator(run: &Path, extra: &[&str]) -> Child {
    let _ = std::fs::remove_file(run.join("coordinator.json"));
    let mut args = vec!["coordinator", "--run", run.to_str().unwrap()];
    args.extend_from_slice(extra);
    let c = spawn(&args, &run.join("coordinator.log"));
    wait_for("coordinator.json", Duration::from_secs(20), || {
        run.join("coordinator.json").is_file()
    });
    c
}

/// `x0 worker --run RUN --coordinator URL --token-file RUN/token EXTRA...`.
pub fn worker_at(run: &Path, url: &str, extra: &[&str]) -> std::process::Output {
    let token = run.join("token");
    let mut args = vec![
        "worker",
        "--run",
        run.to_str().unwrap(),
        "--coordinator",
        url,
        "--token-file",
        token.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    run_x0(&args)
}

/// SIGTERM to a coordinator; it exits 0 within 20 s (final snapshot written).
pub fn stop_coordinator(mut coord: Child) {
    signal(&coord, "TERM");
    assert_eq!(wait_exit(&mut coord, Duration::from_secs(20)), 0);
}
