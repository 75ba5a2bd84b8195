//! `x0 synth` produces BOP datasets whose annotations are right: every file loads with the
//! readers and round-trips, GT poses reproject onto the masks, depth agrees with the models,
//! declared symmetries map the models onto themselves, and the generator is deterministic.

mod common;

use common::*;
use nalgebra::Vector3;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use x0_bop::detections::read_detections;
use x0_bop::image::{Gray16Image, Mask, RgbImage};
use x0_bop::layout::{DatasetLayout, SceneLayout, Side};
use x0_bop::models::{Mesh, read_models_info};
use x0_bop::ply::Format;
use x0_bop::scene::*;
use x0_core::geom::{Pose, axis_angle};

type V3 = Vector3<f64>;

fn v3(p: &[f32; 3]) -> V3 {
    V3::new(p[0] as f64, p[1] as f64, p[2] as f64)
}

/// Distance from `p` to triangle (a, b, c) (Ericson, Real-Time Collision Detection 5.1.5).
fn point_triangle_distance(p: &V3, a: &V3, b: &V3, c: &V3) -> f64 {
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(&ap), ac.dot(&ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return ap.norm();
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(&bp), ac.dot(&bp));
    if d3 >= 0.0 && d4 <= d3 {
        return bp.norm();
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return (p - (a + ab * (d1 / (d1 - d3)))).norm();
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(&cp), ac.dot(&cp));
    if d6 >= 0.0 && d5 <= d6 {
        return cp.norm();
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return (p - (a + ac * (d2 / (d2 - d6)))).norm();
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return (p - (b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6))))).norm();
    }
    let denom = 1.0 / (va + vb + vc);
    (p - (a + ab * (vb * denom) + ac * (vc * denom))).norm()
}

fn distance_to_mesh(p: &V3, m: &Mesh) -> f64 {
    m.faces
        .iter()
        .map(|f| {
            point_triangle_distance(
                p,
                &v3(&m.vertices[f[0] as usize]),
                &v3(&m.vertices[f[1] as usize]),
                &v3(&m.vertices[f[2] as usize]),
            )
        })
        .fold(f64::INFINITY, f64::min)
}

/// The model's silhouette by projecting every triangle and filling it (pixel centres), with
/// no z-buffer: independent of the renderer.
fn projected_silhouette(m: &Mesh, pose: &Pose, k: &[f64; 9], w: u32, h: u32) -> Vec<bool> {
    let mut out = vec![false; (w * h) as usize];
    let proj: Vec<(f64, f64)> = m
        .vertices
        .iter()
        .map(|v| {
            let c = pose.apply(&v3(v));
            (k[0] * c.x / c.z + k[2], k[4] * c.y / c.z + k[5])
        })
        .collect();
    for f in &m.faces {
        let [a, b, c] = [
            proj[f[0] as usize],
            proj[f[1] as usize],
            proj[f[2] as usize],
        ];
        let area = (b.0 - a.0) * (c.1 - a.1) - (c.0 - a.0) * (b.1 - a.1);
        if area.abs() < 1e-12 {
            continue;
        }
        let x0 = a.0.min(b.0).min(c.0).floor().max(0.0) as i64;
        let x1 = (a.0.max(b.0).max(c.0).ceil() as i64).min(w as i64 - 1);
        let y0 = a.1.min(b.1).min(c.1).floor().max(0.0) as i64;
        let y1 = (a.1.max(b.1).max(c.1).ceil() as i64).min(h as i64 - 1);
        for y in y0..=y1 {
            for x in x0..=x1 {
                let p = (x as f64 + 0.5, y as f64 + 0.5);
                let e = |u: (f64, f64), v: (f64, f64)| {
                    ((v.0 - u.0) * (p.1 - u.1) - (v.1 - u.1) * (p.0 - u.0)) / area
                };
                if e(a, b) >= 0.0 && e(b, c) >= 0.0 && e(c, a) >= 0.0 {
                    out[(y * w as i64 + x) as usize] = true;
                }
            }
        }
    }
    out
}

fn iou(a: &[bool], b: &[bool]) -> f64 {
    let inter = a.iter().zip(b).filter(|(x, y)| **x && **y).count() as f64;
    let union = a.iter().zip(b).filter(|(x, y)| **x || **y).count() as f64;
    if union == 0.0 { 1.0 } else { inter / union }
}

fn eval_models(ds: &Path) -> BTreeMap<u32, Mesh> {
    let layout = DatasetLayout::new(ds);
    read_models_info(&layout.models_eval_dir().join("models_info.json"))
        .unwrap()
        .keys()
        .map(|&id| {
            (
                id,
                Mesh::read(&DatasetLayout::model_path(&layout.models_eval_dir(), id)).unwrap(),
            )
        })
        .collect()
}

