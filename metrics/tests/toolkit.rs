//! `evaluate` agrees with the official BOP toolkit to 1e-6 on a fixed dataset and results: the
//! golden values below were produced by thodan/bop_toolkit on this very fixture.

use std::path::{Path, PathBuf};
use x0_bop::gt_results::{Perturbation, results_from_gt};
use x0_bop::results::{Estimate, write_results};
use x0_core::rng::Rng;
use x0_metrics::{EvalOptions, Task, evaluate};

/// The fixture: `x0 synth --like tudl --scenes 3 --images 8 --seed 21 --onboarding-images 1`
/// and results made from its GT with seeded noise (`x0 gt-results --rot-noise-deg R
/// --t-noise-mm T --seed S --time 0.2`), two estimates per target for bop19 (scores shuffled
/// so the worse one sometimes wins), and for bop24 also estimates of wrong objects and equal
/// scores. `X0_KEEP_TOOLKIT_FIXTURE=DIR` copies the results files there (to score them with
/// the toolkit again).
fn toolkit_fixture(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let ds = dir.join("tudl");
    let cfg = x0_synth::SynthConfig {
        out: ds.clone(),
        like: Some("tudl".into()),
        scenes: 3,
        images: 8,
        seed: 21,
        onboarding_images: 1,
        ..Default::default()
    };
    x0_synth::generate_dataset(&cfg, &indicatif::ProgressBar::hidden()).unwrap();
    let noisy = |targets: &str, rot_deg: f64, trans_mm: f64, seed: u64| -> Vec<Estimate> {
        let noise = Perturbation {
            rot_deg,
            trans_mm,
            seed,
        };
        results_from_gt(&ds, "test", &ds.join(targets), &noise, 0.2).unwrap()
    };
    let mut rng = Rng::new(7);
    let mut tweak = |rows: Vec<Estimate>, lo: f64| -> Vec<Estimate> {
        rows.into_iter()
            .map(|mut e| {
                e.score *= rng.range(lo, 1.0);
                e
            })
            .collect()
    };
    let mut a = tweak(noisy("test_targets_bop19.json", 3.0, 6.0, 1), 0.5);
    a.extend(tweak(noisy("test_targets_bop19.json", 12.0, 25.0, 2), 0.4));
    let p19 = dir.join("x0noisy_tudl-test.csv");
    write_results(&p19, &a).unwrap();
    let c = noisy("test_targets_bop24.json", 4.0, 8.0, 3);
    let mut d = tweak(c.clone(), 0.5);
    d.extend(noisy("test_targets_bop24.json", 20.0, 40.0, 4));
    for e in c.iter().take(10) {
        let mut x = e.clone();
        x.obj_id = 1 + (x.obj_id % 3);
        x.score = 0.5;
        d.push(x);
    }
    let p24 = dir.join("x0det_tudl-test.csv");
    write_results(&p24, &d).unwrap();
    if let Ok(keep) = std::env::var("X0_KEEP_TOOLKIT_FIXTURE") {
        for p in [&p19, &p24] {
            std::fs::copy(p, Path::new(&keep).join(p.file_name().unwrap())).unwrap();
        }
    }
    (ds, p19, p24)
}

fn scores(results: &Path, ds: &Path, task: Task) -> std::collections::BTreeMap<String, f64> {
    evaluate(&EvalOptions::new(results, ds, task))
        .unwrap()
        .scores
}

#[test]
fn agrees_with_the_official_toolkit() {
    let tmp = tempfile::tempdir().unwrap();
    let (ds, p19, p24) = toolkit_fixture(tmp.path());
    // Produced by thodan/bop_toolkit at cea62d651c7e (eval_calc_errors.py + eval_calc_scores.py
    // for MSSD, MSPD and VSD with n_top=-1, visib_gt_min=-1; eval_bop24_pose.py), numpy 1.26, on this
    // fixture. See the closing note of the metrics issue for the commands.
    // VSD: the toolkit's vispy renderer on Mesa EGL (surfaceless llvmpipe), 10 τ x 10 θ.
    let golden19 = [
        ("bop19_average_recall_mssd", GOLDEN_19_MSSD),
        ("bop19_average_recall_mspd", GOLDEN_19_MSPD),
        ("bop19_average_recall_vsd", GOLDEN_19_VSD),
    ];
    let golden24 = [
        ("bop24_mAP_mssd", GOLDEN_24[0]),
        ("bop24_mAP_mspd", GOLDEN_24[1]),
        ("bop24_mAP_mssd_mm", GOLDEN_24[2]),
        ("bop24_mAP", GOLDEN_24[3]),
        ("bop24_average_time_per_image", 0.2),
    ];
    for (p, task, golden) in [
        (&p19, Task::Bop19, &golden19[..]),
        (&p24, Task::Bop24, &golden24[..]),
    ] {
        let s = scores(p, &ds, task);
        for (k, g) in golden {
            assert!((s[*k] - g).abs() < 1e-6, "{k}: x0 {} vs toolkit {g}", s[*k]);
        }
    }
}

// scores_th=*.json "recall" averaged over the 10 thresholds.
const GOLDEN_19_MSSD: f64 = 0.744642857142857;
const GOLDEN_19_MSPD: f64 = 0.6839285714285716;
const GOLDEN_19_VSD: f64 = 0.47875000000000023;
// scores_bop24.json: bop24_mAP_mssd, bop24_mAP_mspd, bop24_mAP_mssd_mm, bop24_mAP.
const GOLDEN_24: [f64; 4] = [
    0.43856850812746967,
    0.4204516928741353,
    0.11007850501579537,
    0.4295101005008025,
];
