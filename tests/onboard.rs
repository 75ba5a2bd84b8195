//! Onboarding on `x0 synth` data: the visual hull from the static onboarding views against
//! the ground-truth masks of the test scenes (views the carving never saw).

mod common;

use x0_bop::image::Mask;
use x0_bop::layout::{DatasetLayout, SceneLayout};
use x0_bop::scene::{SceneAnnotations, camera_k};
use x0_onboard::hull::{self, View};

fn dataset() -> std::path::PathBuf {
    common::cached_dataset(
        "onboard21",
        &[
            "--seed",
            "21",
            "--objects",
            "3",
            "--scenes",
            "1",
            "--images",
            "3",
            "--onboarding-images",
            "12",
        ],
    )
}

#[test]
fn visual_hull_contains_the_object_and_stays_close_to_it() {
    let root = dataset();
    let layout = DatasetLayout::new(&root);
    let scene_dir = layout.scene_dir("test", layout.scene_ids("test").unwrap()[0]);
    let scene = SceneAnnotations::load(&scene_dir).unwrap();
    let sl = SceneLayout::new(&scene_dir);
    let mut checked = 0;
    for obj in 1..=3u32 {
        let views = hull::load_static_views(&layout, obj).unwrap();
        assert_eq!(views.len(), 24, "12 frames per side");
        let h = hull::carve(&views, 64);
        assert!(!h.centers.is_empty());
        for (im_id, insts) in &scene.gt {
            for (gt_id, g) in insts.iter().enumerate().filter(|(_, g)| g.obj_id == obj) {
                let k = camera_k(&sl.scene_camera(), &scene.camera, *im_id).unwrap();
                let gt = Mask::read_png(&sl.mask(*im_id, gt_id)).unwrap();
                if gt.count() < 200 {
                    continue;
                }
                let p = g.pose();
                let v = View {
                    k,
                    pose: x0_kernels::splat::Pose {
                        r: [0, 1, 2].map(|i| [0, 1, 2].map(|j| p.r[(i, j)])),
                        t: [p.t[0], p.t[1], p.t[2]],
                    },
                    width: gt.width,
                    height: gt.height,
                    rgb: vec![],
                    mask: vec![],
                    name: String::new(),
                };
                // Every occupied voxel as a disc of its circumscribed radius.
                let mut proj = vec![false; gt.data.len()];
                for c in &h.centers {
                    let Some((u, w, z)) = v.project(c) else {
                        continue;
                    };
                    let r = k[0] * h.voxel * 0.87 / z;
                    let (x0, x1) = ((u - r).floor().max(0.0) as i64, (u + r).ceil() as i64);
                    let (y0, y1) = ((w - r).floor().max(0.0) as i64, (w + r).ceil() as i64);
                    for y in y0..y1.min(gt.height as i64) {
                        for x in x0..x1.min(gt.width as i64) {
                            let (dx, dy) = (x as f64 + 0.5 - u, y as f64 + 0.5 - w);
                            if dx * dx + dy * dy <= r * r {
                                proj[(y * gt.width as i64 + x) as usize] = true;
                            }
                        }
                    }
                }
                let inter = proj
                    .iter()
                    .zip(&gt.data)
                    .filter(|(a, b)| **a && **b)
                    .count() as f64;
                let coverage = inter / gt.count() as f64;
                let precision = inter / proj.iter().filter(|&&a| a).count() as f64;
                eprintln!(
                    "object {obj} image {im_id}: coverage {coverage:.3} precision {precision:.3}"
                );
                assert!(
                    coverage > 0.97,
                    "object {obj} image {im_id}: hull covers {coverage:.3} of the GT mask"
                );
                assert!(
                    precision > 0.6,
                    "object {obj} image {im_id}: only {precision:.3} of the hull lies on the object"
                );
                checked += 1;
            }
        }
    }
    assert!(checked >= 3, "only {checked} test instances checked");
}