#[test]
fn every_file_loads_with_the_readers() {
    let ds = small_dataset();
    let layout = DatasetLayout::new(&ds);
    let info = read_models_info(&layout.models_dir().join("models_info.json")).unwrap();
    let eval_info = read_models_info(&layout.models_eval_dir().join("models_info.json")).unwrap();
    assert_eq!(info.keys().collect::<Vec<_>>(), vec![&1, &2, &3, &4, &5]);
    for (id, i) in &eval_info {
        assert!(
            (50.0..=250.0).contains(&i.diameter),
            "object {id}: diameter {} mm is not object-sized",
            i.diameter
        );
        assert!(
            (i.diameter - info[id].diameter).abs() < 1e-3,
            "models and models_eval disagree on the diameter"
        );
        let m = Mesh::read(&DatasetLayout::model_path(&layout.models_dir(), *id)).unwrap();
        let tex = m.texture_file.as_ref().expect("textured model");
        RgbImage::read_png(&layout.models_dir().join(tex)).unwrap();
        assert!(m.uvs.is_some() && m.normals.is_some() && m.colors.is_some());
    }
    let kinds: Vec<bool> = eval_info
        .values()
        .map(|i| !i.symmetries_discrete.is_empty() || !i.symmetries_continuous.is_empty())
        .collect();
    assert!(
        kinds.contains(&true) && kinds.contains(&false),
        "some objects symmetric, some not"
    );
    assert!(
        eval_info
            .values()
            .any(|i| !i.symmetries_continuous.is_empty())
    );
    assert!(
        eval_info
            .values()
            .any(|i| !i.symmetries_discrete.is_empty())
    );

    let scenes = layout.scene_ids("test").unwrap();
    assert_eq!(scenes, vec![1, 2]);
    for &s in &scenes {
        let a = SceneAnnotations::load(&layout.scene_dir("test", s)).unwrap();
        let sl = SceneLayout::new(&a.dir);
        assert_eq!(a.gt.len(), 4);
        for (im, gts) in &a.gt {
            let cam = &a.camera[im];
            assert!(cam.cam_r_w2c.is_some() && cam.depth_scale == Some(0.1));
            let rgb = RgbImage::read_png(&sl.find_image("rgb", *im).unwrap()).unwrap();
            let d = Gray16Image::read_png(&sl.depth(*im)).unwrap();
            assert_eq!(
                (rgb.width, rgb.height, d.width, d.height),
                (320, 240, 320, 240)
            );
            assert!(gts.len() >= 2, "several objects per image");
            for g in 0..gts.len() {
                Mask::read_png(&sl.mask(*im, g)).unwrap();
                Mask::read_png(&sl.mask_visib(*im, g)).unwrap();
            }
        }
    }
    let t19 = read_targets_bop19(&layout.targets_bop19_path()).unwrap();
    let t24 = read_targets_bop24(&layout.targets_bop24_path()).unwrap();
    assert_eq!(t24.len(), 8);
    assert!(!t19.is_empty());
    let dets = read_detections(&x0_synth::default_detections_path(&ds).unwrap()).unwrap();
    assert!(dets.len() >= t19.len() / 2);
    for obj in info.keys() {
        for side in [Side::Up, Side::Down] {
            let s = StaticOnboarding::load(&layout, *obj, side).unwrap();
            assert_eq!(s.scene.gt.len(), 3);
        }
        let d = DynamicOnboarding::load(&layout, *obj).unwrap();
        assert_eq!((d.frames.len(), d.first_frame), (6, 0));
        assert_eq!(
            read_scene_gt(&d.dir.join("scene_gt.json")).unwrap().len(),
            1,
            "first frame only"
        );
    }
}

