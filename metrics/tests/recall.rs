//! `evaluate` on a generated dataset: which GTs are targets, the matching of estimates to them,
//! and the bop19 recall / bop24 AP that follow, against values worked out by hand from the
//! toolkit's definitions. (tests/toolkit.rs holds the official toolkit's numbers on a fixture,
//! and the workspace's tests/eval.rs checks the CLI; these run in the crate, so that its own
//! tests catch a wrong metric.)

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use x0_bop::gt_results::{Perturbation, results_from_gt};
use x0_bop::layout::DatasetLayout;
use x0_bop::models::read_models_info;
use x0_bop::results::{Estimate, write_results};
use x0_metrics::{ErrorKind, EvalOptions, EvalReport, Task, evaluate, evaluate_with_progress};

/// One dataset for the whole binary: seed 11, 5 objects, 2 scenes of 4 images (some targets
/// with two instances of one object).
fn dataset() -> &'static Path {
    static DIR: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    &DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("rec11");
        let cfg = x0_synth::SynthConfig {
            out: root.clone(),
            objects: Some(5),
            scenes: 2,
            images: 4,
            seed: 11,
            onboarding_images: 1,
            ..Default::default()
        };
        x0_synth::generate_dataset(&cfg, &indicatif::ProgressBar::hidden()).unwrap();
        (dir, root)
    })
    .1
}

fn gt(task: Task) -> Vec<Estimate> {
    let root = dataset();
    let targets = task.targets_path(&DatasetLayout::new(root));
    results_from_gt(root, "test", &targets, &Perturbation::default(), 0.5).unwrap()
}

/// Scores `rows` (written as METHOD_rec11-test.csv in a fresh folder) with `targets` (default:
/// the dataset's).
fn score(
    rows: &[Estimate],
    task: Task,
    errors: &[ErrorKind],
    targets: Option<PathBuf>,
) -> EvalReport {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("x0_rec11-test.csv");
    write_results(&p, rows).unwrap();
    evaluate(&EvalOptions {
        targets,
        errors: Some(errors.to_vec()),
        ..EvalOptions::new(&p, dataset(), task)
    })
    .unwrap()
}

fn key(r: &EvalReport, k: &str) -> f64 {
    r.scores[k]
}

const ALL: [ErrorKind; 3] = [ErrorKind::Vsd, ErrorKind::Mssd, ErrorKind::Mspd];

#[test]
fn the_ground_truth_scores_one_for_both_tasks() {
    let r = score(&gt(Task::Bop19), Task::Bop19, &ALL, None);
    for k in [
        "bop19_average_recall",
        "bop19_average_recall_vsd",
        "bop19_average_recall_mssd",
        "bop19_average_recall_mspd",
    ] {
        assert_eq!(key(&r, k), 1.0, "{k}");
    }
    assert_eq!(r.errors.len(), 3);
    assert_eq!(
        r.errors[0].per_threshold.len(),
        r.errors[0].vsd_taus.len() * 10
    );
    let r = score(
        &gt(Task::Bop24),
        Task::Bop24,
        &[ErrorKind::Mssd, ErrorKind::Mspd],
        None,
    );
    for k in [
        "bop24_mAP",
        "bop24_mAP_mssd",
        "bop24_mAP_mspd",
        "bop24_mAP_mssd_mm",
    ] {
        assert_eq!(key(&r, k), 1.0, "{k}");
    }
    // Progress counts every target image once, up to their number.
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("x0_rec11-test.csv");
    write_results(&p, &gt(Task::Bop19)).unwrap();
    let seen = std::sync::Mutex::new(Vec::new());
    let opts = EvalOptions::new(&p, dataset(), Task::Bop19);
    let report = evaluate_with_progress(&opts, &|done, total| {
        seen.lock().unwrap().push((done, total))
    })
    .unwrap();
    let mut seen = seen.into_inner().unwrap();
    seen.sort();
    let n = report.target_images;
    assert!(n > 0);
    assert_eq!(seen, (1..=n).map(|d| (d, n)).collect::<Vec<_>>());
    // bop24 scores MSSD in millimetres too.
    assert!(r.errors.iter().any(|e| e.error == "mssd_mm"));
}

