//! The Slurm launcher on a real single-node Slurm (slurm-wlm + munge, fake GPUs): a run of a
//! small synthetic dataset (onboarding + eval jobs) with two GPU workers does every job exactly
//! once and merges into a results CSV that validates, and a run requeued mid-way through USR1 (the
//! pre-time-limit signal) resumes and finishes with nothing lost or duplicated; drained mid-fit,
//! its onboard jobs resume from their checkpoints and end with the uninterrupted run's models.

mod common;

use common::*;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

struct LocalSlurm {
    dir: PathBuf,
    conf: String,
}

impl LocalSlurm {
    fn start() -> Option<LocalSlurm> {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("slurm/local");
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("slurm-local");
        let is_root = Command::new("id")
            .arg("-u")
            .output()
            .map(|o| String::from_utf8_lossy(&o.stdout).trim() == "0")
            .unwrap_or(false);
        if !is_root {
            common::missing_dependency(
                "root (to start slurmctld and slurmd)",
                "run the Slurm tests as root",
            );
            return None;
        }
        let _ = Command::new("bash")
            .arg(root.join("stop-slurm-local.sh"))
            .arg("--purge")
            .env("SLURM_LOCAL_DIR", &dir)
            .status();
        let o = Command::new("bash")
            .arg(root.join("start-slurm-local.sh"))
            .env("SLURM_LOCAL_DIR", &dir)
            .env("SLURM_LOCAL_GPUS", "2")
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "starting the local Slurm failed:\n{}",
            String::from_utf8_lossy(&o.stderr)
        );
        Some(LocalSlurm {
            conf: dir.join("slurm.conf").display().to_string(),
            dir,
        })
    }

    fn cmd(&self, prog: &str) -> Command {
        let mut c = Command::new(prog);
        c.env("SLURM_CONF", &self.conf);
        c
    }

    fn state(&self, id: &str) -> String {
        let o = self
            .cmd("scontrol")
            .args(["show", "job", id])
            .output()
            .unwrap();
        let s = String::from_utf8_lossy(&o.stdout);
        s.split_whitespace()
            .find_map(|w| w.strip_prefix("JobState="))
            .unwrap_or("UNKNOWN")
            .to_string()
    }

    fn wait_state(&self, id: &str, want: &[&str], timeout: Duration) -> String {
        let t = Instant::now();
        loop {
            let s = self.state(id);
            if want.contains(&s.as_str()) {
                return s;
            }
            assert!(
                t.elapsed() < timeout,
                "job {id} stayed {s}, expected one of {want:?}"
            );
            std::thread::sleep(Duration::from_millis(250));
        }
    }
}

impl Drop for LocalSlurm {
    fn drop(&mut self) {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("slurm/local");
        let _ = Command::new("bash")
            .arg(root.join("stop-slurm-local.sh"))
            .env("SLURM_LOCAL_DIR", &self.dir)
            .status();
    }
}

/// `x0 slurm submit RUN --gpus 2 EXTRA`; `grace` is the workers' X0_GRACE (sbatch exports the
/// environment). Returns the last job id it printed.
fn submit(slurm: &LocalSlurm, run: &Path, grace: &str) -> String {
    submit_with(slurm, run, grace, &[])
}

fn submit_with(slurm: &LocalSlurm, run: &Path, grace: &str, extra: &[&str]) -> String {
    let o = x0()
        .env("SLURM_CONF", &slurm.conf)
        .env("X0_GRACE", grace)
        .args([
            "slurm",
            "submit",
            run.to_str().unwrap(),
            // The GRES GPUs are fake: the workers compute on the CPU reference backend.
            "--backend",
            "cpu",
            "--cpus-per-task",
            "1",
            "--gpus",
            "2",
            "--time",
            "00:10:00",
        ])
        .args(extra)
        .output()
        .unwrap();
    assert!(o.status.success(), "x0 slurm submit: {}", stderr(&o));
    stdout(&o).split_whitespace().last().unwrap().to_string()
}

