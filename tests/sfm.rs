//! Dynamic onboarding through the real COLMAP (Debian's `colmap`): poses recovered from a
//! synthetic turntable-in-hand video against the poses `x0 synth` rendered it with (which the
//! job never sees: the dataset gives only the first frame's), and the failure paths.

mod common;

use std::path::{Path, PathBuf};

use x0_bop::layout::DatasetLayout;
use x0_bop::scene::read_scene_gt;
use x0_core::geom::rotation_angle_between;
use x0_jobs::exec::DefaultRunner;
use x0_kernels::engine::Engine;
use x0_onboard::bank::BankConfig;
use x0_onboard::fit::FitConfig;
use x0_onboard::sfm::SfmConfig;
use x0_onboard::{OnboardConfig, OnboardError};
use x0_protocol::job::{ErrorClass, JobContext, JobRunner, JobSpec};

/// Seed 41 was not used while developing the SfM path (seeds 1–5 and 31 were).
fn dataset() -> PathBuf {
    common::cached_dataset(
        "sfm41",
        &[
            "--seed",
            "41",
            "--objects",
            "4",
            "--scenes",
            "1",
            "--images",
            "1",
            "--onboarding-images",
            "24",
            "--onboarding-size",
            "640x480",
        ],
    )
}

fn colmap() -> bool {
    common::require_program("colmap", "apt-get install colmap")
}

fn small_fit() -> FitConfig {
    FitConfig {
        iterations: 150,
        downscale: 4,
        densify_from: 50,
        densify_every: 50,
        ..Default::default()
    }
}

fn config(sfm: SfmConfig) -> OnboardConfig {
    OnboardConfig {
        fit: small_fit(),
        sfm,
        bank: BankConfig {
            icosphere_level: 0,
            template_size: 64,
            ..Default::default()
        },
    }
}

/// Objects 1 (box) and 4 (L-prism) have no symmetry, so their poses are unique.
#[test]
fn dynamic_onboarding_recovers_metric_poses_in_the_object_frame() {
    if !colmap() {
        return;
    }
    let root = dataset();
    let layout = DatasetLayout::new(&root);
    let engine = Engine::cpu("test");
    for obj in [1u32, 4] {
        let out = tempfile::tempdir().unwrap();
        let r = x0_onboard::onboard_dynamic(
            &engine,
            &layout,
            obj,
            &config(SfmConfig::default()),
            out.path(),
            x0_onboard::Hooks::progress(&mut |_| true),
        )
        .unwrap();
        let (fit, sfm) = (r.fit, r.sfm.unwrap());
        assert_eq!(sfm.frames, 48);
        assert_eq!(sfm.registered, 48, "unregistered: {:?}", sfm.unregistered);
        let est = read_scene_gt(&out.path().join("poses.json")).unwrap();
        let gt = read_scene_gt(
            &layout
                .onboarding_dynamic_dir(obj)
                .join("x0_synth_gt_all_frames.json"),
        )
        .unwrap();
        let (mut worst_r, mut worst_t) = (0f64, 0f64);
        for (im_id, e) in &est {
            let (pe, pg) = (e[0].pose(), gt[im_id][0].pose());
            let rot = rotation_angle_between(&pe.r, &pg.r).to_degrees();
            let rel_t = (pe.t - pg.t).norm() / pg.t.norm();
            worst_r = worst_r.max(rot);
            worst_t = worst_t.max(rel_t);
        }
        eprintln!(
            "object {obj}: {} frames, {} points, {:.2} px, scale {:.3} mm/unit; worst rotation {worst_r:.3}°, worst translation {:.3}% of the distance; held-out PSNR {:.2} dB",
            sfm.registered,
            sfm.points,
            sfm.mean_reprojection_px,
            sfm.scale_mm_per_unit,
            100.0 * worst_t,
            fit.heldout_psnr
        );
        assert_eq!(est.len(), 48);
        assert!(worst_r <= 2.0, "object {obj}: rotation error {worst_r:.3}°");
        assert!(
            worst_t <= 0.02,
            "object {obj}: translation error {:.3}% of the distance",
            100.0 * worst_t
        );
        // The first frame is the anchor: its pose is the GT one.
        let p0 = est[&sfm.first_frame][0].pose();
        assert!((p0.t - gt[&sfm.first_frame][0].pose().t).norm() < 1e-6);
        // The fit ran on the recovered poses and wrote its artifacts.
        assert!(fit.heldout_psnr > 20.0, "PSNR {:.2}", fit.heldout_psnr);
        for f in [
            "gaussians.ply",
            "train.json",
            "sfm.json",
            "sfm/colmap.log",
            "bank.x0fb",
        ] {
            assert!(out.path().join(f).is_file(), "{f} missing");
        }
        assert!(
            !out.path().join("sfm/images").exists(),
            "COLMAP's image copies are removed"
        );
    }
}

