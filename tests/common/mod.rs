//! Helpers shared by the end-to-end tests: the `x0` binary and cached synthetic datasets.
#![allow(dead_code)]

pub mod procs;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The `x0` binary built for these tests.
pub fn x0() -> Command {
    Command::new(env!("CARGO_BIN_EXE_x0"))
}

/// Run `x0 ARGS` and return its output.
pub fn run(args: &[&str]) -> Output {
    x0().args(args).output().expect("run x0")
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A synthetic dataset generated once per set of arguments and reused by every test process
/// (nextest runs each test in its own process): generated into a temporary folder and renamed
/// into place, so concurrent tests never see a half-written dataset.
pub fn cached_dataset(key: &str, extra_args: &[&str]) -> PathBuf {
    // cargo test runs tests as threads of one process: serialise them here; processes (nextest)
    // are kept apart by the pid in the temporary name.
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _guard = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let base = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("x0-datasets");
    std::fs::create_dir_all(&base).unwrap();
    let done = base.join(key);
    let name = done.file_name().unwrap().to_string_lossy().into_owned();
    let ds = done.join(dataset_name(&name, extra_args));
    if ds.join("x0_synth.json").is_file() {
        return ds;
    }
    let tmp = base.join(format!(".{key}.{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).unwrap();
    let out = tmp.join(dataset_name(&name, extra_args));
    let mut args = vec!["synth", "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra_args);
    let o = run(&args);
    assert!(o.status.success(), "x0 synth failed: {}", stderr(&o));
    if std::fs::rename(&tmp, &done).is_err() {
        // Another test process won the race; use its copy.
        let _ = std::fs::remove_dir_all(&tmp);
    }
    assert!(ds.join("x0_synth.json").is_file());
    ds
}

fn dataset_name(key: &str, extra_args: &[&str]) -> String {
    match extra_args.iter().position(|a| *a == "--like") {
        Some(i) => extra_args[i + 1].to_string(),
        None => key.replace(['-', '_', '.'], ""),
    }
}

/// A video dataset (seed 3: 2 objects, one scene of 6 frames on a smooth trajectory, 160x120).
/// One cache key, one set of arguments: every test that wants it calls this.
pub fn video_dataset() -> PathBuf {
    cached_dataset(
        "video",
        &[
            "--seed",
            "3",
            "--objects",
            "2",
            "--scenes",
            "1",
            "--images",
            "6",
            "--onboarding-images",
            "1",
            "--video",
            "--size",
            "160x120",
        ],
    )
}

/// A dataset small enough to onboard and evaluate in a test run: 2 objects, 2 scenes of 2
/// images, 8 onboarding images per side.
pub fn run_dataset(key: &str, seed: &str) -> PathBuf {
    cached_dataset(
        key,
        &[
            "--seed",
            seed,
            "--objects",
            "2",
            "--scenes",
            "2",
            "--images",
            "2",
            "--onboarding-images",
            "8",
        ],
    )
}

/// The small default dataset (seed 11).
pub fn small_dataset() -> PathBuf {
    cached_dataset(
        "small11",
        &[
            "--seed",
            "11",
            "--objects",
            "5",
            "--scenes",
            "2",
            "--images",
            "4",
            "--onboarding-images",
            "3",
        ],
    )
}

pub fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// Whether this is a CI run (`CI=true`, or `CI=1` as some runners set it). Under CI every
/// system dependency must be present: a missing one fails the test instead of skipping it.
pub fn in_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v == "true" || v == "1")
}

/// The one skip rule for a missing dependency (`what`, with `hint` saying how to get it):
/// under CI it fails the test; elsewhere it says on stderr that the test checks nothing here,
/// and the caller returns.
pub fn missing_dependency(what: &str, hint: &str) {
    assert!(
        !in_ci(),
        "{what} is missing and CI is set: {hint} (tests/run.sh installs it)"
    );
    eprintln!("SKIPPED: {what} is missing, so this test checks nothing here ({hint})");
}

/// Whether a system program the test needs is present. Missing: under CI the test fails (CI
/// installs everything `tests/run.sh` lists); elsewhere it says so and skips.
pub fn require_program(program: &str, install_hint: &str) -> bool {
    let found = Command::new(program)
        .arg("-h")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .is_ok();
    if !found {
        missing_dependency(&format!("`{program}`"), install_hint);
    }
    found
}

/// Copies a folder tree.
pub fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dst = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_tree(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), dst).unwrap();
        }
    }
}
