//! `x0 eval` gives the BOP scores: perfect for the GT itself, the predicted values for known
//! perturbations, the documented behaviour for bad or partial files. (The official toolkit's
//! numbers on a fixed dataset, golden values produced by the toolkit, are checked in the
//! metrics crate's own tests: `metrics/tests/toolkit.rs`.)

mod common;

use common::*;
use serde_json::Value;
use std::path::{Path, PathBuf};
use x0_bop::layout::DatasetLayout;
use x0_bop::models::read_models_info;
use x0_bop::results::{Estimate, read_results, write_results};

fn eval_json(results: &Path, ds: &Path, extra: &[&str]) -> (i32, Value, String) {
    let out = results.parent().unwrap().join("scores");
    let mut args = vec![
        "eval",
        results.to_str().unwrap(),
        "--dataset",
        ds.to_str().unwrap(),
        "--json",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let o = run(&args);
    let code = o.status.code().unwrap();
    let v = if code == 0 {
        serde_json::from_str(&stdout(&o)).unwrap_or_else(|e| panic!("{e}: {}", stdout(&o)))
    } else {
        Value::Null
    };
    (code, v, stderr(&o))
}

fn gt_results(ds: &Path, dir: &Path, name: &str, targets: &str) -> PathBuf {
    let out = dir.join(name);
    let t = ds.join(targets);
    let o = run(&[
        "gt-results",
        "--dataset",
        ds.to_str().unwrap(),
        "--targets",
        t.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--time",
        "0.5",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    out
}

fn score(v: &Value, key: &str) -> f64 {
    v["scores"][key]
        .as_f64()
        .unwrap_or_else(|| panic!("no {key} in {}", v["scores"]))
}

#[test]
fn the_ground_truth_scores_one() {
    let ds = small_dataset();
    let tmp = tempfile::tempdir().unwrap();
    let r = gt_results(
        &ds,
        tmp.path(),
        "gt_small11-test.csv",
        "test_targets_bop19.json",
    );
    let (code, v, e) = eval_json(&r, &ds, &[]);
    assert_eq!(code, 0, "{e}");
    for k in [
        "bop19_average_recall_vsd",
        "bop19_average_recall_mssd",
        "bop19_average_recall_mspd",
        "bop19_average_recall",
    ] {
        assert_eq!(score(&v, k), 1.0, "{k}");
    }
    assert!((score(&v, "bop19_average_time_per_image") - 0.5).abs() < 1e-12);
    assert!(tmp.path().join("scores/scores_bop19.json").is_file());
    let r = gt_results(
        &ds,
        tmp.path(),
        "gt24_small11-test.csv",
        "test_targets_bop24.json",
    );
    let (code, v, e) = eval_json(&r, &ds, &["--task", "bop24"]);
    assert_eq!(code, 0, "{e}");
    for k in [
        "bop24_mAP_mssd",
        "bop24_mAP_mspd",
        "bop24_mAP",
        "bop25_mAP",
        "bop25_mAP_mm",
    ] {
        assert_eq!(score(&v, k), 1.0, "{k}");
    }
}

/// GT rows changed by `f` (given the object's diameter).
fn perturbed(ds: &Path, dir: &Path, name: &str, f: impl Fn(&mut Estimate, f64)) -> PathBuf {
    let src = gt_results(ds, dir, &format!("src{name}"), "test_targets_bop19.json");
    let info = read_models_info(
        &DatasetLayout::new(ds)
            .models_eval_dir()
            .join("models_info.json"),
    )
    .unwrap();
    let mut rows = read_results(&src).unwrap();
    for r in &mut rows {
        f(r, info[&r.obj_id].diameter);
    }
    let out = dir.join(name);
    write_results(&out, &rows).unwrap();
    out
}

/// `--per-object`: an object whose estimates are all missing scores 0 for every error, the
/// others 1, each with its target count from the targets file; and per scene.
#[test]
fn per_object_scores_name_the_object_that_failed() {
    let ds = small_dataset();
    let tmp = tempfile::tempdir().unwrap();
    let src = gt_results(
        &ds,
        tmp.path(),
        "srcper_small11-test.csv",
        "test_targets_bop19.json",
    );
    let mut rows = read_results(&src).unwrap();
    let lost = rows[0].obj_id;
    rows.retain(|r| r.obj_id != lost);
    let r = tmp.path().join("per_small11-test.csv");
    write_results(&r, &rows).unwrap();
    let targets: Vec<Value> =
        serde_json::from_str(&read(&ds.join("test_targets_bop19.json"))).unwrap();
    let mut want: std::collections::BTreeMap<u64, u64> = Default::default();
    for t in &targets {
        *want.entry(t["obj_id"].as_u64().unwrap()).or_default() +=
            t["inst_count"].as_u64().unwrap();
    }
    assert!(want.len() >= 2, "the dataset needs two objects: {want:?}");
    let o = run(&[
        "eval",
        r.to_str().unwrap(),
        "--dataset",
        ds.to_str().unwrap(),
        "--per-object",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = stdout(&o);
    for error in ["vsd", "mssd", "mspd"] {
        let block = s
            .split(&format!("  {error} per object:\n"))
            .nth(1)
            .unwrap_or_else(|| panic!("no {error} block:\n{s}"));
        for (obj, count) in &want {
            let score = if *obj == lost as u64 {
                "0.0000"
            } else {
                "1.0000"
            };
            let line = format!("    obj {obj:>3}: {score} ({count} targets)");
            assert!(block.contains(&line), "missing {line:?}:\n{s}");
        }
        assert!(block.contains("per scene:"), "{s}");
    }
}

#[test]
fn a_translation_of_d_gives_mssd_d_and_the_predicted_recalls() {
    let ds = small_dataset();
    let tmp = tempfile::tempdir().unwrap();
    // Every estimate moved by 0.12·diameter along the camera's x axis: MSSD/d = 0.12, so it is
    // correct at θ ≥ 0.15 only: AR_MSSD = 8/10.
    let r = perturbed(&ds, tmp.path(), "shift_small11-test.csv", |e, d| {
        e.t[0] += 0.12 * d
    });
    let (code, v, e) = eval_json(&r, &ds, &["--errors", "mssd"]);
    assert_eq!(code, 0, "{e}");
    let per: Vec<f64> = v["errors"][0]["per_threshold"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert_eq!(per, vec![0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]);
    assert!((score(&v, "bop19_average_recall_mssd") - 0.8).abs() < 1e-12);
}

#[test]
fn rotations_about_a_symmetry_axis_cost_nothing() {
    use nalgebra::{Matrix3, Vector3};
    let ds = small_dataset();
    let layout = DatasetLayout::new(&ds);
    let info = read_models_info(&layout.models_eval_dir().join("models_info.json")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    // Symmetric objects rotated by a symmetry (discrete: the declared one; continuous: 37°) in
    // the model frame; asymmetric ones left at the GT. MSSD stays below 5% of the diameter for
    // every estimate (continuous: the nearest of the 315 steps is within 0.57°).
    let info2 = info.clone();
    let r = perturbed(&ds, tmp.path(), "sym_small11-test.csv", move |e, _| {
        let i = &info2[&e.obj_id];
        let r = Matrix3::from_row_slice(&e.r);
        let s = if let Some(s) = i.symmetries_discrete.first() {
            x0_core::geom::Pose::from_row_major_4x4(s)
        } else if let Some(c) = i.symmetries_continuous.first() {
            let a = Vector3::new(c.axis[0], c.axis[1], c.axis[2]);
            let o = Vector3::new(c.offset[0], c.offset[1], c.offset[2]);
            let rs = x0_core::geom::axis_angle(a, 37f64.to_radians());
            x0_core::geom::Pose::new(rs, o - rs * o)
        } else {
            return;
        };
        // x ↦ R(R_s x + t_s) + t
        let t = Vector3::new(e.t[0], e.t[1], e.t[2]);
        let p = x0_core::geom::Pose::new(r * s.r, r * s.t + t);
        e.r = p.r_row_major();
        e.t = p.t_array();
    });
    let (code, v, e) = eval_json(&r, &ds, &["--errors", "mssd"]);
    assert_eq!(code, 0, "{e}");
    assert_eq!(score(&v, "bop19_average_recall_mssd"), 1.0);
    // Without symmetries the same poses would be wrong: MSPD of a 37° turn is large, but MSPD is
    // symmetry-aware too, so check MSSD on an asymmetric rotation instead.
    let r2 = perturbed(&ds, tmp.path(), "rot_small11-test.csv", |e, _| {
        let r = Matrix3::from_row_slice(&e.r)
            * x0_core::geom::axis_angle(Vector3::new(1.0, 1.0, 0.0), 37f64.to_radians());
        e.r = x0_core::geom::Pose::new(r, Vector3::zeros()).r_row_major();
    });
    let (_, v2, _) = eval_json(&r2, &ds, &["--errors", "mssd"]);
    assert!(score(&v2, "bop19_average_recall_mssd") < 0.5);
}

#[test]
fn missing_images_extra_objects_duplicates_and_nan() {
    let ds = small_dataset();
    let tmp = tempfile::tempdir().unwrap();
    let gt = gt_results(
        &ds,
        tmp.path(),
        "gt_small11-test.csv",
        "test_targets_bop19.json",
    );
    let rows = read_results(&gt).unwrap();
    let n_all = rows.len() as f64;
    // Missing images: scene 2 left out. Recall = targets covered / all targets.
    let kept: Vec<Estimate> = rows.iter().filter(|e| e.scene_id != 2).cloned().collect();
    let p = tmp.path().join("part_small11-test.csv");
    write_results(&p, &kept).unwrap();
    let (code, v, e) = eval_json(&p, &ds, &["--errors", "mssd,mspd"]);
    assert_eq!(code, 0, "{e}");
    let expect = kept.len() as f64 / n_all;
    assert!((score(&v, "bop19_average_recall_mssd") - expect).abs() < 1e-12);
    // Extra objects: estimates of an object that is not in the image change nothing.
    let mut extra = rows.clone();
    for e in rows.iter().take(5) {
        let mut x = e.clone();
        x.obj_id = 5;
        x.score = 2.0;
        extra.push(x);
    }
    let p = tmp.path().join("extra_small11-test.csv");
    write_results(&p, &extra).unwrap();
    let (code, v, _) = eval_json(&p, &ds, &["--errors", "mssd"]);
    assert_eq!(code, 0);
    assert_eq!(score(&v, "bop19_average_recall_mssd"), 1.0);
    // Duplicates and NaN: refused (exit 1) with the lines named, nothing guessed.
    let mut text = read(&gt);
    let second = text.lines().nth(1).unwrap().to_string();
    text.push('\n');
    text.push_str(&second);
    let p = tmp.path().join("dup_small11-test.csv");
    std::fs::write(&p, &text).unwrap();
    let (code, _, e) = eval_json(&p, &ds, &[]);
    assert_eq!(code, 1);
    assert!(e.contains("duplicate of line 2"), "{e}");
    let text = read(&gt).replacen(",0.5\n", ",nan\n", 1);
    let p = tmp.path().join("nan_small11-test.csv");
    std::fs::write(&p, &text).unwrap();
    let (code, _, e) = eval_json(&p, &ds, &[]);
    assert_eq!(code, 1);
    assert!(e.contains("non-finite"), "{e}");
}

/// Targets that cannot be scored are bad input (exit 2, the file named), not an invalid results
/// file (exit 1): an empty list, for either task, and bop24 targets given to bop19. `x0 plan`
/// refuses an empty list too, rather than planning a run with no eval job.
#[test]
fn empty_or_mismatched_targets_are_bad_input() {
    let ds = small_dataset();
    let tmp = tempfile::tempdir().unwrap();
    let gt = gt_results(
        &ds,
        tmp.path(),
        "gt_small11-test.csv",
        "test_targets_bop19.json",
    );
    let empty = tmp.path().join("empty_targets.json");
    std::fs::write(&empty, "[]").unwrap();
    for task in ["bop19", "bop24"] {
        let args = [
            "--task",
            task,
            "--errors",
            "mssd",
            "--targets",
            empty.to_str().unwrap(),
        ];
        let (code, _, e) = eval_json(&gt, &ds, &args);
        assert_eq!(code, 2, "{task}: {e}");
        assert!(
            e.contains("empty_targets.json") && e.contains("empty"),
            "{e}"
        );
    }
    let bop24 = ds.join("test_targets_bop24.json");
    let args = ["--task", "bop19", "--targets", bop24.to_str().unwrap()];
    let (code, _, e) = eval_json(&gt, &ds, &args);
    assert_eq!(code, 2, "{e}");
    assert!(e.contains("test_targets_bop24.json"), "{e}");

    let copy = tmp.path().join("ds");
    copy_tree(&ds, &copy);
    std::fs::write(copy.join("test_targets_bop19.json"), "[]").unwrap();
    let run_dir = tmp.path().join("run");
    let o = run(&[
        "plan",
        "--run",
        run_dir.to_str().unwrap(),
        "--dataset",
        copy.to_str().unwrap(),
        "--task",
        "bop19",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("test_targets_bop19.json"),
        "{}",
        stderr(&o)
    );
}

/// Jitter over consecutive video frames: zero for the GT itself, positive for noisy poses, and
/// switching between symmetric equivalents does not count.
#[test]
fn jitter_of_video_results() {
    let ds = video_dataset();
    let tmp = tempfile::tempdir().unwrap();
    let mut jit = Vec::new();
    for noise in ["0", "2"] {
        let out = tmp.path().join(format!("x0n{noise}_video-test.csv"));
        let o = run(&[
            "gt-results",
            "--dataset",
            ds.to_str().unwrap(),
            "--rot-noise-deg",
            noise,
            "--t-noise-mm",
            noise,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let o = run(&[
            "eval",
            out.to_str().unwrap(),
            "--dataset",
            ds.to_str().unwrap(),
            "--jitter",
            "--errors",
            "mssd",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let j: serde_json::Value = serde_json::from_str(&read(
            &tmp.path()
                .join(format!("scores/x0n{noise}_video-test/jitter.json")),
        ))
        .unwrap();
        assert!(j["triples"].as_u64().unwrap() >= 4, "{j}");
        jit.push((
            j["translation_mm"].as_f64().unwrap(),
            j["rotation_deg"].as_f64().unwrap(),
        ));
    }
    assert!(jit[0].0 < 1e-6 && jit[0].1 < 1e-4, "{jit:?}");
    assert!(jit[1].0 > 0.5 && jit[1].1 > 0.3, "{jit:?}");
}

/// The temporal block on a short video, measured as the README measures it (`x0 eval
/// --jitter`): GT poses with 3° and 3 mm of noise per frame go through the causal block
/// (`Temporal::update`, frame by frame) and the closing smoothing pass (`temporal::smooth`),
/// and the jitter of what comes out must fall well below the noisy input's. (The whole eval
/// job with the temporal block on is run by tests/eval_job.rs; the render check of the closing
/// pass is not part of this.)
#[test]
fn the_temporal_block_reduces_jitter_on_a_video() {
    use nalgebra::{Matrix3, Vector3};
    use x0_localize::symmetry::Symmetry;
    use x0_localize::temporal::{Temporal, TemporalConfig, TrackFrame, smooth};
    let ds = video_dataset();
    let tmp = tempfile::tempdir().unwrap();
    let noisy = tmp.path().join("x0noisy_video-test.csv");
    let o = run(&[
        "gt-results",
        "--dataset",
        ds.to_str().unwrap(),
        "--rot-noise-deg",
        "3",
        "--t-noise-mm",
        "3",
        "--out",
        noisy.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let mut rows = read_results(&noisy).unwrap();
    rows.sort_by_key(|e| (e.scene_id, e.im_id, e.obj_id));
    let cfg = TemporalConfig::default();
    let none = Symmetry::default();
    let mut block = Temporal::new(cfg.clone());
    let mut fused = Vec::new();
    for e in &rows {
        let r = Matrix3::from_row_slice(&e.r);
        let t = Vector3::from_row_slice(&e.t);
        let track = block.associate(e.obj_id, &t, &[]);
        let (idx, f) = block.update(e.obj_id, track, e.im_id as f64, (r, t), 0.9, &none);
        fused.push((idx, Matrix3::from_fn(|i, j| f.r[i][j]), r, t));
    }
    let frames: Vec<TrackFrame> = rows
        .iter()
        .zip(&fused)
        .map(|(e, (idx, anchor, r, t))| TrackFrame {
            track: *idx,
            tau: e.im_id as f64,
            r: *r,
            t: *t,
            confidence: 0.9,
            anchor_r: *anchor,
            symmetry: &none,
        })
        .collect();
    let tracks: std::collections::BTreeSet<usize> = frames.iter().map(|f| f.track).collect();
    assert_eq!(tracks.len(), 2, "one track per object");
    let smoothed_rows: Vec<Estimate> = rows
        .iter()
        .zip(smooth(&frames, &cfg))
        .map(|(e, s)| {
            let (r, _) = x0_core::geom::nearest_rotation(&s.r);
            Estimate {
                r: std::array::from_fn(|i| r[(i / 3, i % 3)]),
                t: [s.t[0], s.t[1], s.t[2]],
                ..e.clone()
            }
        })
        .collect();
    let smoothed = tmp.path().join("x0smoothed_video-test.csv");
    write_results(&smoothed, &smoothed_rows).unwrap();
    let j = |p: &Path| x0_metrics::jitter::jitter(p, &ds, "test").unwrap();
    let (before, after) = (j(&noisy), j(&smoothed));
    assert!(
        before.triples >= 8 && after.triples == before.triples,
        "{before:?}"
    );
    // Measured when this was written: translation 15.45 -> 1.03 mm/frame² (0.067 of it),
    // rotation 4.07 -> 0.70 deg/frame² (0.172); asserted at about twice those ratios.
    let (rt, rr) = (
        after.translation_mm / before.translation_mm,
        after.rotation_deg / before.rotation_deg,
    );
    assert!(
        rt < 0.15,
        "translation jitter ratio {rt:.3}: {before:?} -> {after:?}"
    );
    assert!(
        rr < 0.35,
        "rotation jitter ratio {rr:.3}: {before:?} -> {after:?}"
    );
}