/// From the final snapshot: all `n` jobs done, each with exactly one accepted completion.
fn check_exactly_once(run: &Path, n: usize) -> Vec<Option<String>> {
    let snap = x0_protocol::rundir::RunDir::new(run)
        .newest_snapshot()
        .expect("a snapshot");
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let db = rt
        .block_on(x0_coordinator::db::Db::open(
            &snap,
            false,
            Default::default(),
        ))
        .unwrap();
    let st = rt.block_on(db.status()).unwrap();
    assert_eq!(st.counts["done"] as usize, n, "{:?}", st.counts);
    let attempts = rt.block_on(db.attempts()).unwrap();
    let mut done = std::collections::BTreeMap::<String, usize>::new();
    for (k, _, o) in &attempts {
        if o.as_deref() == Some("done") {
            *done.entry(k.clone()).or_default() += 1;
        }
    }
    assert_eq!(done.len(), n);
    assert!(done.values().all(|&c| c == 1), "a job completed twice");
    let arts = rt.block_on(db.artifacts()).unwrap();
    for k in done.keys() {
        assert!(
            arts.iter().any(|a| &a.0 == k),
            "job {k} recorded no artifact"
        );
    }
    attempts.into_iter().map(|a| a.2).collect()
}

fn slurm_out(run: &Path) -> String {
    std::fs::read_dir(run.join("slurm"))
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".out"))
        .map(|e| read(&e.path()))
        .collect()
}

fn done_count(run: &Path) -> i64 {
    let o = run_status(run);
    o["counts"]["done"].as_i64().unwrap_or(0)
}

fn run_status(run: &Path) -> serde_json::Value {
    let o = common::run(&["status", run.to_str().unwrap(), "--json"]);
    serde_json::from_str(&stdout(&o)).unwrap_or(serde_json::Value::Null)
}

/// Iterations of each object's fit in the dataset runs: enough that a drain lands mid-fit.
const FIT_ITERATIONS: &str = "240";