/// A dataset holding a copy of object 1's dynamic onboarding, for breaking it.
fn broken_copy(tmp: &Path) -> DatasetLayout {
    let src = DatasetLayout::new(dataset()).onboarding_dynamic_dir(1);
    let layout = DatasetLayout::new(tmp.join("sfmbroken"));
    common::copy_tree(&src, &layout.onboarding_dynamic_dir(1));
    layout
}

fn run_dynamic(layout: &DatasetLayout, cfg: &SfmConfig, out: &Path) -> Result<(), OnboardError> {
    x0_onboard::onboard_dynamic(
        &Engine::cpu("test"),
        layout,
        1,
        &config(cfg.clone()),
        out,
        x0_onboard::Hooks::progress(&mut |_| true),
    )
    .map(|_| ())
}

#[test]
fn dynamic_onboarding_without_depth_is_bad_input_naming_the_depth() {
    let tmp = tempfile::tempdir().unwrap();
    let layout = broken_copy(tmp.path());
    std::fs::remove_dir_all(layout.onboarding_dynamic_dir(1).join("depth")).unwrap();
    let e = run_dynamic(&layout, &SfmConfig::default(), &tmp.path().join("out")).unwrap_err();
    let OnboardError::BadInput(m) = &e else {
        panic!("expected bad input, got {e:?}");
    };
    assert!(
        m.contains("depth") && m.contains("000000.png") && m.contains("scale"),
        "{m}"
    );
}

#[test]
fn colmap_missing_or_too_slow_fails_with_the_reason() {
    if !colmap() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let layout = broken_copy(tmp.path());
    let missing = SfmConfig {
        colmap: "/nonexistent/colmap".into(),
        ..Default::default()
    };
    let e = run_dynamic(&layout, &missing, &tmp.path().join("a")).unwrap_err();
    assert!(
        matches!(&e, OnboardError::Sfm(m) if m.contains("cannot start COLMAP") && m.contains("apt-get install colmap")),
        "{e:?}"
    );
    let slow = SfmConfig {
        stage_timeout_s: 0.05,
        ..Default::default()
    };
    let t = std::time::Instant::now();
    let e = run_dynamic(&layout, &slow, &tmp.path().join("b")).unwrap_err();
    assert!(
        t.elapsed().as_secs_f64() < 30.0,
        "the stage was not stopped"
    );
    let OnboardError::Timeout(m) = &e else {
        panic!("expected a timeout, got {e:?}");
    };
    assert!(
        m.contains("feature_extractor") && m.contains("ran past its limit") && m.contains("==> "),
        "the message names the stage and carries the log tail: {m}"
    );
}

