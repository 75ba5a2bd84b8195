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

/// One GT pose of object `obj` at 600 mm in front of the camera whose object z axis is
/// along `z_cam` (camera frame): R = [x | y | z] built about it.
fn gt_facing(obj: u32, z_cam: [f64; 3]) -> serde_json::Value {
    let z = nalgebra::Vector3::from(z_cam).normalize();
    // Any unit x perpendicular to z; y = z × x.
    let a = if z.x.abs() < 0.9 {
        nalgebra::Vector3::x()
    } else {
        nalgebra::Vector3::y()
    };
    let x = (a - z * a.dot(&z)).normalize();
    let y = z.cross(&x);
    let r: Vec<f64> = (0..3).flat_map(|row| [x[row], y[row], z[row]]).collect();
    serde_json::json!({"obj_id": obj, "cam_R_m2c": r, "cam_t_m2c": [0.0, 0.0, 600.0]})
}

/// `bench/foreign/observable.py` drops exactly the targets of a one-face-printed object whose
/// printed face is turned away from the camera or seen edge-on, keeps every other target,
/// and refuses a malformed `--printed` with exit code 2.
#[test]
fn the_observable_shadow_drops_only_the_views_that_hide_the_print() {
    let py = std::env::var("X0_FOREIGN_PYTHON").unwrap_or_else(|_| "python3".into());
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("lm");
    let scene = data.join("test/000001");
    std::fs::create_dir_all(&scene).unwrap();
    std::fs::write(data.join("camera.json"), "{}").unwrap();
    // The camera looks along +z: the face with normal +z faces it when z_cam points to −z.
    let gt = serde_json::json!({
        "0": [gt_facing(2, [0.0, 0.0, -1.0]), gt_facing(1, [0.0, 0.0, 1.0])],
        "1": [gt_facing(2, [0.0, 0.0, 1.0])],
        "2": [gt_facing(2, [1.0, 0.0, -0.1])],
        "3": [gt_facing(2, [0.0, 0.6, -0.8])],
    });
    std::fs::write(scene.join("scene_gt.json"), gt.to_string()).unwrap();
    let target = |im: u32, obj: u32| serde_json::json!({"scene_id": 1, "im_id": im, "obj_id": obj, "inst_count": 1});
    let targets = serde_json::json!([
        target(0, 2),
        target(0, 1),
        target(1, 2),
        target(2, 2),
        target(3, 2)
    ]);
    std::fs::write(data.join("test_targets_bop19.json"), targets.to_string()).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("bench/foreign/observable.py");
    let out = tmp.path().join("shadow/lm");
    let shadow = |printed: &str| {
        Command::new(&py)
            .arg(&script)
            .args([
                data.to_str().unwrap(),
                out.to_str().unwrap(),
                "--printed",
                printed,
            ])
            .output()
            .expect("run observable.py")
    };
    let o = shadow("2:+z");
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    let kept: Vec<serde_json::Value> = serde_json::from_str(
        &std::fs::read_to_string(out.join("test_targets_bop19.json")).unwrap(),
    )
    .unwrap();
    let kept: Vec<(u64, u64)> = kept
        .iter()
        .map(|t| (t["im_id"].as_u64().unwrap(), t["obj_id"].as_u64().unwrap()))
        .collect();
    // Image 1: the print turned away; image 2: edge-on (cosine 0.1 < 0.2).
    assert_eq!(kept, vec![(0, 2), (0, 1), (3, 2)], "{}", stdout(&o));
    assert!(out.join("camera.json").exists() && out.join("test/000001/scene_gt.json").exists());
    let o = shadow("2:z");
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("OBJ:AXIS"), "{}", stderr(&o));
}