#[test]
fn every_file_type_round_trips() {
    let ds = small_dataset();
    let layout = DatasetLayout::new(&ds);
    let tmp = tempfile::tempdir().unwrap();
    let t = |n: &str| tmp.path().join(n);
    let sd = layout.scene_dir("test", 1);
    let sl = SceneLayout::new(&sd);
    let cam = read_scene_camera(&sl.scene_camera()).unwrap();
    write_scene_camera(&t("c.json"), &cam).unwrap();
    assert_eq!(read_scene_camera(&t("c.json")).unwrap(), cam);
    let gt = read_scene_gt(&sl.scene_gt()).unwrap();
    write_scene_gt(&t("g.json"), &gt).unwrap();
    assert_eq!(read_scene_gt(&t("g.json")).unwrap(), gt);
    let gi = read_scene_gt_info(&sl.scene_gt_info()).unwrap();
    write_scene_gt_info(&t("i.json"), &gi).unwrap();
    assert_eq!(read_scene_gt_info(&t("i.json")).unwrap(), gi);
    let mi = read_models_info(&layout.models_eval_dir().join("models_info.json")).unwrap();
    x0_bop::models::write_models_info(&t("m.json"), &mi).unwrap();
    assert_eq!(read_models_info(&t("m.json")).unwrap(), mi);
    let t19 = read_targets_bop19(&layout.targets_bop19_path()).unwrap();
    x0_bop::write_json(&t("t.json"), &t19).unwrap();
    assert_eq!(read_targets_bop19(&t("t.json")).unwrap(), t19);
    let dp = x0_synth::default_detections_path(&ds).unwrap();
    let dets = read_detections(&dp).unwrap();
    x0_bop::detections::write_detections(&t("d.json"), &dets).unwrap();
    assert_eq!(read_detections(&t("d.json")).unwrap(), dets);
    for id in mi.keys() {
        let m = Mesh::read(&DatasetLayout::model_path(&layout.models_dir(), *id)).unwrap();
        for fmt in [
            Format::Ascii,
            Format::BinaryLittleEndian,
            Format::BinaryBigEndian,
        ] {
            m.write(&t("m.ply"), fmt).unwrap();
            assert_eq!(Mesh::read(&t("m.ply")).unwrap(), m, "{fmt:?}");
        }
    }
    let m = Mask::read_png(&sl.mask_visib(0, 0)).unwrap();
    m.write_png(&t("m.png")).unwrap();
    assert_eq!(Mask::read_png(&t("m.png")).unwrap(), m);
    let d = Gray16Image::read_png(&sl.depth(0)).unwrap();
    d.write_png(&t("d.png")).unwrap();
    assert_eq!(Gray16Image::read_png(&t("d.png")).unwrap(), d);
    // Results CSV: from the GT, written, read back.
    let rows = x0_bop::gt_results::results_from_gt(
        &ds,
        "test",
        &layout.targets_bop19_path(),
        &Default::default(),
        0.5,
    )
    .unwrap();
    x0_bop::results::write_results(&t("m_x-test.csv"), &rows).unwrap();
    assert_eq!(
        x0_bop::results::read_results(&t("m_x-test.csv")).unwrap(),
        rows
    );
}

#[test]
fn gt_poses_reproject_onto_the_masks() {
    let ds = small_dataset();
    let layout = DatasetLayout::new(&ds);
    let models = eval_models(&ds);
    let mut checked_visib = 0;
    let mut checked_full = 0;
    for s in layout.scene_ids("test").unwrap() {
        let a = SceneAnnotations::load(&layout.scene_dir("test", s)).unwrap();
        let sl = SceneLayout::new(&a.dir);
        for (im, gts) in &a.gt {
            let k = camera_k(&sl.scene_camera(), &a.camera, *im).unwrap();
            for (g, e) in gts.iter().enumerate() {
                let info = &a.gt_info.as_ref().unwrap()[im][g];
                let sil = projected_silhouette(&models[&e.obj_id], &e.pose(), &k, 320, 240);
                let full = Mask::read_png(&sl.mask(*im, g)).unwrap();
                let visib = Mask::read_png(&sl.mask_visib(*im, g)).unwrap();
                assert_eq!(visib.count() as u64, info.px_count_visib);
                if full.count() > 200 {
                    let v = iou(&sil, &full.data);
                    assert!(v > 0.95, "scene {s} image {im} gt {g}: amodal mask IoU {v}");
                    checked_full += 1;
                }
                if info.visib_fract > 0.999 && info.px_count_visib > 200 {
                    let v = iou(&sil, &visib.data);
                    assert!(
                        v > 0.95,
                        "scene {s} image {im} gt {g}: unoccluded visible mask IoU {v}"
                    );
                    checked_visib += 1;
                }
                // The visible mask lies inside the full one.
                assert!(visib.data.iter().zip(&full.data).all(|(v, f)| !*v || *f));
            }
        }
    }
    assert!(
        checked_visib >= 5 && checked_full >= 10,
        "{checked_visib} {checked_full}"
    );
}