/// COLMAP 3.13 renamed `SiftExtraction.use_gpu` / `SiftMatching.use_gpu` (and kept no alias).
/// A stand-in with 3.13's names over Debian's 3.8 (it refuses the old names and translates the
/// new ones) recovers the poses too: x0 asks each COLMAP which names it takes.
#[test]
fn a_colmap_with_the_new_option_names_is_driven_with_them() {
    if !colmap() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let layout = broken_copy(tmp.path());
    let new = tmp.path().join("colmap-3.13");
    std::fs::write(
        &new,
        r#"#!/bin/bash
args=()
for a in "$@"; do
  case $a in
    --SiftExtraction.use_gpu|--SiftMatching.use_gpu)
      echo "Failed to parse options - unrecognised option '$a'." >&2; exit 1 ;;
    --FeatureExtraction.*) args+=("--SiftExtraction.${a#--FeatureExtraction.}") ;;
    --FeatureMatching.*) args+=("--SiftMatching.${a#--FeatureMatching.}") ;;
    *) args+=("$a") ;;
  esac
done
if [ "${2:-}" = "-h" ]; then
  colmap "$1" -h | sed -E 's/--SiftExtraction\.(use_gpu|gpu_index)/--FeatureExtraction.\1/; s/--SiftMatching\.(use_gpu|gpu_index)/--FeatureMatching.\1/'
  exit 0
fi
exec colmap "${args[@]}"
"#,
    )
    .unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&new, std::fs::Permissions::from_mode(0o755)).unwrap();
    let cfg = SfmConfig {
        colmap: new,
        ..Default::default()
    };
    let out = tmp.path().join("out");
    run_dynamic(&layout, &cfg, &out).unwrap_or_else(|e| panic!("{e}"));
    let log = std::fs::read_to_string(out.join("sfm/colmap.log")).unwrap();
    assert!(
        log.contains("--FeatureExtraction.use_gpu 0")
            && log.contains("--FeatureMatching.use_gpu 0"),
        "the new names were not used:\n{log}"
    );
    assert!(!log.contains("--SiftExtraction.use_gpu"), "{log}");
}

/// Textureless frames: COLMAP runs but reconstructs nothing. Through the job runner, so the
/// class the coordinator records is checked too.
#[test]
fn a_video_colmap_cannot_register_fails_the_job_as_bad_input_with_the_log_tail() {
    if !colmap() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let layout = broken_copy(tmp.path());
    let rgb = layout.onboarding_dynamic_dir(1).join("rgb");
    for e in std::fs::read_dir(&rgb).unwrap() {
        let p = e.unwrap().path();
        let img = x0_bop::image::RgbImage::read(&p).unwrap();
        let flat = x0_bop::image::RgbImage {
            data: vec![128; img.data.len()],
            ..img
        };
        flat.write_png(&p).unwrap();
    }
    let runner = DefaultRunner::new(Engine::cpu("test"));
    let spec = JobSpec {
        kind: "onboard".into(),
        key: "obj_000001".into(),
        params: serde_json::json!({
            "dataset": layout.root,
            "obj_id": 1,
            "source": "dynamic",
            "fit": small_fit(),
        }),
        attempt: 1,
    };
    let ctx = JobContext::new(
        tmp.path().to_path_buf(),
        tmp.path().join("out.tmp"),
        tmp.path().join("job.log"),
        Default::default(),
    )
    .unwrap();
    let e = runner.run(&spec, &ctx).unwrap_err();
    assert_eq!(e.class, ErrorClass::BadInput, "{}", e.message);
    assert!(
        e.message.contains("COLMAP") && e.message.contains("last lines of"),
        "{}",
        e.message
    );
    let log = std::fs::read_to_string(tmp.path().join("job.log")).unwrap();
    assert!(log.contains("recovering poses with COLMAP"), "{log}");
}

/// The COLMAP-free path needs no COLMAP: static onboarding with an empty PATH.
#[test]
fn static_onboarding_runs_without_colmap_on_the_path() {
    let root = common::small_dataset();
    let out = tempfile::tempdir().unwrap();
    let o = common::x0()
        .env_clear()
        .env("PATH", "")
        .args([
            "onboard",
            "--dataset",
            root.to_str().unwrap(),
            "--obj",
            "1",
            "--out",
            out.path().to_str().unwrap(),
            "--iterations",
            "5",
            "--downscale",
            "4",
            "--backend",
            "cpu",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert!(out.path().join("gaussians.ply").is_file());
}
