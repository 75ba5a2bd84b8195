//! The `eval` job end to end on `x0 synth` data at CI size: onboarding (tiny fits) → one scene
//! (oracle masks, or the default detections with the default adaptive route) → a results CSV
//! that validates and scores above a floor, with one route record per detection that the
//! routing rule explains; and its failures (missing onboarding artifacts, bad detections)
//! named.

mod common;

use std::path::{Path, PathBuf};

use x0_bop::layout::DatasetLayout;
use x0_kernels::engine::Engine;
use x0_localize::scene::{EvalConfig, EvalError, EvalParams, Hooks, eval_scene};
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
        x0_onboard::onboard_static(
            &engine,
            &layout,
            obj,
            &cfg,
            &out,
            x0_onboard::Hooks::progress(&mut |_| true),
        )
        .unwrap();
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

/// BOP scores of an eval job's results against the dataset (the same code as `x0 eval`, which
/// agrees with the official toolkit: metrics/tests/toolkit.rs).
fn scores(
    results: &Path,
    root: &Path,
    task: x0_bop::Task,
) -> std::collections::BTreeMap<String, f64> {
    x0_metrics::evaluate(&x0_metrics::EvalOptions::new(results, root, task))
        .unwrap()
        .scores
}

/// `out/results.csv` copied as `METHOD_DATASET-test.csv` (the name the validator and the
/// scorer read), after it passes the strict validator against `dataset` and `targets`.
fn validated_copy(out: &Path, method: &str, dataset: &Path, targets: &Path) -> PathBuf {
    let name = format!("{method}_{}-test.csv", DatasetLayout::new(dataset).name());
    let csv = out.join(name);
    std::fs::copy(out.join("results.csv"), &csv).unwrap();
    let report = x0_bop::validate::validate_file(
        &csv,
        &x0_bop::validate::ValidateOptions {
            dataset: Some(dataset.to_path_buf()),
            targets: Some(targets.to_path_buf()),
            ..Default::default()
        },
    )
    .unwrap();
    assert!(report.valid, "{:?}", report.problems);
    csv
}

/// One eval job's configuration: route policy, temporal block, detections.
struct Case {
    route: &'static str,
    temporal: &'static str,
    oracle: bool,
    /// ε of the fast path, where the case sets it.
    eps_c: Option<f64>,
    /// The AR this case may not fall below (measured on this seed, less a margin).
    ar_floor: f64,
}

/// What the engine did for one detection, as its route record says: on the CPU reference only
/// renders (no launches, uploads or reads); a pose needs at least one render, each refinement
/// iteration a backward pass, and the fast path none.
fn check_device_counts(r: &serde_json::Value) {
    let d = &r["device"];
    let n = |k: &str| d[k].as_u64().unwrap_or_else(|| panic!("device.{k} in {r}"));
    assert_eq!((n("launches"), n("uploads"), n("reads")), (0, 0, 0), "{r}");
    if r["route"] != "none" {
        assert!(n("renders") >= 1, "{r}");
    }
    assert!(
        n("backwards") >= r["refine_iterations"].as_u64().unwrap(),
        "{r}"
    );
    if r["early_exit"] == true {
        assert_eq!(n("backwards"), 0, "{r}");
    }
}

/// Adaptive routing replayed from its record: each detection's ε is its object's calibrated
/// bar over the confidences of the detections that went the whole coarse path before it, and
/// its route is what the rule gives for its C, U, S and that ε. Returns (fast, refine) counts.
fn check_adaptive_routes(routes: &[serde_json::Value], cfg: &EvalConfig) -> (usize, usize) {
    use x0_localize::scene::{Route, calibrated_eps};
    let mut full_path: std::collections::BTreeMap<u64, Vec<f64>> = Default::default();
    let (mut fast, mut refine) = (0, 0);
    for r in routes {
        let obj = r["obj_id"].as_u64().unwrap();
        let seen = full_path.entry(obj).or_default();
        let eps = calibrated_eps(cfg, seen);
        assert!(
            (r["eps"].as_f64().unwrap() - eps).abs() < 1e-12,
            "ε {eps} expected: {r}"
        );
        let route: Route = serde_json::from_value(r["route"].clone()).unwrap();
        if route == Route::None {
            continue;
        }
        let f = |k: &str| r[k].as_f64().unwrap();
        let want = Route::choose(cfg, eps, f("confidence"), f("uncertainty"), f("novelty"));
        assert_eq!(route, want, "{r}");
        let early = r["early_exit"].as_bool().unwrap();
        // Only the fast path stops early; what went the whole way calibrates the next ε.
        assert!(!early || route == Route::Fast, "{r}");
        if !early {
            seen.push(f("confidence"));
        }
        fast += (route == Route::Fast) as usize;
        refine += (route == Route::Refine) as usize;
    }
    (fast, refine)
}