#[test]
fn occlusion_happens() {
    let ds = small_dataset();
    let layout = DatasetLayout::new(&ds);
    let mut occluded = 0;
    for s in layout.scene_ids("test").unwrap() {
        let a = SceneAnnotations::load(&layout.scene_dir("test", s)).unwrap();
        for infos in a.gt_info.unwrap().values() {
            occluded += infos
                .iter()
                .filter(|i| i.visib_fract < 0.95 && i.visib_fract > 0.0)
                .count();
        }
    }
    assert!(
        occluded > 0,
        "no partly occluded instance in the test scenes"
    );
}

#[test]
fn depth_agrees_with_the_models() {
    let ds = small_dataset();
    let layout = DatasetLayout::new(&ds);
    let models = eval_models(&ds);
    let a = SceneAnnotations::load(&layout.scene_dir("test", 2)).unwrap();
    let sl = SceneLayout::new(&a.dir);
    let mut n = 0;
    for (im, gts) in a.gt.iter().take(2) {
        let k = camera_k(&sl.scene_camera(), &a.camera, *im).unwrap();
        let scale = a.camera[im].depth_scale.unwrap();
        let depth = Gray16Image::read_png(&sl.depth(*im)).unwrap();
        for (g, e) in gts.iter().enumerate() {
            let visib = Mask::read_png(&sl.mask_visib(*im, g)).unwrap();
            let model_from_cam = e.pose().inverse();
            for (i, _) in visib
                .data
                .iter()
                .enumerate()
                .filter(|(_, v)| **v)
                .step_by(7)
            {
                let (u, v) = ((i as u32 % 320) as f64 + 0.5, (i as u32 / 320) as f64 + 0.5);
                let z = depth.data[i] as f64 * scale;
                assert!(z > 0.0, "visible object pixel without depth");
                let p_cam = V3::new((u - k[2]) / k[0] * z, (v - k[5]) / k[4] * z, z);
                let d = distance_to_mesh(&model_from_cam.apply(&p_cam), &models[&e.obj_id]);
                assert!(
                    d < 0.5,
                    "image {im} gt {g}: back-projected depth is {d} mm off the model"
                );
                n += 1;
            }
        }
    }
    assert!(n > 100);
}

#[test]
fn declared_symmetries_map_the_models_onto_themselves() {
    let ds = small_dataset();
    let layout = DatasetLayout::new(&ds);
    let info = read_models_info(&layout.models_eval_dir().join("models_info.json")).unwrap();
    let models = eval_models(&ds);
    let (mut n_disc, mut n_cont) = (0, 0);
    for (id, i) in &info {
        let m = &models[id];
        let verts: Vec<V3> = m.vertices.iter().map(v3).collect();
        for s in &i.symmetries_discrete {
            let t = Pose::from_row_major_4x4(s);
            for v in &verts {
                let p = t.apply(v);
                let nearest = verts
                    .iter()
                    .map(|w| (w - p).norm())
                    .fold(f64::INFINITY, f64::min);
                assert!(
                    nearest < 0.01,
                    "object {id}: a discrete symmetry moves a vertex {nearest} mm off the vertex set"
                );
            }
            n_disc += 1;
        }
        for c in &i.symmetries_continuous {
            let axis = V3::new(c.axis[0], c.axis[1], c.axis[2]);
            let o = V3::new(c.offset[0], c.offset[1], c.offset[2]);
            for deg in [13.0f64, 90.0, 187.0, 301.0] {
                let r = axis_angle(axis, deg.to_radians());
                for v in verts.iter().step_by(5) {
                    let p = r * (v - o) + o;
                    let d = distance_to_mesh(&p, m);
                    assert!(
                        d < 0.3,
                        "object {id}: rotating {deg} deg about the axis moves a vertex {d} mm off the surface"
                    );
                }
            }
            // The test can fail: a quarter turn about x is not a symmetry.
            let r = axis_angle(V3::x(), std::f64::consts::FRAC_PI_2);
            let worst = verts
                .iter()
                .map(|v| distance_to_mesh(&(r * v), m))
                .fold(0.0, f64::max);
            assert!(worst > 5.0, "object {id}: unexpectedly symmetric about x");
            n_cont += 1;
        }
    }
    assert!(n_disc >= 1 && n_cont >= 1);
}

