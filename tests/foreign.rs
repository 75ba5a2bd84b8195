//! A small scene that x0 did not make, end to end: `bench/foreign/make_foreign.py` renders it
//! with pyrender (OSMesa) from pybullet_data's printed Jenga block, with foreign lighting,
//! sensor noise and depth holes; x0 onboards the object from its static onboarding folders,
//! localises the scene with oracle masks and scores it. The AR floor is what the current
//! code reaches here with a margin, so a regression of the foreign-data path fails CI.
//!
//! Needs `X0_FOREIGN_PYTHON` (a Python with pyrender, trimesh, numpy, scipy, pillow, pypng:
//! `tests/run.sh` makes one) and, for the wheels it reads the mesh from, `X0_FOREIGN_CACHE`.
//! Without them the test says so and passes, except under CI=true, where it fails.

mod common;

use common::*;
use std::path::Path;
use std::process::Command;

/// AR of this scene when the floor was set: 0.658 (bop19, x0 eval; 4 targets, so one lost
/// target costs up to 0.25).
const AR_FLOOR: f64 = 0.45;

fn python() -> Option<String> {
    let p = std::env::var("X0_FOREIGN_PYTHON").ok();
    if p.is_none() {
        common::missing_dependency(
            "X0_FOREIGN_PYTHON (the foreign renderer's Python)",
            "set X0_FOREIGN_PYTHON to a Python with pyrender and trimesh",
        );
    }
    p
}

fn render(python: &str, out: &Path) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("bench/foreign/make_foreign.py");
    let mut cmd = Command::new(python);
    cmd.arg(&script)
        .args(["--out", out.to_str().unwrap()])
        .args(["--objects", "1", "--scenes", "1", "--images", "4"])
        .args([
            "--onboarding-views",
            "16",
            "--sym-views",
            "4",
            "--seed",
            "7",
        ])
        .env("PYOPENGL_PLATFORM", "osmesa");
    if let Ok(cache) = std::env::var("X0_FOREIGN_CACHE") {
        cmd.args(["--cache", &cache]);
    }
    let o = cmd.output().expect("run make_foreign.py");
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
}

#[test]
fn a_foreign_scene_is_localised_above_the_floor() {
    let Some(py) = python() else {
        eprintln!("skipped: X0_FOREIGN_PYTHON is not set (run tests/run.sh)");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    // Not a toolkit registry name: x0 eval then takes the objects and camera from the folder.
    let data = tmp.path().join("foreign");
    render(&py, &data);
    let onb = tmp.path().join("onboarding");
    let o = run(&[
        "onboard",
        "--dataset",
        data.to_str().unwrap(),
        "--obj",
        "1",
        "--out",
        onb.join("obj_000001").to_str().unwrap(),
        "--iterations",
        "300",
        "--downscale",
        "2",
        "--backend",
        "cpu",
    ]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    let out = tmp.path().join("scene");
    let o = run(&[
        "localize",
        "--dataset",
        data.to_str().unwrap(),
        "--scene",
        "1",
        "--onboarding",
        onb.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--oracle-masks",
        "--backend",
        "cpu",
    ]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    let csv = tmp.path().join("x0_foreign-test.csv");
    std::fs::copy(out.join("results.csv"), &csv).unwrap();
    let o = run(&[
        "eval",
        csv.to_str().unwrap(),
        "--dataset",
        data.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    let path = tmp.path().join("scores/x0_foreign-test/scores_bop19.json");
    let scores: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let ar = scores["bop19_average_recall"].as_f64().expect("AR");
    eprintln!("foreign scene: AR {ar:.3} (floor {AR_FLOOR})");
    assert!(
        ar >= AR_FLOOR,
        "AR {ar} below the floor {AR_FLOOR}: {scores}"
    );
}