/// Static onboarding end to end on the CPU reference backend, at a CI-sized setting: the fit
/// improves on its start, generalises to held-out views, and its silhouette at test-scene
/// poses (never seen in training) matches the GT masks.
#[test]
fn static_onboarding_fits_a_model_that_matches_unseen_views() {
    use x0_onboard::fit::FitConfig;
    let root = dataset();
    let layout = DatasetLayout::new(&root);
    let engine = x0_kernels::engine::Engine::cpu("test");
    let out = tempfile::tempdir().unwrap();
    let cfg = FitConfig {
        iterations: 400,
        downscale: 2,
        densify_from: 100,
        densify_every: 100,
        ..Default::default()
    };
    let obj = 1;
    let all = x0_onboard::OnboardConfig {
        fit: cfg,
        ..Default::default()
    };
    let full = x0_onboard::onboard_static(
        &engine,
        &layout,
        obj,
        &all,
        out.path(),
        x0_onboard::Hooks::progress(&mut |_| true),
    )
    .unwrap();
    let report = &full.fit;
    eprintln!(
        "held-out PSNR {:.2} dB SSIM {:.4}, {} -> {} Gaussians, curve {:?}",
        report.heldout_psnr,
        report.heldout_ssim,
        report.gaussians_initial,
        report.gaussians_final,
        report
            .curve
            .iter()
            .map(|c| (c.iteration, (c.psnr * 10.0).round() / 10.0))
            .collect::<Vec<_>>()
    );
    assert_eq!(report.views_heldout, 3, "every 8th of 24 views held out");
    let first = report.curve.first().unwrap().psnr;
    let last = report.curve.last().unwrap().psnr;
    assert!(
        last > first + 3.0,
        "training PSNR went from {first:.2} to {last:.2} dB"
    );
    assert!(
        report.heldout_psnr > 27.0,
        "held-out PSNR {:.2} dB",
        report.heldout_psnr
    );
    // The artifacts: a standard 3DGS PLY and train.json.
    let g = x0_onboard::gsply::read(&out.path().join("gaussians.ply")).unwrap();
    assert_eq!(g.len(), report.gaussians_final);
    let tj: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.path().join("train.json")).unwrap()).unwrap();
    assert!(
        tj["curve"].as_array().unwrap().len() >= 8
            && tj["stage_ms"]["train"].as_f64().unwrap() > 0.0
    );
    // Silhouette IoU at the test scene's GT poses.
    let scene_dir = layout.scene_dir("test", layout.scene_ids("test").unwrap()[0]);
    let scene = SceneAnnotations::load(&scene_dir).unwrap();
    let sl = SceneLayout::new(&scene_dir);
    let mut ious = Vec::new();
    for (im_id, insts) in &scene.gt {
        for (gt_id, gi) in insts.iter().enumerate().filter(|(_, gi)| gi.obj_id == obj) {
            let k = camera_k(&sl.scene_camera(), &scene.camera, *im_id).unwrap();
            let mask = Mask::read_png(&sl.mask(*im_id, gt_id)).unwrap();
            let p = gi.pose();
            let pose = x0_kernels::splat::Pose {
                r: [0, 1, 2].map(|i| [0, 1, 2].map(|j| p.r[(i, j)])),
                t: [p.t[0], p.t[1], p.t[2]],
            };
            let cam = x0_kernels::splat::Camera {
                fx: k[0],
                fy: k[4],
                cx: k[2],
                cy: k[5],
                width: mask.width,
                height: mask.height,
                near: 1.0,
                far: 1e5,
            };
            let r = engine
                .render(
                    &x0_kernels::engine::Model::on_host(&g),
                    &cam,
                    &pose,
                    [0.0; 3],
                )
                .unwrap();
            let pred: Vec<bool> = r.alpha.iter().map(|&a| a > 0.5).collect();
            let inter = pred
                .iter()
                .zip(&mask.data)
                .filter(|(a, b)| **a && **b)
                .count() as f64;
            let union = pred
                .iter()
                .zip(&mask.data)
                .filter(|(a, b)| **a || **b)
                .count() as f64;
            ious.push(inter / union);
        }
    }
    eprintln!("silhouette IoU at test poses: {ious:?}");
    assert!(!ious.is_empty());
    assert!(ious.iter().all(|&i| i > 0.9), "IoU {ious:?}");
    // The feature bank's novelty score S at test-scene crops (never seen in onboarding): the
    // onboarded object's crops score lower (more familiar) than the other objects'.
    let bank = x0_onboard::bank::FeatureBank::read(&out.path().join("bank.x0fb")).unwrap();
    assert_eq!(bank.templates.len(), 42);
    let extractor = x0_onboard::bank::GradientColour {
        engine: &engine,
        stride: bank.stride,
    };
    let (mut own, mut other) = (Vec::new(), Vec::new());
    for (im_id, insts) in &scene.gt {
        let img = x0_bop::image::RgbImage::read(&sl.find_image("rgb", *im_id).unwrap()).unwrap();
        for (gt_id, gi) in insts.iter().enumerate() {
            let mask = Mask::read_png(&sl.mask_visib(*im_id, gt_id)).unwrap();
            if mask.count() < 400 {
                continue;
            }
            let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0, 0);
            for (i, _) in mask.data.iter().enumerate().filter(|(_, m)| **m) {
                let (x, y) = (i as u32 % mask.width, i as u32 / mask.width);
                (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
            }
            let bbox = [
                x0 as f64,
                y0 as f64,
                (x1 - x0 + 1) as f64,
                (y1 - y0 + 1) as f64,
            ];
            let (rgb, m, _) = x0_onboard::bank::crop_square(
                &img.data,
                &mask.data,
                img.width,
                img.height,
                bbox,
                bank.template_size,
                0.8,
            );
            use x0_onboard::bank::FeatureExtractor;
            let d = extractor
                .describe(
                    &x0_onboard::bank::Image {
                        width: bank.template_size,
                        height: bank.template_size,
                        rgb: &rgb,
                    },
                    &m,
                )
                .unwrap();
            let rows: Vec<f32> = d
                .valid
                .iter()
                .enumerate()
                .filter(|(_, v)| **v)
                .flat_map(|(i, _)| d.desc[i * bank.dim..(i + 1) * bank.dim].to_vec())
                .collect();
            let score = bank.gmm.mean_nll(&rows);
            if gi.obj_id == obj {
                own.push(score);
            } else {
                other.push(score);
            }
        }
    }
    eprintln!("novelty S of object {obj}'s crops {own:?}, of the others' {other:?}");
    assert!(!own.is_empty() && !other.is_empty());
    let worst_own = own.iter().cloned().fold(f64::MIN, f64::max);
    let best_other = other.iter().cloned().fold(f64::MAX, f64::min);
    assert!(worst_own < best_other, "S own {own:?} vs others {other:?}");
}