fn tree_digest(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.file_name().unwrap() != "x0_synth.json"
                && p.file_name().unwrap() != "dataset_info.md"
            {
                out.insert(
                    p.strip_prefix(root).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    out
}

#[test]
fn same_seed_same_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let gen_ = |name: &str, seed: &str| {
        let out = tmp.path().join(name).join("same");
        let o = run(&[
            "synth",
            "--out",
            out.to_str().unwrap(),
            "--seed",
            seed,
            "--objects",
            "2",
            "--scenes",
            "1",
            "--images",
            "2",
            "--onboarding-images",
            "1",
            "--size",
            "96x72",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        tree_digest(&out)
    };
    let a = gen_("a", "5");
    let b = gen_("b", "5");
    let c = gen_("c", "6");
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (k, v) in &a {
        assert!(
            v == &b[k],
            "{} differs between two runs with the same seed",
            k.display()
        );
    }
    assert_ne!(a, c, "a different seed gives a different dataset");
}

#[test]
fn like_takes_the_registry_names_ids_and_size() {
    let ds = cached_dataset(
        "liketudl",
        &[
            "--like",
            "tudl",
            "--scenes",
            "1",
            "--images",
            "1",
            "--onboarding-images",
            "1",
        ],
    );
    let layout = DatasetLayout::new(&ds);
    assert_eq!(layout.name(), "tudl");
    let info = read_models_info(&layout.models_eval_dir().join("models_info.json")).unwrap();
    assert_eq!(info.keys().copied().collect::<Vec<_>>(), vec![1, 2, 3]);
    assert_eq!(layout.scene_ids("test").unwrap(), vec![1]);
    let d = Gray16Image::read_png(&SceneLayout::new(layout.scene_dir("test", 1)).depth(0)).unwrap();
    assert_eq!((d.width, d.height), (640, 480));
    let ycbv = tempfile::tempdir().unwrap();
    let o = run(&[
        "synth",
        "--out",
        ycbv.path().join("y").to_str().unwrap(),
        "--like",
        "ycbv",
        "--scenes",
        "13",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("ycbv has 12 test scenes"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn video_scenes_are_smooth_trajectories() {
    let ds = video_dataset();
    let a = SceneAnnotations::load(&DatasetLayout::new(&ds).scene_dir("test", 1)).unwrap();
    let poses: Vec<Pose> = a
        .camera
        .values()
        .map(|c| Pose::from_bop(&c.cam_r_w2c.unwrap(), &c.cam_t_w2c.unwrap()))
        .collect();
    for w in poses.windows(2) {
        let ang = x0_core::geom::rotation_angle_between(&w[0].r, &w[1].r).to_degrees();
        assert!(
            ang > 0.5 && ang < 6.0,
            "frame-to-frame camera rotation {ang} deg"
        );
    }
}

#[test]
fn noise_free_detections_are_the_visible_masks() {
    let ds = cached_dataset(
        "detclean",
        &[
            "--seed",
            "4",
            "--objects",
            "3",
            "--scenes",
            "1",
            "--images",
            "3",
            "--onboarding-images",
            "1",
            "--det-miss",
            "0",
            "--det-fp",
            "0",
            "--det-score-noise",
            "0",
            "--det-mask-noise",
            "0",
        ],
    );
    let layout = DatasetLayout::new(&ds);
    let dets = read_detections(&x0_synth::default_detections_path(&ds).unwrap()).unwrap();
    let a = SceneAnnotations::load(&layout.scene_dir("test", 1)).unwrap();
    let sl = SceneLayout::new(&a.dir);
    let mut expected = 0;
    for (im, gts) in &a.gt {
        for (g, e) in gts.iter().enumerate() {
            if a.gt_info.as_ref().unwrap()[im][g].visib_fract < 0.1 {
                continue;
            }
            expected += 1;
            let visib = Mask::read_png(&sl.mask_visib(*im, g)).unwrap();
            let found = dets
                .iter()
                .filter(|d| d.image_id == *im && d.category_id == e.obj_id)
                .any(|d| d.segmentation.as_ref().unwrap().decode().unwrap() == visib.data);
            assert!(
                found,
                "image {im} gt {g}: no detection with exactly the visible mask"
            );
        }
    }
    assert_eq!(dets.len(), expected, "no false positives, no misses");
}

#[test]
fn synth_refuses_to_overwrite_and_bad_options() {
    let ds = small_dataset();
    let o = run(&["synth", "--out", ds.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("already holds a dataset"),
        "{}",
        stderr(&o)
    );
    let tmp = tempfile::tempdir().unwrap();
    let o = run(&[
        "synth",
        "--out",
        tmp.path().join("bad_name").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("must not contain"), "{}", stderr(&o));
    let o = run(&[
        "synth",
        "--out",
        tmp.path().join("x").to_str().unwrap(),
        "--like",
        "nosuch",
    ]);
    assert!(stderr(&o).contains("registry"), "{}", stderr(&o));
    let o = run(&[
        "synth",
        "--out",
        tmp.path().join("x").to_str().unwrap(),
        "--size",
        "12by4",
    ]);
    assert_eq!(o.status.code(), Some(2));
}
