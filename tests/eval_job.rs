//! The `eval` job end to end on `x0 synth` data at CI size: onboarding (tiny fits) → one scene
//! with oracle masks → a results CSV that validates, with one route record per detection;
//! and its failures (missing onboarding artifacts, bad detections) named.

mod common;

use std::path::{Path, PathBuf};

use x0_bop::layout::DatasetLayout;
use x0_kernels::engine::Engine;
use x0_localize::scene::{EvalConfig, EvalError, EvalParams, eval_scene};
use x0_onboard::OnboardConfig;
use x0_onboard::bank::BankConfig;
use x0_onboard::fit::FitConfig;

fn dataset() -> PathBuf {
    common::cached_dataset(
        "evaljob5",
        &[
            "--seed",
            "5",
            "--objects",
            "2",
            "--scenes",
            "1",
            "--images",
            "2",
            "--onboarding-images",
            "8",
        ],
    )
}

fn onboard_all(root: &Path, onb: &Path) {
    let engine = Engine::cpu("test");
    let layout = DatasetLayout::new(root);
    let cfg = OnboardConfig {
        fit: FitConfig {
            iterations: 150,
            downscale: 2,
            densify_from: 50,
            densify_every: 50,
            ..Default::default()
        },
        bank: BankConfig {
            icosphere_level: 1,
            template_size: 96,
            ..Default::default()
        },
        ..Default::default()
    };
    for obj in [1, 2] {
        let out = onb.join(format!("obj_{obj:06}"));
        std::fs::create_dir_all(&out).unwrap();
        x0_onboard::onboard_static(&engine, &layout, obj, &cfg, &out, &mut |_| true).unwrap();
    }
}

fn params(root: &Path, route: &str) -> EvalParams {
    let mut cfg = EvalConfig {
        route: route.parse().unwrap(),
        ..Default::default()
    };
    cfg.refine.iterations = 10;
    EvalParams {
        dataset: root.to_path_buf(),
        split: "test".into(),
        scene_id: 1,
        task: x0_bop::Task::Bop19,
        detections: None,
        oracle_masks: true,
        onboarding: None,
        config: Some(cfg),
    }
}