/// Every estimate moved 0.12·diameter along x: MSSD/d = 0.12 is below θ only for θ ≥ 0.15, so
/// 8 of the 10 thresholds count it; the same for bop24's AP per threshold.
#[test]
fn a_shift_of_a_fraction_of_the_diameter_gives_the_predicted_recall() {
    let info = read_models_info(
        &DatasetLayout::new(dataset())
            .models_eval_dir()
            .join("models_info.json"),
    )
    .unwrap();
    let shift = |task| {
        let mut rows = gt(task);
        for e in &mut rows {
            e.t[0] += 0.12 * info[&e.obj_id].diameter;
        }
        rows
    };
    let r = score(&shift(Task::Bop19), Task::Bop19, &[ErrorKind::Mssd], None);
    assert!(
        (key(&r, "bop19_average_recall_mssd") - 0.8).abs() < 1e-12,
        "{:?}",
        r.scores
    );
    assert_eq!(r.errors[0].per_threshold[..2], [0.0, 0.0]);
    assert!(r.errors[0].per_threshold[2..].iter().all(|&v| v == 1.0));
    let r = score(&shift(Task::Bop24), Task::Bop24, &[ErrorKind::Mssd], None);
    assert!(
        (key(&r, "bop24_mAP_mssd") - 0.8).abs() < 1e-12,
        "{:?}",
        r.scores
    );
}

/// One object's estimates left out: its per-object recall is 0, every other object's 1, and
/// the pooled recall is the share of targets the others hold.
#[test]
fn a_missing_object_scores_zero_and_the_pool_counts_targets() {
    let rows = gt(Task::Bop19);
    let lost = rows[0].obj_id;
    let kept: Vec<Estimate> = rows.iter().filter(|e| e.obj_id != lost).cloned().collect();
    let r = score(
        &kept,
        Task::Bop19,
        &[ErrorKind::Mssd, ErrorKind::Mspd],
        None,
    );
    for e in &r.errors {
        let total: usize = e.targets_per_object.values().sum();
        assert_eq!(total, rows.len(), "one GT row per target instance");
        for (o, v) in &e.per_object {
            assert_eq!(
                *v,
                if *o == lost { 0.0 } else { 1.0 },
                "{} obj {o}",
                e.error
            );
        }
        let share = 1.0 - e.targets_per_object[&lost] as f64 / total as f64;
        assert!(
            (e.average - share).abs() < 1e-12,
            "{}: {} vs {share}",
            e.error,
            e.average
        );
        // Per scene: the share of its targets found.
        assert_eq!(e.per_scene.len(), 2);
        for (scene, v) in &e.per_scene {
            let here: Vec<&Estimate> = rows.iter().filter(|r| r.scene_id == *scene).collect();
            let found = here.iter().filter(|r| r.obj_id != lost).count();
            let want = found as f64 / here.len() as f64;
            assert!(
                (v - want).abs() < 1e-12,
                "{} scene {scene}: {v} vs {want}",
                e.error
            );
        }
    }
    // bop24: AP per object, mean over objects: the lost object's AP is 0.
    let rows24 = gt(Task::Bop24);
    let kept24: Vec<Estimate> = rows24
        .iter()
        .filter(|e| e.obj_id != lost)
        .cloned()
        .collect();
    let r = score(&kept24, Task::Bop24, &[ErrorKind::Mssd], None);
    let n_obj = r.errors[0].per_object.len() as f64;
    // Each threshold's value is the mean AP over the objects.
    for v in &r.errors[0].per_threshold {
        assert!((v - (n_obj - 1.0) / n_obj).abs() < 1e-12, "{v}");
    }
    assert_eq!(r.errors[0].per_object[&lost], 0.0);
    assert!(
        (key(&r, "bop24_mAP_mssd") - (n_obj - 1.0) / n_obj).abs() < 1e-12,
        "{:?}",
        r.scores
    );
}

