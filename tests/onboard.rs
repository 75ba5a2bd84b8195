//! Onboarding on `x0 synth` data: the visual hull from the static onboarding views against
//! the ground-truth masks of the test scenes (views the carving never saw).

mod common;

use x0_jobs::bop::image::Mask;
use x0_jobs::bop::layout::{DatasetLayout, SceneLayout};
use x0_jobs::bop::scene::{SceneAnnotations, camera_k};
use x0_jobs::onboard::hull::{self, View};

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