#[test]
fn an_eval_job_localises_a_scene_into_a_valid_results_file() {
    let root = dataset();
    let tmp = tempfile::tempdir().unwrap();
    let onb = tmp.path().join("onboarding");
    onboard_all(&root, &onb);
    let engine = Engine::cpu("test");
    // AR with oracle masks 0.987 (never) and 0.981 (always) when the floors were set, asserted
    // 0.05 lower.
    let cases = [
        Case {
            route: "never",
            temporal: "off",
            oracle: true,
            eps_c: None,
            ar_floor: 0.93,
        },
        Case {
            route: "always",
            temporal: "off",
            oracle: true,
            eps_c: None,
            ar_floor: 0.93,
        },
        // The default route on the default detections, the temporal block on. These tiny
        // fits reach C 0.81–0.85 at best, below the default ε 0.85, so every detection would
        // be refined; at ε 0.8 the first detection of object 2 (C 0.81, U 0.30) takes the
        // fast path and the rest are refined, and the calibration moves ε after three.
        Case {
            route: "adaptive",
            temporal: "on",
            oracle: false,
            eps_c: Some(0.8),
            // AR 0.941 when the floor was set (0.952 with every detection refined).
            ar_floor: 0.89,
        },
    ];
    for Case {
        route,
        temporal,
        oracle,
        eps_c,
        ar_floor,
    } in cases
    {
        let out = tmp.path().join(format!("{route}-{temporal}"));
        std::fs::create_dir_all(&out).unwrap();
        let mut p = params(&root, route);
        p.oracle_masks = oracle;
        let cfg = p.config.as_mut().unwrap();
        cfg.temporal.mode = temporal.parse().unwrap();
        if let Some(e) = eps_c {
            cfg.eps_c = e;
        }
        let stats = eval_scene(&engine, &p, &onb, &out, &Hooks::none()).unwrap();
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
        let renders: u64 = routes
            .iter()
            .map(|r| r["device"]["renders"].as_u64().unwrap())
            .sum();
        assert_eq!(
            stats.device.renders, renders,
            "the scene's total is its detections' sum"
        );
        for r in &routes {
            let want = match route {
                "never" => "flag",
                "always" => "refine",
                _ => "",
            };
            assert!(
                want.is_empty() || r["route"] == want || r["route"] == "none",
                "{r}"
            );
            assert!(r["ms"]["coarse"].as_f64().unwrap() > 0.0);
            check_device_counts(r);
            // Only the refinement route refines a rival (where the coarse stage left one).
            assert!(r["route"] == "refine" || r["rival_won"].is_null(), "{r}");
            if r["route"] != "none" && route != "adaptive" {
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
        if route == "adaptive" {
            let (fast, refine) = check_adaptive_routes(&routes, p.config.as_ref().unwrap());
            // Both routes taken, each where the rule says.
            assert!(fast >= 1 && refine >= 1, "{fast} fast, {refine} refined");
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
        let targets = DatasetLayout::new(&root).targets_bop19_path();
        let csv = validated_copy(&out, &format!("x0{route}{temporal}"), &root, &targets);
        let s = scores(&csv, &root, x0_bop::Task::Bop19);
        let ar = s["bop19_average_recall"];
        eprintln!("{route}/{temporal} oracle={oracle}: {s:?}");
        assert!(
            ar >= ar_floor,
            "{route}/{temporal}: AR {ar} below {ar_floor}: {s:?}"
        );
        if route == "always" {
            // Refinement keeps a pose only when its loss improves; the silhouettes agree at
            // least as well on average.
            let mean = |k: &str| {
                routes.iter().filter_map(|r| r[k].as_f64()).sum::<f64>() / routes.len() as f64
            };
            assert!(mean("iou_final") >= mean("iou_coarse") - 1e-9);
        }
    }
    // A challenge-style test split, bop24: no scene_gt.json, no depth; the default detections.
    let bare = tmp.path().join("bare");
    common::copy_tree(&root, &bare);
    let scene = bare.join("test/000001");
    std::fs::remove_file(scene.join("scene_gt.json")).unwrap();
    std::fs::remove_file(scene.join("scene_gt_info.json")).unwrap();
    std::fs::remove_dir_all(scene.join("depth")).unwrap();
    let mut p = params(&bare, "never");
    p.oracle_masks = false;
    p.task = x0_bop::Task::Bop24;
    let out = tmp.path().join("bare-out");
    std::fs::create_dir_all(&out).unwrap();
    let stats = eval_scene(&engine, &p, &onb, &out, &Hooks::none()).unwrap();
    assert!(stats.estimates >= 1, "{stats:?}");
    validated_copy(&out, "x0bare", &bare, &bare.join("test_targets_bop24.json"));
    // Scored against the full dataset's annotations: the bop24 mAP of the default detections.
    let scored = out.join(format!(
        "x0bare_{}-test.csv",
        DatasetLayout::new(&root).name()
    ));
    std::fs::copy(out.join("results.csv"), &scored).unwrap();
    let s = scores(&scored, &root, x0_bop::Task::Bop24);
    eprintln!("bare bop24: {s:?}");
    // 0.158 when the floor was set (no depth, coarse poses only).
    assert!(s["bop24_mAP"] >= 0.10, "{s:?}");

    resumed_after_a_drain_as_if_never_stopped(&engine, &root, &onb, tmp.path());
    read_through_the_evaluation_sensor(&engine, &root, &onb, tmp.path());
}

/// The pose columns of a results CSV (everything but the time).
fn pose_columns(csv: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(csv).unwrap();
    text.lines()
        .map(|l| l.rsplit_once(',').unwrap().0.to_string())
        .collect()
}

/// The same scene laid out as IPD lays out its sensors (`rgb_photoneo/`,
/// `scene_camera_photoneo.json`, ...; a second sensor `cam1` whose images are black and whose
/// focal length is wrong) in a folder named `ipd`: the job reads the evaluation sensor's files
/// and writes the poses it wrote for the classic layout, in a file that validates.
/// (IPD's own objects are not these, so it is not scored here.)
fn read_through_the_evaluation_sensor(engine: &Engine, root: &Path, onb: &Path, tmp: &Path) {
    let ipd = tmp.join("sensors").join("ipd");
    common::copy_tree(root, &ipd);
    let scene = ipd.join("test/000001");
    for name in ["scene_camera", "scene_gt", "scene_gt_info"] {
        let from = scene.join(format!("{name}.json"));
        std::fs::rename(&from, scene.join(format!("{name}_photoneo.json"))).unwrap();
    }
    for folder in ["rgb", "depth", "mask", "mask_visib"] {
        std::fs::rename(scene.join(folder), scene.join(format!("{folder}_photoneo"))).unwrap();
    }
    let cams = std::fs::read_to_string(scene.join("scene_camera_photoneo.json")).unwrap();
    let mut cams: serde_json::Value = serde_json::from_str(&cams).unwrap();
    for c in cams.as_object_mut().unwrap().values_mut() {
        c["cam_K"][0] = serde_json::json!(c["cam_K"][0].as_f64().unwrap() * 2.0);
    }
    std::fs::write(scene.join("scene_camera_cam1.json"), cams.to_string()).unwrap();
    common::copy_tree(&scene.join("rgb_photoneo"), &scene.join("rgb_cam1"));
    for e in std::fs::read_dir(scene.join("rgb_cam1")).unwrap() {
        let path = e.unwrap().path();
        let mut img = x0_bop::image::RgbImage::read(&path).unwrap();
        img.data.fill(0);
        img.write_png(&path).unwrap();
    }
    let out = tmp.join("sensors-out");
    std::fs::create_dir_all(&out).unwrap();
    let stats = eval_scene(engine, &params(&ipd, "never"), onb, &out, &Hooks::none()).unwrap();
    assert_eq!(stats.images, 2);
    let targets = DatasetLayout::new(&ipd).targets_bop19_path();
    let csv = validated_copy(&out, "x0sensor", &ipd, &targets);
    // The toolkit evaluates no VSD on the multi-sensor sets: bop19's default errors are refused.
    let opts = x0_metrics::EvalOptions::new(&csv, &ipd, x0_bop::Task::Bop19);
    let e = x0_metrics::evaluate(&opts).unwrap_err().to_string();
    assert!(
        e.contains("VSD on ipd") && e.contains("--errors mssd,mspd"),
        "{e}"
    );
    assert_eq!(
        pose_columns(&out.join("results.csv")),
        pose_columns(&tmp.join("never-off/results.csv"))
    );
}

/// The adaptive route on the default detections (ε's calibration carries from image to
/// image), stopped by a drain after the first image and resumed by a second attempt from its
/// checkpoint: the same estimates as an uninterrupted run, the first image's time its own.
fn resumed_after_a_drain_as_if_never_stopped(engine: &Engine, root: &Path, onb: &Path, tmp: &Path) {
    use std::cell::{Cell, RefCell};
    use x0_core::checkpoint::Checkpoints;
    let mut p = params(root, "adaptive");
    p.oracle_masks = false;
    p.config.as_mut().unwrap().eps_c = 0.8;
    let rows = |dir: &Path| -> Vec<String> {
        std::fs::read_to_string(dir.join("results.csv"))
            .unwrap()
            .lines()
            .map(|l| l.rsplit_once(',').unwrap().0.to_string())
            .collect()
    };
    let lines = RefCell::new(Vec::<String>::new());
    let log = |l: &str| lines.borrow_mut().push(l.to_string());
    let store = |name: &str, attempt| Checkpoints {
        root: tmp.join(name),
        attempt,
    };
    let run = |p: &EvalParams, out: &str, ckpt: &Checkpoints, stop_before: Option<usize>| {
        let polls = Cell::new(0);
        let cancel = || {
            polls.set(polls.get() + 1);
            Some(polls.get()) == stop_before
        };
        let hooks = Hooks {
            cancel: &cancel,
            log: &log,
            progress: &|_, _| {},
            checkpoints: Some(ckpt),
        };
        let out = tmp.join(out);
        std::fs::create_dir_all(&out).unwrap();
        eval_scene(engine, p, onb, &out, &hooks).map(|_| out)
    };
    let whole = run(&p, "whole", &store("ck-whole", 1), None).unwrap();
    // Stopped before its second image: one record left behind.
    let first = store("ck", 1);
    assert!(matches!(
        run(&p, "first", &first, Some(2)),
        Err(EvalError::Cancelled)
    ));
    assert_eq!(first.list("image-").len(), 1);
    let resumed = run(&p, "second", &store("ck", 2), None).unwrap();
    assert!(
        lines
            .borrow()
            .iter()
            .any(|l| l.contains("resuming the scene after 1 of 2 images")),
        "{:?}",
        lines.borrow()
    );
    assert_eq!(rows(&resumed), rows(&whole));
    let routes = |d: &Path| {
        std::fs::read_to_string(d.join("routes.jsonl"))
            .unwrap()
            .lines()
            .count()
    };
    assert_eq!(routes(&resumed), routes(&whole));
    // Parameters that differ (another ε): the records are refused and the scene would start
    // over (stopped before its first image: the refusal is all this checks).
    p.config.as_mut().unwrap().eps_c = 0.79;
    lines.borrow_mut().clear();
    assert!(matches!(
        run(&p, "third", &store("ck", 3), Some(1)),
        Err(EvalError::Cancelled)
    ));
    assert!(
        lines
            .borrow()
            .iter()
            .any(|l| l.contains("made from other inputs"))
            && !lines.borrow().iter().any(|l| l.contains("resuming")),
        "{:?}",
        lines.borrow()
    );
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
        &Hooks::none(),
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
    let e = eval_scene(&engine, &p, tmp.path(), tmp.path(), &Hooks::none()).unwrap_err();
    assert!(
        matches!(&e, EvalError::BadInput(m) if m.contains("dets.json") && m.contains("segmentation")),
        "{e}"
    );
}