/// bop19 targets count the `inst_count` most visible instances: with a target's count cut to
/// 1, only its most visible GT is a target, and an estimate of the other instance matches
/// nothing.
#[test]
fn only_the_most_visible_instances_are_targets() {
    let root = dataset();
    let tpath = DatasetLayout::new(root).targets_bop19_path();
    let mut targets: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(&tpath).unwrap()).unwrap();
    let at = targets
        .iter()
        .position(|t| t["inst_count"] == 2)
        .expect("a target with two instances");
    let (s, im, o) = ["scene_id", "im_id", "obj_id"]
        .map(|k| targets[at][k].as_u64().unwrap() as u32)
        .into();
    targets[at]["inst_count"] = 1.into();
    let dir = tempfile::tempdir().unwrap();
    let cut = dir.path().join("targets_cut.json");
    std::fs::write(&cut, serde_json::to_string(&targets).unwrap()).unwrap();
    // The GT rows of the two instances: results_from_gt lists the most visible first.
    let all = gt(Task::Bop19);
    let pair: Vec<&Estimate> = all
        .iter()
        .filter(|e| (e.scene_id, e.im_id, e.obj_id) == (s, im, o))
        .collect();
    assert_eq!(pair.len(), 2);
    let others = || {
        all.iter()
            .filter(|e| (e.scene_id, e.im_id, e.obj_id) != (s, im, o))
            .cloned()
    };
    let n = all.len() - 1; // targets with the cut
    // The most visible instance's estimate: every target found.
    let rows: Vec<Estimate> = others().chain([pair[0].clone()]).collect();
    let r = score(&rows, Task::Bop19, &[ErrorKind::Mssd], Some(cut.clone()));
    assert_eq!(key(&r, "bop19_average_recall_mssd"), 1.0, "{:?}", r.scores);
    assert_eq!(r.errors[0].targets_per_object.values().sum::<usize>(), n);
    // The less visible one's: that target is missed.
    let rows: Vec<Estimate> = others().chain([pair[1].clone()]).collect();
    let r = score(&rows, Task::Bop19, &[ErrorKind::Mssd], Some(cut));
    let want = (n - 1) as f64 / n as f64;
    assert!(
        (key(&r, "bop19_average_recall_mssd") - want).abs() < 1e-12,
        "{:?} vs {want}",
        r.scores
    );
}

/// Matching: bop19 keeps only the `inst_count` best-scored estimates per image and object
/// (the toolkit's `n_top = -1`), so a far-off duplicate that scores higher pushes the correct
/// estimate out and its target is missed, while one that scores lower changes nothing; bop24
/// keeps every estimate, so the duplicate is a false positive and the AP drops. Estimates of
/// an image that is not a target are not evaluated.
#[test]
fn duplicates_and_extra_images_are_matched_as_the_toolkit_does() {
    let rows = gt(Task::Bop19);
    // A single-instance target, so that inst_count is 1.
    let first = rows
        .iter()
        .find(|e| {
            rows.iter()
                .filter(|f| (f.scene_id, f.im_id, f.obj_id) == (e.scene_id, e.im_id, e.obj_id))
                .count()
                == 1
                && e.score > 0.0
        })
        .unwrap();
    let mut dup = first.clone();
    dup.t[2] += 5000.0;
    let n = rows.len() as f64;
    for (dup_score, want) in [(first.score + 1.0, (n - 1.0) / n), (0.5 * first.score, 1.0)] {
        let mut with_dup = rows.clone();
        with_dup.push(Estimate {
            score: dup_score,
            ..dup.clone()
        });
        let r = score(&with_dup, Task::Bop19, &[ErrorKind::Mssd], None);
        let got = key(&r, "bop19_average_recall_mssd");
        assert!(
            (got - want).abs() < 1e-12,
            "duplicate scored {dup_score}: {got} vs {want}"
        );
    }
    dup.score = 2.0;
    let rows24 = gt(Task::Bop24);
    let mut with_dup24 = rows24.clone();
    with_dup24.push(dup);
    let r = score(&with_dup24, Task::Bop24, &[ErrorKind::Mssd], None);
    let m = key(&r, "bop24_mAP_mssd");
    assert!(m < 1.0 && m > 0.5, "{:?}", r.scores);
    assert!(
        r.errors[0]
            .per_object
            .values()
            .filter(|&&v| v < 1.0)
            .count()
            == 1
    );
    // Estimates of an image the targets do not list: loaded, not evaluated.
    let tpath = DatasetLayout::new(dataset()).targets_bop19_path();
    let targets: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(&tpath).unwrap()).unwrap();
    let (s0, i0) = (rows[0].scene_id as u64, rows[0].im_id as u64);
    let fewer: Vec<&serde_json::Value> = targets
        .iter()
        .filter(|t| (t["scene_id"].as_u64(), t["im_id"].as_u64()) != (Some(s0), Some(i0)))
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let cut = dir.path().join("targets_fewer.json");
    std::fs::write(&cut, serde_json::to_string(&fewer).unwrap()).unwrap();
    let in_image = rows
        .iter()
        .filter(|e| (e.scene_id as u64, e.im_id as u64) == (s0, i0))
        .count();
    let r = score(&rows, Task::Bop19, &[ErrorKind::Mssd], Some(cut));
    assert_eq!(r.estimates_loaded, rows.len());
    assert_eq!(r.estimates_evaluated, rows.len() - in_image);
    assert_eq!(key(&r, "bop19_average_recall_mssd"), 1.0);
}