#[test]
fn an_eval_job_localises_a_scene_into_a_valid_results_file() {
    let root = dataset();
    let tmp = tempfile::tempdir().unwrap();
    let onb = tmp.path().join("onboarding");
    onboard_all(&root, &onb);
    let engine = Engine::cpu("test");
    for (route, temporal) in [("never", "off"), ("always", "off"), ("never", "on")] {
        let out = tmp.path().join(format!("{route}-{temporal}"));
        std::fs::create_dir_all(&out).unwrap();
        let mut p = params(&root, route);
        p.config.as_mut().unwrap().temporal.mode = temporal.parse().unwrap();
        let stats = eval_scene(&engine, &p, &onb, &out, &|| false, &|_| {}).unwrap();
        assert_eq!(stats.images, 2);
        assert!(stats.detections >= 2, "{stats:?}");
        assert!(
            stats.estimates * 2 >= stats.detections,
            "most detections get a pose: {stats:?}"
        );
        let routes: Vec<serde_json::Value> = std::fs::read_to_string(out.join("routes.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(routes.len(), stats.detections);
        let want = if route == "never" { "flag" } else { "refine" };
        for r in &routes {
            assert!(r["route"] == want || r["route"] == "none", "{r}");
            assert!(r["ms"]["coarse"].as_f64().unwrap() > 0.0);
            if r["route"] != "none" {
                // The coarse stage's own steps; nothing stops it early outside adaptive routing.
                for step in ["match", "verify", "turns", "polish", "turn_best"] {
                    assert!(r["coarse_ms"][step].as_f64().unwrap() >= 0.0, "{r}");
                }
                assert_eq!(r["early_exit"], false, "{r}");
                assert_eq!(r["early_exit_retracted"], false, "{r}");
                // The fast path's bar: ε, or lower where the object's calibration says so.
                let eps = r["eps"].as_f64().unwrap();
                assert!(eps > 0.0 && eps <= 0.85, "{r}");
            }
            // The temporal block reports what it did with every pose, and only when on.
            if temporal == "on" && r["route"] != "none" {
                let a = r["temporal"].as_str().unwrap();
                assert!(
                    ["new", "fused", "replaced", "kept", "restart"].contains(&a),
                    "{r}"
                );
            } else {
                assert!(r["temporal"].is_null(), "{r}");
            }
        }
        if temporal == "on" {
            // Each object's first pose starts its track, and the closing pass checks every
            // tracked pose.
            assert!(routes.iter().any(|r| r["temporal"] == "new"));
            let (kept, total) = stats.smoothed.expect("the closing pass ran");
            assert!(kept <= total && total == stats.estimates, "{stats:?}");
            let (overruled, proposed) = stats.overruled.expect("the closing pass ran");
            assert!(overruled <= proposed && overruled <= kept, "{stats:?}");
        } else {
            assert!(stats.smoothed.is_none() && stats.overruled.is_none());
        }
        // The CSV passes the strict validator against the dataset and its targets.
        let name = format!(
            "x0{route}{temporal}_{}-test.csv",
            DatasetLayout::new(&root).name()
        );
        std::fs::copy(out.join("results.csv"), out.join(&name)).unwrap();
        let report = x0_bop::validate::validate_file(
            &out.join(&name),
            &x0_bop::validate::ValidateOptions {
                dataset: Some(root.clone()),
                targets: Some(DatasetLayout::new(&root).targets_bop19_path()),
                ..Default::default()
            },
        )
        .unwrap();
        assert!(report.valid, "{:?}", report.problems);
        if route == "always" {
            // Refinement keeps a pose only when its loss improves; the silhouettes agree at
            // least as well on average.
            let mean = |k: &str| {
                routes.iter().filter_map(|r| r[k].as_f64()).sum::<f64>() / routes.len() as f64
            };
            assert!(mean("iou_final") >= mean("iou_coarse") - 1e-9);
        }
    }
    // A challenge-style test split: no scene_gt.json, no depth; the default detections.
    let bare = tmp.path().join("bare");
    common::copy_tree(&root, &bare);
    let scene = bare.join("test/000001");
    std::fs::remove_file(scene.join("scene_gt.json")).unwrap();
    std::fs::remove_file(scene.join("scene_gt_info.json")).unwrap();
    std::fs::remove_dir_all(scene.join("depth")).unwrap();
    let mut p = params(&bare, "never");
    p.oracle_masks = false;
    let out = tmp.path().join("bare-out");
    std::fs::create_dir_all(&out).unwrap();
    let stats = eval_scene(&engine, &p, &onb, &out, &|| false, &|_| {}).unwrap();
    assert!(stats.estimates >= 1, "{stats:?}");
}

#[test]
fn missing_onboarding_artifacts_and_bad_detections_are_named() {
    let root = dataset();
    let tmp = tempfile::tempdir().unwrap();
    let engine = Engine::cpu("test");
    let e = eval_scene(
        &engine,
        &params(&root, "never"),
        &tmp.path().join("onboarding"),
        tmp.path(),
        &|| false,
        &|_| {},
    )
    .unwrap_err();
    assert!(
        matches!(&e, EvalError::Missing(m) if m.contains("obj_000001") && m.contains("bank.x0fb")),
        "{e}"
    );
    // A detections file without masks.
    let det = tmp.path().join("dets.json");
    std::fs::write(
        &det,
        r#"[{"scene_id": 1, "image_id": 0, "category_id": 1, "score": 0.9, "bbox": [1, 2, 30, 40], "time": 0.1}]"#,
    )
    .unwrap();
    let mut p = params(&root, "never");
    p.oracle_masks = false;
    p.detections = Some(det);
    let e = eval_scene(&engine, &p, tmp.path(), tmp.path(), &|| false, &|_| {}).unwrap_err();
    assert!(
        matches!(&e, EvalError::BadInput(m) if m.contains("dets.json") && m.contains("segmentation")),
        "{e}"
    );
}