/// Plan `ds`'s onboarding and evaluation into `run` with the tests' small fits.
fn plan_dataset(run: &Path, ds: &Path, db: &Path) {
    let o = common::run(&[
        "plan",
        "--run",
        run.to_str().unwrap(),
        "--dataset",
        ds.to_str().unwrap(),
        "--onboard-iterations",
        FIT_ITERATIONS,
        "--onboard-downscale",
        "2",
        "--db",
        db.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
}

/// USR1 to `id`'s batch step (as Slurm sends it before the time limit), then start the
/// requeued job again at once.
fn usr1_and_restart(slurm: &LocalSlurm, id: &str) {
    let signal = ["--signal=USR1", "--batch", id];
    assert!(
        slurm
            .cmd("scancel")
            .args(signal)
            .status()
            .unwrap()
            .success()
    );
    start_requeued_now(slurm, id);
}

/// Requeued jobs wait ~120 s to be eligible; start `id` now, once the old instance's
/// credential is gone (starting at once gets "Job credential revoked").
fn start_requeued_now(slurm: &LocalSlurm, id: &str) {
    slurm.wait_state(id, &["PENDING"], Duration::from_secs(60));
    std::thread::sleep(Duration::from_secs(3));
    assert!(
        slurm
            .cmd("scontrol")
            .args(["update", &format!("JobId={id}"), "StartTime=now"])
            .status()
            .unwrap()
            .success()
    );
}

/// The run of `ds` again, drained by USR1 while a fit is a quarter done: the drained onboard
/// jobs leave their fit's state behind, their next attempts resume past iteration 0, and the
/// run ends with the models and poses of `reference` (the same plan, never drained), bit for
/// bit (the CPU reference computes the same numbers in the same order).
fn drained_fits_resume_from_their_checkpoints(
    slurm: &LocalSlurm,
    ds: &Path,
    reference: &Path,
    tmp: &Path,
) {
    let run = tmp.join("run4");
    plan_dataset(&run, ds, &tmp.join("plan4.db"));
    let id = submit(slurm, &run, "0.05");
    let t = Instant::now();
    let quarter_fit = |st: &serde_json::Value| {
        st["workers"].as_array().into_iter().flatten().any(|w| {
            let p = &w["progress"];
            p["stage"] == "fit"
                && p["done"].as_u64().unwrap_or(0) * 4 >= p["total"].as_u64().unwrap_or(u64::MAX)
        })
    };
    while !quarter_fit(&run_status(&run)) {
        assert!(
            t.elapsed() < Duration::from_secs(240) && done_count(&run) == 0,
            "no fit was seen a quarter done: {}",
            slurm_out(&run)
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    usr1_and_restart(slurm, &id);
    let st = slurm.wait_state(
        &id,
        &["COMPLETED", "FAILED", "CANCELLED", "TIMEOUT"],
        Duration::from_secs(300),
    );
    assert_eq!(st, "COMPLETED", "{}", slurm_out(&run));
    let outcomes = check_exactly_once(&run, 4);
    assert!(
        outcomes.iter().any(|o| o.as_deref() == Some("released")),
        "{outcomes:?}"
    );
    let mut resumed = Vec::new();
    for obj in ["obj_000001", "obj_000002"] {
        let dir = |r: &Path| r.join("onboarding").join(obj);
        let train: serde_json::Value =
            serde_json::from_str(&read(&dir(&run).join("train.json"))).unwrap();
        resumed.extend(train["resumed_from"].as_u64());
        assert!(
            std::fs::read(dir(&run).join("gaussians.ply")).unwrap()
                == std::fs::read(dir(reference).join("gaussians.ply")).unwrap(),
            "{obj}: the resumed fit's model differs from the uninterrupted one's"
        );
    }
    assert!(
        resumed.iter().any(|&i| i > 0),
        "no fit resumed past iteration 0: {}",
        slurm_out(&run)
    );
    let logs = std::fs::read_dir(run.join("logs/onboard/obj_000001"))
        .into_iter()
        .chain(std::fs::read_dir(run.join("logs/onboard/obj_000002")))
        .flatten()
        .flatten()
        .map(|e| read(&e.path()))
        .collect::<String>();
    assert!(logs.contains("resuming the fit at iteration"), "{logs}");
    // Done jobs leave no checkpoints behind.
    let left = std::fs::read_dir(run.join("checkpoints/onboarding")).map(|d| d.count());
    assert!(!matches!(left, Ok(n) if n > 0), "{left:?}");
    // The poses too: the merged results of both runs, times aside.
    let rows = |r: &Path| -> Vec<String> {
        let o = common::run(&["merge", r.to_str().unwrap()]);
        assert!(o.status.success(), "x0 merge: {}", stderr(&o));
        read(&r.join("results/x0_slurm2-test.csv"))
            .lines()
            .map(|l| l.rsplit_once(',').unwrap().0.to_string())
            .collect()
    };
    assert_eq!(rows(&run), rows(reference));
}

#[test]
fn slurm_run_and_requeue() {
    let Some(slurm) = LocalSlurm::start() else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();

    // 1. A synthetic dataset's run, two GPU workers in one allocation: every job exactly once,
    // and the merged results validate.
    let ds = run_dataset("slurm2", "29");
    let run = tmp.path().join("run1");
    plan_dataset(&run, &ds, &tmp.path().join("plan1.db"));
    let id = submit(&slurm, &run, "30");
    // A liveness deadline, not a speed check: the batch job onboards and evaluates for real,
    // and under the whole suite's load on 2 cores it can take over two minutes.
    let st = slurm.wait_state(
        &id,
        &["COMPLETED", "FAILED", "CANCELLED", "TIMEOUT"],
        Duration::from_secs(300),
    );
    let out = slurm_out(&run);
    assert_eq!(st, "COMPLETED", "{out}");
    check_exactly_once(&run, 4);
    // Both workers ran, each with its own fake GPU.
    assert!(out.matches("queue drained").count() >= 2, "{out}");
    let o = common::run(&["merge", run.to_str().unwrap()]);
    assert!(o.status.success(), "x0 merge: {}", stderr(&o));
    assert!(stdout(&o).contains("coverage 100.0%"), "{}", stdout(&o));
    let merged = run.join("results/x0_slurm2-test.csv");
    let o = common::run(&[
        "validate",
        merged.to_str().unwrap(),
        "--dataset",
        ds.to_str().unwrap(),
        "--targets",
        ds.join("test_targets_bop19.json").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stdout(&o));

    // 1b. Run 1 again, drained by USR1 mid-fit: it resumes and ends as run 1 did.
    drained_fits_resume_from_their_checkpoints(&slurm, &ds, &run, tmp.path());

    // 2. USR1 mid-run (as before the time limit): drain, snapshot, requeue, resume.
    let run = tmp.path().join("run2");
    let o = common::run(&[
        "plan",
        "--run",
        run.to_str().unwrap(),
        "--compute",
        "20",
        "--compute-ms",
        "400",
        "--db",
        tmp.path().join("plan2.db").to_str().unwrap(),
    ]);
    assert!(o.status.success());
    // A short grace: the jobs running at USR1 are interrupted and released.
    let id = submit(&slurm, &run, "0.05");
    let t = Instant::now();
    while done_count(&run) < 4 {
        assert!(
            t.elapsed() < Duration::from_secs(120),
            "the run did not start"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    assert!(
        slurm
            .cmd("scancel")
            .args(["--signal=USR1", "--batch", &id])
            .status()
            .unwrap()
            .success()
    );
    slurm.wait_state(&id, &["PENDING"], Duration::from_secs(60));
    let mid = done_count(&run);
    assert!(
        mid < 20,
        "the requeue came too late to test anything ({mid} done)"
    );
    start_requeued_now(&slurm, &id);
    let st = slurm.wait_state(
        &id,
        &["COMPLETED", "FAILED", "CANCELLED", "TIMEOUT"],
        Duration::from_secs(180),
    );
    if st != "COMPLETED" {
        let job = slurm
            .cmd("scontrol")
            .args(["show", "job", &id])
            .output()
            .unwrap();
        let log = std::fs::read_to_string(slurm.dir.join("log/slurmctld.log")).unwrap_or_default();
        let tail: Vec<&str> = log.lines().rev().take(25).collect();
        panic!(
            "job {id} ended {st}\n{}\n{}\n{}",
            slurm_out(&run),
            String::from_utf8_lossy(&job.stdout),
            tail.into_iter().rev().collect::<Vec<_>>().join("\n")
        );
    }
    let o = slurm
        .cmd("scontrol")
        .args(["show", "job", &id])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&o.stdout).contains("Restarts=1"));
    let outcomes = check_exactly_once(&run, 20);
    assert!(
        outcomes.iter().any(|o| o.as_deref() == Some("released")),
        "the drained jobs were released: {outcomes:?}"
    );
    assert!(!outcomes.iter().any(|o| o.as_deref() == Some("failed")));
    // The report marks the drained attempts as preemptions on the timeline.
    let o = common::run(&["report", run.to_str().unwrap()]);
    assert!(o.status.success(), "x0 report: {}", stderr(&o));
    let rep: serde_json::Value =
        serde_json::from_str(&read(&run.join("report/report.json"))).unwrap();
    let released = outcomes
        .iter()
        .filter(|o| o.as_deref() == Some("released"))
        .count();
    assert_eq!(rep["summary"]["preemptions"], released as u64);
    assert_eq!(rep["summary"]["jobs_by_state"]["done"], 20);
    assert!(read(&run.join("report/index.html")).contains("released (preempted)"));

    // 3. `--array`: the coordinator as a CPU job, the workers as an array that starts after
    // it. On this 2-CPU node one worker task runs beside the coordinator at a time; the
    // coordinator job ends itself once the queue is drained and no job is leased. The running
    // task gets USR1 mid-way (as before its time limit): it drains and requeues itself.
    let run = tmp.path().join("run3");
    let o = common::run(&[
        "plan",
        "--run",
        run.to_str().unwrap(),
        "--compute",
        "12",
        "--compute-ms",
        "300",
        "--db",
        tmp.path().join("plan3.db").to_str().unwrap(),
    ]);
    assert!(o.status.success());
    let args = ["--array", "--coordinator-cpus", "1"];
    let workers = submit_with(&slurm, &run, "30", &args);
    let listed = slurm
        .cmd("squeue")
        .args(["--noheader", "--format=%i %j"])
        .output()
        .unwrap();
    let listed = String::from_utf8_lossy(&listed.stdout).into_owned();
    let coord = listed
        .lines()
        .find_map(|l| l.strip_suffix(" x0-coordinator"))
        .unwrap_or_else(|| panic!("no coordinator job in squeue:\n{listed}"))
        .trim()
        .to_string();
    let drained = usr1_to_the_running_task(&slurm, &run);
    let st = slurm.wait_state(
        &coord,
        &["COMPLETED", "FAILED", "CANCELLED", "TIMEOUT"],
        Duration::from_secs(240),
    );
    assert_eq!(st, "COMPLETED", "{}", slurm_out(&run));
    check_exactly_once(&run, 12);
    let o = slurm
        .cmd("scontrol")
        .args(["show", "job", &drained])
        .output()
        .unwrap();
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("Restarts=1"),
        "task {drained} was not requeued: {}",
        slurm_out(&run)
    );
    assert!(
        slurm_out(&run).contains("USR1: drained, requeueing task"),
        "{}",
        slurm_out(&run)
    );
    for task in 0..2 {
        let id = format!("{workers}_{task}");
        let st = slurm.wait_state(
            &id,
            &["COMPLETED", "FAILED", "CANCELLED", "TIMEOUT"],
            Duration::from_secs(120),
        );
        assert_eq!(st, "COMPLETED", "task {id}: {}", slurm_out(&run));
    }
    // The array's workers reached the coordinator over HTTPS, pinning the run's certificate.
    assert!(read(&run.join("coordinator.json")).contains("\"url\": \"https://"));
    assert!(
        slurm_out(&run).contains("queue drained"),
        "{}",
        slurm_out(&run)
    );

    // 4. `--container`: the coordinator and both workers through `apptainer exec`.
    through_a_container(&slurm, tmp.path());
}

/// Once two of `run`'s jobs are done, USR1 to the array task running then; it drains and
/// requeues itself, and is started again at once. Returns its id (`JOB_TASK`).
fn usr1_to_the_running_task(slurm: &LocalSlurm, run: &Path) -> String {
    let t = Instant::now();
    while done_count(run) < 2 {
        assert!(
            t.elapsed() < Duration::from_secs(120),
            "the array did not start: {}",
            slurm_out(run)
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let o = slurm
        .cmd("squeue")
        .args([
            "--noheader",
            "--states=RUNNING",
            "--name=x0-workers",
            "--format=%i",
        ])
        .output()
        .unwrap();
    let listed = String::from_utf8_lossy(&o.stdout).into_owned();
    let task = listed
        .lines()
        .next()
        .unwrap_or_else(|| panic!("no running task: {listed}"))
        .trim()
        .to_string();
    usr1_and_restart(slurm, &task);
    task
}

/// A run submitted with `--container IMAGE.sif`, on a node whose `apptainer` is a stand-in
/// that logs its arguments and runs the command as the image would (images cannot be built
/// here): the coordinator and each worker start through `apptainer exec --nv` with the run
/// folder and `$TMPDIR` bound, and the run completes.
fn through_a_container(slurm: &LocalSlurm, tmp: &Path) {
    let run = tmp.join("run5");
    let o = common::run(&[
        "plan",
        "--run",
        run.to_str().unwrap(),
        "--compute",
        "3",
        "--compute-ms",
        "100",
        "--db",
        tmp.join("plan5.db").to_str().unwrap(),
    ]);
    assert!(o.status.success());
    let bin = tmp.join("standin");
    std::fs::create_dir_all(&bin).unwrap();
    let standin = r#"#!/bin/bash
# A stand-in for apptainer: log the arguments, then run `x0 ...` as the image would.
echo "$*" >> "$X0_STANDIN_LOG"
[ "$1" = exec ] || exit 64
shift
while [ $# -gt 0 ]; do case "$1" in --nv|--rocm) shift ;; --bind) shift 2 ;; *) break ;; esac; done
shift
[ "$1" = x0 ] || exit 65
shift
exec "$X0_STANDIN_BIN" "$@"
"#;
    let apptainer = bin.join("apptainer");
    std::fs::write(&apptainer, standin).unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&apptainer, std::fs::Permissions::from_mode(0o755)).unwrap();
    let image = tmp.join("x0-worker-cuda.sif");
    std::fs::write(&image, b"").unwrap();
    let log = tmp.join("apptainer.log");
    let path = format!(
        "{}:{}",
        bin.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let o = x0()
        .env("SLURM_CONF", &slurm.conf)
        .env("PATH", path)
        .env("X0_STANDIN_LOG", &log)
        .env("X0_STANDIN_BIN", env!("CARGO_BIN_EXE_x0"))
        .args(["slurm", "submit", run.to_str().unwrap(), "--backend", "cpu"])
        .args(["--cpus-per-task", "1", "--gpus", "2", "--time", "00:05:00"])
        .arg("--container")
        .arg(&image)
        .output()
        .unwrap();
    assert!(o.status.success(), "x0 slurm submit: {}", stderr(&o));
    let id = stdout(&o).split_whitespace().last().unwrap().to_string();
    let st = slurm.wait_state(
        &id,
        &["COMPLETED", "FAILED", "CANCELLED", "TIMEOUT"],
        Duration::from_secs(180),
    );
    assert_eq!(st, "COMPLETED", "{}", slurm_out(&run));
    check_exactly_once(&run, 3);
    let calls = read(&log);
    let run_dir = run.canonicalize().unwrap();
    let prefix = format!("exec --nv --bind {},", run_dir.display());
    let image = image.canonicalize().unwrap();
    let roles = |role: &str| {
        calls
            .lines()
            .filter(|l| {
                l.starts_with(&prefix) && l.contains(&format!(" {} x0 {role} ", image.display()))
            })
            .count()
    };
    assert_eq!(roles("coordinator"), 1, "{calls}");
    assert_eq!(roles("worker"), 2, "{calls}");
}

/// Every one of `lines` is a whole line of `script`.
fn has_lines<S: AsRef<str>>(script: &str, lines: &[S]) {
    for line in lines {
        let line = line.as_ref();
        assert!(script.lines().any(|l| l == line), "no {line:?}:\n{script}");
    }
}

/// `x0 slurm submit --dry-run`, one allocation and `--array`: the scripts it would submit,
/// with the options applied to their headers, valid bash, and nothing written or submitted
/// (no Slurm is needed: sbatch is never called).
#[test]
fn dry_run_prints_the_scripts_for_one_allocation_and_for_an_array() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let o = common::run(&[
        "plan",
        "--run",
        run.to_str().unwrap(),
        "--compute",
        "2",
        "--db",
        tmp.path().join("plan.db").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let submit = |extra: &[&str]| {
        let mut args = vec!["slurm", "submit", run.to_str().unwrap(), "--dry-run"];
        args.extend_from_slice(extra);
        let o = x0()
            .args(&args)
            .env("PATH", "/nonexistent")
            .output()
            .unwrap();
        assert!(o.status.success(), "{args:?}: {}", stderr(&o));
        // "# ---- NAME" then the script, for each script.
        let s = stdout(&o);
        let scripts: Vec<(String, String)> = s
            .split("# ---- ")
            .skip(1)
            .map(|part| {
                let (name, text) = part.split_once('\n').unwrap();
                (name.to_string(), text.to_string())
            })
            .collect();
        for (name, text) in &scripts {
            let p = tmp.path().join(name);
            std::fs::write(&p, text).unwrap();
            let ok = Command::new("bash").arg("-n").arg(&p).status().unwrap();
            assert!(ok.success(), "{name} is not valid bash:\n{text}");
            assert!(text.contains("export X0_RUN="), "{name}:\n{text}");
        }
        scripts
    };
    let common = [
        "--gpus",
        "3",
        "--gpu-type",
        "a100_80gb",
        "--time",
        "01:30:00",
        "--partition",
        "gpu",
    ];
    let one = submit(&common);
    assert_eq!(one.len(), 1);
    assert_eq!(one[0].0, "x0-run.sbatch");
    has_lines(
        &one[0].1,
        &[
            "#SBATCH --ntasks=3",
            "#SBATCH --gpus-per-task=a100_80gb:1",
            "#SBATCH --time=01:30:00",
            "#SBATCH --partition=gpu",
            "#SBATCH --cpus-per-task=4",
            "export X0_BACKEND='gpu'",
        ],
    );
    // The scheduler's options: memory, account, QoS, node features, node-local disk, the
    // backend, and lines passed through verbatim.
    let mut args = common.to_vec();
    args.extend([
        "--mem",
        "32G",
        "--account",
        "es_lab",
        "--qos",
        "normal",
        "--constraint",
        "gpu_mem:24g",
        "--tmp",
        "20G",
        "--backend",
        "cuda",
        "--sbatch-arg=--mail-type=END",
        "--sbatch-arg",
        "--exclusive",
    ]);
    let opt = submit(&args);
    has_lines(
        &opt[0].1,
        &[
            "#SBATCH --mem=32G",
            "#SBATCH --account=es_lab",
            "#SBATCH --qos=normal",
            "#SBATCH --constraint=gpu_mem:24g",
            "#SBATCH --tmp=20G",
            "#SBATCH --mail-type=END",
            "#SBATCH --exclusive",
            "export X0_BACKEND='cuda'",
        ],
    );
    let bad = x0()
        .args(["slurm", "submit", run.to_str().unwrap(), "--dry-run"])
        .args(["--mem", "1G", "--mem-per-cpu", "1G"])
        .output()
        .unwrap();
    assert_eq!(
        bad.status.code(),
        Some(2),
        "--mem and --mem-per-cpu together"
    );
    args.push("--array");
    let arr = submit(&args);
    let (coord, workers) = (&arr[0].1, &arr[1].1);
    // The coordinator job: account, QoS, its disk; no GPU memory or features.
    has_lines(
        coord,
        &[
            "#SBATCH --account=es_lab",
            "#SBATCH --tmp=20G",
            "#SBATCH --cpus-per-task=1",
        ],
    );
    assert!(
        !coord.contains("--mem=") && !coord.contains("--constraint"),
        "{coord}"
    );
    assert!(
        workers
            .lines()
            .any(|l| l == "#SBATCH --constraint=gpu_mem:24g"),
        "{workers}"
    );
    assert!(!workers.contains("--tmp="), "{workers}");
    let mut args = common.to_vec();
    args.extend(["--array", "--cpus-per-task", "4", "--coordinator-cpus", "3"]);
    let arr = submit(&args);
    let names: Vec<&str> = arr.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["x0-coordinator.sbatch", "x0-workers-array.sbatch"]);
    let (coord, workers) = (&arr[0].1, &arr[1].1);
    has_lines(
        workers,
        &[
            "#SBATCH --array=0-2",
            "#SBATCH --gpus=a100_80gb:1",
            "#SBATCH --cpus-per-task=4",
            "#SBATCH --time=01:30:00",
            "#SBATCH --partition=gpu",
        ],
    );
    // The coordinator is a CPU job: no GPU, no array; the same time and partition.
    assert!(
        !coord.contains("--gpus") && !coord.contains("--array"),
        "{coord}"
    );
    assert!(
        coord.lines().any(|l| l == "#SBATCH --time=01:30:00")
            && coord.lines().any(|l| l == "#SBATCH --cpus-per-task=3"),
        "{coord}"
    );
    assert!(
        coord.lines().any(|l| l == "#SBATCH --partition=gpu"),
        "{coord}"
    );
    // --container: the image's absolute path, its GPU flag (AMD's for the HIP backend) and
    // the run folder to bind; an image that does not exist is refused before anything.
    let image = tmp.path().join("x0-worker-rocm.sif");
    std::fs::write(&image, b"").unwrap();
    let mut args = common.to_vec();
    let image_arg = image.to_str().unwrap();
    args.extend(["--backend", "hip", "--container", image_arg]);
    let boxed = submit(&args);
    let quoted = |p: &Path| format!("'{}'", p.canonicalize().unwrap().display());
    has_lines(
        &boxed[0].1,
        &[
            format!("export X0_CONTAINER={}", quoted(&image)),
            "export X0_CONTAINER_GPU='--rocm'".to_string(),
            format!("export X0_BINDS={}", quoted(&run)),
        ],
    );
    let missing = x0()
        .args(["slurm", "submit", run.to_str().unwrap(), "--dry-run"])
        .args(["--container", "/nonexistent/x0.sif"])
        .output()
        .unwrap();
    assert!(!missing.status.success() && stderr(&missing).contains("no such image"));
    assert!(
        !run.join("slurm").exists(),
        "a dry run writes nothing into the run"
    );

    // A run path with what bash would expand: the scripts' exports give it back literally and
    // run nothing.
    let odd = tmp
        .path()
        .join("r $(touch PWNED) `touch PWNED2` \"q\" 'x' $HOME");
    let o = common::run(&[
        "plan",
        "--run",
        odd.to_str().unwrap(),
        "--compute",
        "1",
        "--db",
        tmp.path().join("odd.db").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = x0()
        .args(["slurm", "submit", odd.to_str().unwrap(), "--dry-run"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let exports: Vec<String> = stdout(&o)
        .lines()
        .filter(|l| l.starts_with("export X0_"))
        .map(String::from)
        .collect();
    assert_eq!(exports.len(), 3, "{}", stdout(&o));
    let o = Command::new("bash")
        .arg("-c")
        .arg(format!("{}\nprintf %s \"$X0_RUN\"", exports.join("\n")))
        .current_dir(tmp.path())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let want = odd.canonicalize().unwrap();
    assert_eq!(stdout(&o), want.to_str().unwrap());
    for m in ["PWNED", "PWNED2"] {
        assert!(!tmp.path().join(m).exists(), "the run path ran a command");
    }
}
