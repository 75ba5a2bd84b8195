//! `x0 synth`: real BOP-layout datasets generated from a seed — textured objects with declared
//! symmetries, cluttered test scenes with occlusion (RGB, 16-bit depth, amodal and visible
//! masks, GT and GT info, targets), default detections derived from the GT masks with noise,
//! and BOP-H3 onboarding folders (static up/down with poses, dynamic with the first pose only).
//! Deterministic for a given seed; views render in parallel.

#![forbid(unsafe_code)]

pub mod objects;

use indicatif::ProgressBar;
use nalgebra::{Matrix3, Vector3};
use objects::{ObjectKind, SynthObject};
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;
use x0_bop::detections::{Detection, Rle, write_detections};
use x0_bop::image::{Gray16Image, Mask, RgbImage};
use x0_bop::layout::{DatasetLayout, SceneLayout, Side};
use x0_bop::models::{ModelsInfo, write_models_info};
use x0_bop::ply::Format;
use x0_bop::registry;
use x0_bop::results::ResultFileName;
use x0_bop::scene::{
    CameraEntry, GtEntry, GtInfo, SceneCamera, SceneGt, SceneGtInfo, TargetBop19, TargetBop24,
    write_scene_camera, write_scene_gt, write_scene_gt_info,
};
use x0_bop::{BopError, write_json};
use x0_core::geom::{Pose, axis_angle, look_at, random_rotation};
use x0_core::rng::Rng;
use x0_render::{Camera, DrawItem, RenderOptions, Texture, render};

type V3 = Vector3<f64>;

#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    #[error(transparent)]
    Bop(#[from] BopError),
    #[error("{0}")]
    Config(String),
}

/// What to generate. `Default` is the small, fast dataset of the README's demo.
#[derive(Clone, Debug, Serialize)]
pub struct SynthConfig {
    /// The dataset folder to create (its name is the dataset name unless `like` is set).
    pub out: PathBuf,
    /// Take name, object ids, test scene ids and image size from the toolkit's registry.
    pub like: Option<String>,
    pub objects: Option<usize>,
    pub scenes: usize,
    pub images: usize,
    pub size: Option<(u32, u32)>,
    pub seed: u64,
    /// Scenes as smooth camera trajectories (for the temporal block).
    pub video: bool,
    /// Frames per static onboarding side; dynamic onboarding gets twice as many.
    pub onboarding_images: usize,
    /// Onboarding image size; default: the test size, scaled down to at most 640 wide.
    pub onboarding_size: Option<(u32, u32)>,
    /// Probability that a visible GT instance is missed by the default detector.
    pub det_miss: f64,
    /// Expected false positives per image.
    pub det_false_positives: f64,
    /// Standard deviation of the Gaussian noise added to detection scores.
    pub det_score_noise: f64,
    /// Largest mask boundary perturbation (pixels of dilation or erosion).
    pub det_mask_noise_px: u32,
    /// Depth PNG units: mm per raw value.
    pub depth_scale: f64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            out: PathBuf::from("synth"),
            like: None,
            objects: None,
            scenes: 2,
            images: 5,
            size: None,
            seed: 0,
            video: false,
            onboarding_images: 24,
            onboarding_size: None,
            det_miss: 0.05,
            det_false_positives: 0.3,
            det_score_noise: 0.1,
            det_mask_noise_px: 1,
            depth_scale: 0.1,
        }
    }
}

/// What was written.
#[derive(Clone, Debug, Serialize)]
pub struct SynthSummary {
    pub root: PathBuf,
    pub name: String,
    pub obj_ids: Vec<u32>,
    pub object_kinds: Vec<String>,
    pub scene_ids: Vec<u32>,
    pub test_images: usize,
    pub onboarding_images: usize,
    pub image_size: (u32, u32),
    pub seconds: f64,
}

/// The dataset-level choices derived from the config.
struct Plan {
    name: String,
    obj_ids: Vec<u32>,
    scene_ids: Vec<u32>,
    size: (u32, u32),
    onb_size: (u32, u32),
}

fn resolve(cfg: &SynthConfig) -> Result<Plan, SynthError> {
    let (name, obj_ids, scene_ids, size) = match &cfg.like {
        Some(like) => {
            let reg = registry::lookup(like).ok_or_else(|| {
                SynthError::Config(format!(
                    "--like {like:?}: not a single-sensor dataset of the toolkit's registry; use one of lm, lmo, tless, tudl, tyol, ruapc, icmi, icbin, itodd, hb, hbs, ycbv, hope, hopev2, handal"
                ))
            })?;
            let mut obj_ids = reg.obj_ids.clone();
            if let Some(n) = cfg.objects {
                if n == 0 || n > obj_ids.len() {
                    return Err(SynthError::Config(format!(
                        "--objects {n}: {like} has {} objects",
                        obj_ids.len()
                    )));
                }
                if n < obj_ids.len() {
                    tracing::warn!(
                        "--objects {n} with --like {like}: the official toolkit needs all {} objects of {like}",
                        obj_ids.len()
                    );
                }
                obj_ids.truncate(n);
            }
            if cfg.scenes == 0 || cfg.scenes > reg.test_scene_ids.len() {
                return Err(SynthError::Config(format!(
                    "--scenes {}: {like} has {} test scenes ({:?})",
                    cfg.scenes,
                    reg.test_scene_ids.len(),
                    reg.test_scene_ids
                )));
            }
            let scene_ids = reg.test_scene_ids[..cfg.scenes].to_vec();
            let size = cfg.size.unwrap_or(reg.im_size);
            if size != reg.im_size {
                tracing::warn!(
                    "--size differs from {like}'s registry size {:?}; the toolkit normalises MSPD by the registry width",
                    reg.im_size
                );
            }
            (like.clone(), obj_ids, scene_ids, size)
        }
        None => {
            let name = cfg
                .out
                .file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "synth".into());
            let n = cfg.objects.unwrap_or(3);
            if n == 0 {
                return Err(SynthError::Config("--objects must be at least 1".into()));
            }
            if cfg.scenes == 0 {
                return Err(SynthError::Config("--scenes must be at least 1".into()));
            }
            (
                (name),
                (1..=n as u32).collect(),
                (1..=cfg.scenes as u32).collect(),
                cfg.size.unwrap_or((320, 240)),
            )
        }
    };
    if name.contains(['_', '-', '.']) {
        return Err(SynthError::Config(format!(
            "dataset name {name:?} (the --out folder name) must not contain `_`, `-` or `.`: BOP result file names could not name it"
        )));
    }
    if cfg.images == 0 {
        return Err(SynthError::Config("--images must be at least 1".into()));
    }
    if size.0 < 32 || size.1 < 32 {
        return Err(SynthError::Config(format!(
            "--size {}x{}: at least 32x32",
            size.0, size.1
        )));
    }
    let onb_size = cfg.onboarding_size.unwrap_or(if size.0 <= 640 {
        size
    } else {
        (
            640,
            ((size.1 as f64 * 640.0 / size.0 as f64).round() as u32).max(32),
        )
    });
    Ok(Plan {
        name,
        obj_ids,
        scene_ids,
        size,
        onb_size,
    })
}

fn intrinsics(size: (u32, u32)) -> Camera {
    let f = 0.9 * size.0 as f64;
    Camera {
        fx: f,
        fy: f,
        cx: size.0 as f64 / 2.0 + 0.37,
        cy: size.1 as f64 / 2.0 - 0.21,
        width: size.0,
        height: size.1,
    }
}

/// The table plane (world z = 0) with a tiled procedural texture.
fn table(rng: &mut Rng) -> (x0_bop::models::Mesh, Texture) {
    let s = 1500.0f32;
    let mesh = x0_bop::models::Mesh {
        vertices: vec![[-s, -s, 0.0], [s, -s, 0.0], [s, s, 0.0], [-s, s, 0.0]],
        uvs: Some(vec![[0.0, 0.0], [12.0, 0.0], [12.0, 12.0], [0.0, 12.0]]),
        faces: vec![[0, 1, 2], [0, 2, 3]],
        ..Default::default()
    };
    let n = 256u32;
    let seed = rng.next_u64();
    let base = [
        rng.range(0.35, 0.6),
        rng.range(0.3, 0.5),
        rng.range(0.25, 0.45),
    ];
    let mut data = Vec::with_capacity((n * n * 3) as usize);
    for y in 0..n {
        for x in 0..n {
            // Tileable: noise on a torus.
            let (a, b) = (
                x as f64 / n as f64 * std::f64::consts::TAU,
                y as f64 / n as f64 * std::f64::consts::TAU,
            );
            let p = V3::new(a.cos() * 3.0, a.sin() * 3.0, b.cos() * 3.0 + b.sin() * 7.0);
            let q = V3::new(b.cos() * 9.0, b.sin() * 9.0, a.cos() * 5.0);
            let v = 0.6 * noise01(seed, &p) + 0.4 * noise01(seed ^ 7, &q);
            for c in base {
                data.push(((c * (0.6 + 0.8 * v)).clamp(0.0, 1.0) * 255.0) as u8);
            }
        }
    }
    (
        mesh,
        Texture {
            width: n,
            height: n,
            data,
        },
    )
}

fn noise01(seed: u64, p: &V3) -> f64 {
    // Cheap smooth noise for the background (sum of sines with hashed phases).
    let mut r = Rng::new(seed);
    let mut acc = 0.0;
    for _ in 0..6 {
        let d = V3::new(r.normal(), r.normal(), r.normal());
        acc += (p.dot(&d) + r.f64() * std::f64::consts::TAU).sin();
    }
    (acc / 6.0 * 0.5 + 0.5).clamp(0.0, 1.0)
}

/// One object instance placed in a scene.
#[derive(Clone, Debug)]
struct Instance {
    obj: usize,
    world_from_model: Pose,
}

/// One image to render.
#[derive(Clone, Debug)]
struct View {
    dir: PathBuf,
    im_id: u32,
    cam: Camera,
    cam_from_world: Pose,
    instances: Vec<Instance>,
    with_table: bool,
    /// Test views produce default detections; this is their scene id.
    detections_scene: Option<u32>,
    seed: u64,
}

/// What one rendered view contributes to its scene's JSON files.
struct ViewResult {
    dir: PathBuf,
    im_id: u32,
    camera: CameraEntry,
    gt: Vec<GtEntry>,
    gt_info: Vec<GtInfo>,
    detections: Vec<Detection>,
}

fn lowest_z(obj: &SynthObject, r: &Matrix3<f64>) -> f64 {
    obj.eval
        .vertices
        .iter()
        .map(|v| (r * V3::new(v[0] as f64, v[1] as f64, v[2] as f64)).z)
        .fold(f64::INFINITY, f64::min)
}

fn place_scene(objs: &[SynthObject], rng: &mut Rng) -> Vec<Instance> {
    let n = objs.len();
    let k = if n <= 2 {
        n
    } else {
        rng.int(2.min(n as i64), n as i64) as usize
    };
    let mut pick: Vec<usize> = (0..n).collect();
    rng.shuffle(&mut pick);
    pick.truncate(k);
    if rng.chance(0.3) {
        let dup = pick[rng.int(0, pick.len() as i64 - 1) as usize];
        pick.push(dup);
    }
    let radii: Vec<f64> = pick
        .iter()
        .map(|&o| objs[o].eval_info.diameter / 2.0)
        .collect();
    let mean_r = radii.iter().sum::<f64>() / radii.len() as f64;
    let mut spread = mean_r * (pick.len() as f64).sqrt() * 1.1 + 10.0;
    let mut centres: Vec<(f64, f64)> = Vec::new();
    'retry: loop {
        centres.clear();
        for i in 0..pick.len() {
            let mut ok = false;
            for _ in 0..200 {
                let (a, rr) = (rng.f64() * std::f64::consts::TAU, spread * rng.f64().sqrt());
                let c = (rr * a.cos(), rr * a.sin());
                if centres.iter().enumerate().all(|(j, d)| {
                    ((c.0 - d.0).powi(2) + (c.1 - d.1).powi(2)).sqrt()
                        >= 0.95 * (radii[i] + radii[j])
                }) {
                    centres.push(c);
                    ok = true;
                    break;
                }
            }
            if !ok {
                spread *= 1.15;
                continue 'retry;
            }
        }
        break;
    }
    pick.iter()
        .zip(&centres)
        .map(|(&o, c)| {
            let r = random_rotation(rng);
            let z = -lowest_z(&objs[o], &r);
            Instance {
                obj: o,
                world_from_model: Pose::new(r, V3::new(c.0, c.1, z)),
            }
        })
        .collect()
}

fn scene_extent(objs: &[SynthObject], inst: &[Instance]) -> (V3, f64) {
    let mut c = V3::zeros();
    for i in inst {
        c += i.world_from_model.t;
    }
    c /= inst.len() as f64;
    let rho = inst
        .iter()
        .map(|i| (i.world_from_model.t - c).norm() + objs[i.obj].eval_info.diameter / 2.0)
        .fold(0.0, f64::max);
    (c, rho)
}

fn camera_on_sphere(target: V3, dist: f64, azimuth: f64, elevation: f64) -> Pose {
    let eye = target
        + V3::new(
            elevation.cos() * azimuth.cos(),
            elevation.cos() * azimuth.sin(),
            elevation.sin(),
        ) * dist;
    look_at(eye, target, V3::z())
}

/// Generate the dataset described by `cfg` into `cfg.out`.
pub fn generate_dataset(
    cfg: &SynthConfig,
    progress: &ProgressBar,
) -> Result<SynthSummary, SynthError> {
    let start = Instant::now();
    let plan = resolve(cfg)?;
    let layout = DatasetLayout::new(&cfg.out);
    if layout.root.join("test").exists() || layout.models_dir().exists() {
        return Err(SynthError::Config(format!(
            "{} already holds a dataset; choose a new --out folder (nothing was changed)",
            layout.root.display()
        )));
    }
    let base = Rng::new(cfg.seed);

    // Objects.
    progress.set_message("objects");
    let objs: Vec<SynthObject> = plan
        .obj_ids
        .par_iter()
        .enumerate()
        .map(|(i, &obj_id)| {
            let mut rng = base.fork(1_000_000 + obj_id as u64);
            let kind = ObjectKind::for_index(i, &mut rng);
            objects::generate(obj_id, kind, &mut rng)
        })
        .collect();
    write_models(&layout, &objs)?;

    let (table_mesh, table_tex) = table(&mut base.fork(42));
    let test_cam = intrinsics(plan.size);
    let onb_cam = intrinsics(plan.onb_size);

    // Views: test scenes, then onboarding.
    let mut views = Vec::new();
    for &scene_id in &plan.scene_ids {
        let mut rng = base.fork(2_000_000 + scene_id as u64);
        let instances = place_scene(&objs, &mut rng);
        let (centre, rho) = scene_extent(&objs, &instances);
        let target = centre + V3::new(0.0, 0.0, 20.0);
        let dist0 = rho * test_cam.fx / (0.42 * plan.size.0.min(plan.size.1) as f64);
        let az0 = rng.f64() * std::f64::consts::TAU;
        for k in 0..cfg.images {
            let (az, el, dist, tgt) = if cfg.video {
                let t = k as f64;
                (
                    az0 + t * 2.5f64.to_radians(),
                    (40.0 + 10.0 * (t * 0.15).sin()).to_radians(),
                    dist0 * (1.0 + 0.05 * (t * 0.1).sin()),
                    target + V3::new(5.0 * (t * 0.2).sin(), 5.0 * (t * 0.13).cos(), 0.0),
                )
            } else {
                (
                    rng.f64() * std::f64::consts::TAU,
                    rng.range(25.0, 65.0).to_radians(),
                    dist0 * rng.range(0.9, 1.15),
                    target + V3::new(rng.normal() * 8.0, rng.normal() * 8.0, 0.0),
                )
            };
            views.push(View {
                dir: layout.scene_dir("test", scene_id),
                im_id: k as u32,
                cam: test_cam,
                cam_from_world: camera_on_sphere(tgt, dist, az, el),
                instances: instances.clone(),
                with_table: true,
                detections_scene: Some(scene_id),
                seed: rng.next_u64(),
            });
        }
    }
    let n_test = views.len();
    for (oi, obj) in objs.iter().enumerate() {
        let mut rng = base.fork(3_000_000 + obj.obj_id as u64);
        let d = obj.eval_info.diameter;
        let dist = (d / 2.0) * onb_cam.fx / (0.36 * plan.onb_size.0.min(plan.onb_size.1) as f64);
        for side in [Side::Up, Side::Down] {
            let r = match side {
                Side::Up => Matrix3::identity(),
                Side::Down => axis_angle(V3::x(), std::f64::consts::PI),
            };
            let pose = Pose::new(r, V3::new(0.0, 0.0, -lowest_z(obj, &r)));
            let centre = pose.apply(&V3::zeros());
            for k in 0..cfg.onboarding_images {
                let az = std::f64::consts::TAU * k as f64 / cfg.onboarding_images as f64
                    + rng.normal() * 0.05;
                let el = if k % 2 == 0 { 22.0 } else { 52.0 } + rng.normal() * 3.0;
                views.push(View {
                    dir: layout.onboarding_static_dir(obj.obj_id, side),
                    im_id: k as u32,
                    cam: onb_cam,
                    cam_from_world: camera_on_sphere(
                        centre,
                        dist * rng.range(0.95, 1.05),
                        az,
                        el.to_radians(),
                    ),
                    instances: vec![Instance {
                        obj: oi,
                        world_from_model: pose,
                    }],
                    with_table: true,
                    detections_scene: None,
                    seed: rng.next_u64(),
                });
            }
        }
        // Dynamic: the camera is the world frame; the object turns in front of it.
        let n_dyn = 2 * cfg.onboarding_images;
        let r0 = random_rotation(&mut rng);
        let axis = V3::new(rng.normal() * 0.3, 1.0, rng.normal() * 0.3).normalize();
        for k in 0..n_dyn {
            let t = k as f64 / n_dyn as f64;
            let r = axis_angle(axis, t * std::f64::consts::TAU)
                * axis_angle(V3::x(), 0.5 * (t * std::f64::consts::TAU * 2.0).sin())
                * r0;
            let tr = V3::new(
                10.0 * (t * 6.0).sin(),
                8.0 * (t * 4.0).cos(),
                dist * (1.0 + 0.03 * (t * 5.0).sin()),
            );
            views.push(View {
                dir: layout.onboarding_dynamic_dir(obj.obj_id),
                im_id: k as u32,
                cam: onb_cam,
                cam_from_world: Pose::identity(),
                instances: vec![Instance {
                    obj: oi,
                    world_from_model: Pose::new(r, tr),
                }],
                with_table: false,
                detections_scene: None,
                seed: rng.next_u64(),
            });
        }
    }

    progress.set_length(views.len() as u64);
    progress.set_message("views");
    let results: Vec<ViewResult> = views
        .par_iter()
        .map(|v| {
            let r = render_view(v, &objs, &table_mesh, &table_tex, cfg);
            progress.inc(1);
            r
        })
        .collect::<Result<_, _>>()?;

    // Per-folder JSON files.
    let mut by_dir: BTreeMap<PathBuf, Vec<&ViewResult>> = BTreeMap::new();
    for r in &results {
        by_dir.entry(r.dir.clone()).or_default().push(r);
    }
    let mut targets19 = Vec::new();
    let mut targets24 = Vec::new();
    let mut detections = Vec::new();
    for (dir, rs) in &by_dir {
        let sl = SceneLayout::new(dir);
        let dynamic = dir
            .parent()
            .is_some_and(|p| p.ends_with("onboarding_dynamic"));
        let cams: SceneCamera = rs.iter().map(|r| (r.im_id, r.camera.clone())).collect();
        let gt_all: SceneGt = rs.iter().map(|r| (r.im_id, r.gt.clone())).collect();
        let info: SceneGtInfo = rs.iter().map(|r| (r.im_id, r.gt_info.clone())).collect();
        write_scene_camera(&sl.scene_camera(), &cams)?;
        if dynamic {
            // The first frame's pose only, as in BOP-H3; all frames in a side file for checks.
            let first: SceneGt = gt_all
                .iter()
                .take(1)
                .map(|(k, v)| (*k, v.clone()))
                .collect();
            write_scene_gt(&sl.scene_gt(), &first)?;
            write_scene_gt(&dir.join("x0_synth_gt_all_frames.json"), &gt_all)?;
        } else {
            write_scene_gt(&sl.scene_gt(), &gt_all)?;
            write_scene_gt_info(&sl.scene_gt_info(), &info)?;
        }
        for r in rs {
            detections.extend(r.detections.iter().cloned());
        }
        if let Some(scene_id) = rs.first().and_then(|r| {
            views
                .iter()
                .find(|v| v.dir == r.dir)
                .and_then(|v| v.detections_scene)
        }) {
            for r in rs {
                targets24.push(TargetBop24 {
                    im_id: r.im_id,
                    scene_id,
                });
                let mut per_obj: BTreeMap<u32, u32> = BTreeMap::new();
                for (g, i) in r.gt.iter().zip(&r.gt_info) {
                    if i.visib_fract >= 0.1 {
                        *per_obj.entry(g.obj_id).or_default() += 1;
                    }
                }
                for (obj_id, n) in per_obj {
                    targets19.push(TargetBop19 {
                        im_id: r.im_id,
                        inst_count: n,
                        obj_id,
                        scene_id,
                    });
                }
            }
        }
    }
    targets19.sort_by_key(|t| (t.scene_id, t.im_id, t.obj_id));
    targets24.sort_by_key(|t| (t.scene_id, t.im_id));
    write_json(&layout.targets_bop19_path(), &targets19)?;
    write_json(&layout.targets_bop24_path(), &targets24)?;
    let det_name = ResultFileName::format("x0synth-gtnoise", &plan.name, "test", None)
        .replace(".csv", ".json");
    write_detections(&layout.default_detections_dir().join(det_name), &detections)?;

    // Dataset-level files.
    write_json(
        &layout.root.join("camera.json"),
        &serde_json::json!({
            "cx": test_cam.cx, "cy": test_cam.cy, "fx": test_cam.fx, "fy": test_cam.fy,
            "width": test_cam.width, "height": test_cam.height, "depth_scale": cfg.depth_scale,
        }),
    )?;
    let summary = SynthSummary {
        root: layout.root.clone(),
        name: plan.name.clone(),
        obj_ids: plan.obj_ids.clone(),
        object_kinds: objs.iter().map(|o| o.kind.name()).collect(),
        scene_ids: plan.scene_ids.clone(),
        test_images: n_test,
        onboarding_images: results.len() - n_test,
        image_size: plan.size,
        seconds: start.elapsed().as_secs_f64(),
    };
    write_json(
        &layout.root.join("x0_synth.json"),
        &serde_json::json!({ "config": cfg, "summary": summary }),
    )?;
    let info_md = format!(
        "# {name}\n\nSynthetic BOP dataset generated by `x0 synth` (seed {seed}).\n\n- objects: {objs:?} ({kinds})\n- test scenes: {scenes:?}, {imgs} images each, {w}x{h}{video}\n- depth: 16-bit PNG, depth_scale {ds} (mm per unit)\n- onboarding_static: {onb} frames per side (up, down), poses on every frame\n- onboarding_dynamic: {dyn_} frames, pose of the first frame only (all frames in x0_synth_gt_all_frames.json)\n- default detections: default_detections/, from GT visible masks with noise (miss {miss}, false positives {fp}/image)\n",
        name = plan.name,
        seed = cfg.seed,
        objs = plan.obj_ids,
        kinds = summary.object_kinds.join(", "),
        scenes = plan.scene_ids,
        imgs = cfg.images,
        w = plan.size.0,
        h = plan.size.1,
        video = if cfg.video {
            " (video trajectories)"
        } else {
            ""
        },
        ds = cfg.depth_scale,
        onb = cfg.onboarding_images,
        dyn_ = 2 * cfg.onboarding_images,
        miss = cfg.det_miss,
        fp = cfg.det_false_positives,
    );
    x0_core::fsutil::atomic_write(&layout.root.join("dataset_info.md"), info_md.as_bytes())
        .map_err(|e| BopError::io(&layout.root, e))?;
    progress.finish_and_clear();
    Ok(SynthSummary {
        seconds: start.elapsed().as_secs_f64(),
        ..summary
    })
}

fn write_models(layout: &DatasetLayout, objs: &[SynthObject]) -> Result<(), SynthError> {
    let models = layout.models_dir();
    let models_eval = layout.models_eval_dir();
    let mut info = ModelsInfo::new();
    let mut eval_info = ModelsInfo::new();
    for o in objs {
        o.model.write(
            &DatasetLayout::model_path(&models, o.obj_id),
            Format::BinaryLittleEndian,
        )?;
        let tex = RgbImage {
            width: o.texture.width,
            height: o.texture.height,
            data: o.texture.data.clone(),
        };
        tex.write_png(
            &models.join(
                o.model
                    .texture_file
                    .as_deref()
                    .expect("synthetic models are textured"),
            ),
        )?;
        o.eval.write(
            &DatasetLayout::model_path(&models_eval, o.obj_id),
            Format::BinaryLittleEndian,
        )?;
        info.insert(o.obj_id, o.info.clone());
        eval_info.insert(o.obj_id, o.eval_info.clone());
    }
    write_models_info(&models.join("models_info.json"), &info)?;
    write_models_info(&models_eval.join("models_info.json"), &eval_info)?;
    Ok(())
}

/// Box `[x, y, w, h]` with w = x_max − x_min (no +1), as `misc.calc_2d_bbox`; -1s when empty.
fn bbox_no_plus_one(mask: &[bool], width: u32, offset: (i64, i64)) -> [i64; 4] {
    let (mut x0, mut y0, mut x1, mut y1) = (i64::MAX, i64::MAX, i64::MIN, i64::MIN);
    for (i, &m) in mask.iter().enumerate() {
        if m {
            let (x, y) = ((i as u32 % width) as i64, (i as u32 / width) as i64);
            x0 = x0.min(x);
            y0 = y0.min(y);
            x1 = x1.max(x);
            y1 = y1.max(y);
        }
    }
    if x0 == i64::MAX {
        return [-1, -1, -1, -1];
    }
    [x0 - offset.0, y0 - offset.1, x1 - x0, y1 - y0]
}

fn render_view(
    v: &View,
    objs: &[SynthObject],
    table_mesh: &x0_bop::models::Mesh,
    table_tex: &Texture,
    cfg: &SynthConfig,
) -> Result<ViewResult, SynthError> {
    let mut rng = Rng::new(v.seed);
    let (w, h) = (v.cam.width, v.cam.height);
    let mut items = Vec::new();
    if v.with_table {
        items.push(DrawItem {
            mesh: table_mesh,
            texture: Some(table_tex),
            cam_from_model: v.cam_from_world,
            id: -1,
        });
    }
    let poses: Vec<Pose> = v
        .instances
        .iter()
        .map(|i| v.cam_from_world.compose(&i.world_from_model))
        .collect();
    for (gt_id, (inst, pose)) in v.instances.iter().zip(&poses).enumerate() {
        let o = &objs[inst.obj];
        items.push(DrawItem {
            mesh: &o.model,
            texture: Some(&o.texture),
            cam_from_model: *pose,
            id: gt_id as i32,
        });
    }
    let opts = RenderOptions {
        background: [0.22, 0.23, 0.25],
        ..Default::default()
    };
    let frame = render(&v.cam, &items, &opts);
    let sl = SceneLayout::new(&v.dir);

    // RGB with mild sensor noise.
    let col = frame.color.as_ref().expect("colour requested");
    let mut rgb = RgbImage::new(w, h);
    for (i, c) in col.iter().enumerate() {
        for (k, ck) in c.iter().enumerate() {
            rgb.data[i * 3 + k] = (ck * 255.0 + rng.normal() as f32 * 1.5)
                .round()
                .clamp(0.0, 255.0) as u8;
        }
    }
    rgb.write_png(&sl.rgb(v.im_id))?;
    let depth = Gray16Image {
        width: w,
        height: h,
        data: frame
            .depth
            .iter()
            .map(|&z| {
                let raw = (z as f64 / cfg.depth_scale).round();
                if z > 0.0 && raw <= 65535.0 {
                    raw as u16
                } else {
                    0
                }
            })
            .collect(),
    };
    depth.write_png(&sl.depth(v.im_id))?;

    let mut gt = Vec::new();
    let mut gt_info = Vec::new();
    let mut dets = Vec::new();
    // (obj_id, score, mask) of every detection of this view: GT-derived, then false positives.
    let mut candidates: Vec<(u32, f64, Vec<bool>)> = Vec::new();
    let pad_cam = v.cam.padded(w, h);
    let det_time = 0.05;
    for (gt_id, (inst, pose)) in v.instances.iter().zip(&poses).enumerate() {
        let o = &objs[inst.obj];
        gt.push(GtEntry::new(o.obj_id, pose));
        let solo = render(
            &pad_cam,
            &[DrawItem {
                mesh: &o.eval,
                texture: None,
                cam_from_model: *pose,
                id: 0,
            }],
            &RenderOptions {
                color: false,
                ..Default::default()
            },
        );
        let canvas: Vec<bool> = solo.id.iter().map(|&i| i == 0).collect();
        let px_all = canvas.iter().filter(|&&b| b).count() as u64;
        let mut full = vec![false; (w * h) as usize];
        for y in 0..h {
            for x in 0..w {
                full[(y * w + x) as usize] = canvas[((y + h) * pad_cam.width + x + w) as usize];
            }
        }
        let visib: Vec<bool> = frame.id.iter().map(|&i| i == gt_id as i32).collect();
        let px_visib = visib.iter().filter(|&&b| b).count() as u64;
        let px_valid = full
            .iter()
            .zip(&depth.data)
            .filter(|(m, d)| **m && **d > 0)
            .count() as u64;
        let bbox_visib = bbox_no_plus_one(&visib, w, (0, 0));
        let bbox_obj = if px_visib == 0 {
            [-1; 4]
        } else {
            bbox_no_plus_one(&canvas, pad_cam.width, (w as i64, h as i64))
        };
        let visib_fract = if px_all == 0 {
            0.0
        } else {
            px_visib as f64 / px_all as f64
        };
        gt_info.push(GtInfo {
            bbox_obj,
            bbox_visib,
            px_count_all: px_all,
            px_count_valid: Some(px_valid),
            px_count_visib: px_visib,
            visib_fract,
        });
        Mask {
            width: w,
            height: h,
            data: full,
        }
        .write_png(&sl.mask(v.im_id, gt_id))?;
        Mask {
            width: w,
            height: h,
            data: visib.clone(),
        }
        .write_png(&sl.mask_visib(v.im_id, gt_id))?;

        if v.detections_scene.is_some() && visib_fract >= 0.1 && !rng.chance(cfg.det_miss) {
            let k = if cfg.det_mask_noise_px == 0 {
                0
            } else {
                rng.int(
                    -(cfg.det_mask_noise_px as i64),
                    cfg.det_mask_noise_px as i64,
                )
            };
            let m = morph(&visib, w, h, k);
            let score =
                (0.55 + 0.4 * visib_fract + cfg.det_score_noise * rng.normal()).clamp(0.01, 1.0);
            candidates.push((o.obj_id, score, m));
        }
    }
    if let Some(scene_id) = v.detections_scene {
        // False positives: ellipses of a typical object size, with a random object id.
        // Poisson count (Knuth).
        let mut n_fp = 0;
        let limit = (-cfg.det_false_positives).exp();
        let mut p = rng.f64();
        while p > limit && n_fp < 20 {
            n_fp += 1;
            p *= rng.f64();
        }
        for _ in 0..n_fp {
            let o = &objs[rng.int(0, objs.len() as i64 - 1) as usize];
            let rpx = (o.eval_info.diameter / 2.0 * v.cam.fx
                / v.cam_from_world.apply(&V3::zeros()).norm().max(1.0))
            .max(4.0);
            let (cx, cy) = (rng.range(0.0, w as f64), rng.range(0.0, h as f64));
            let (ax, ay) = (rpx * rng.range(0.5, 1.0), rpx * rng.range(0.5, 1.0));
            let m: Vec<bool> = (0..w * h)
                .map(|i| {
                    let (x, y) = ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
                    ((x - cx) / ax).powi(2) + ((y - cy) / ay).powi(2) <= 1.0
                })
                .collect();
            let score = rng.range(0.05, 0.6);
            candidates.push((o.obj_id, score, m));
        }
        let at = DetImage {
            scene_id,
            im_id: v.im_id,
            time: det_time,
        };
        dets.extend(
            candidates
                .into_iter()
                .filter_map(|(obj_id, score, m)| detection(at, obj_id, score, &m, w, h)),
        );
    }
    Ok(ViewResult {
        dir: v.dir.clone(),
        im_id: v.im_id,
        camera: CameraEntry {
            cam_k: Some(v.cam.k()),
            depth_scale: Some(cfg.depth_scale),
            // The world is the table frame (z up); dynamic onboarding has no world.
            cam_r_w2c: v.with_table.then(|| v.cam_from_world.r_row_major()),
            cam_t_w2c: v.with_table.then(|| v.cam_from_world.t_array()),
            ..Default::default()
        },
        gt,
        gt_info,
        detections: dets,
    })
}

/// Where a detection belongs: scene, image, time of the image.
#[derive(Clone, Copy)]
struct DetImage {
    scene_id: u32,
    im_id: u32,
    time: f64,
}

fn detection(
    at: DetImage,
    obj_id: u32,
    score: f64,
    mask: &[bool],
    w: u32,
    h: u32,
) -> Option<Detection> {
    let DetImage {
        scene_id,
        im_id,
        time,
    } = at;
    let b = bbox_no_plus_one(mask, w, (0, 0));
    if b[0] < 0 {
        return None;
    }
    Some(Detection {
        scene_id,
        image_id: im_id,
        category_id: obj_id,
        score,
        // COCO boxes add +1 (BOP `scene_gt_info.json` boxes do not).
        bbox: [
            b[0] as f64,
            b[1] as f64,
            (b[2] + 1) as f64,
            (b[3] + 1) as f64,
        ],
        segmentation: Some(Rle::encode(mask, w, h)),
        time: Some(time),
    })
}

/// Dilate (k > 0) or erode (k < 0) a mask by |k| pixels with a 3x3 cross, repeatedly.
fn morph(mask: &[bool], w: u32, h: u32, k: i64) -> Vec<bool> {
    let mut m = mask.to_vec();
    for _ in 0..k.unsigned_abs() {
        let src = m.clone();
        for y in 0..h as i64 {
            for x in 0..w as i64 {
                let get = |xx: i64, yy: i64| -> bool {
                    if xx < 0 || yy < 0 || xx >= w as i64 || yy >= h as i64 {
                        false
                    } else {
                        src[(yy * w as i64 + xx) as usize]
                    }
                };
                let nb = [
                    get(x - 1, y),
                    get(x + 1, y),
                    get(x, y - 1),
                    get(x, y + 1),
                    get(x, y),
                ];
                m[(y * w as i64 + x) as usize] = if k > 0 {
                    nb.iter().any(|&b| b)
                } else {
                    nb.iter().all(|&b| b)
                };
            }
        }
    }
    m
}

/// The path of the default-detections file `x0 synth` writes for a dataset.
pub fn default_detections_path(root: &Path) -> Option<PathBuf> {
    let dir = DatasetLayout::new(root).default_detections_dir();
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
        .collect();
    files.sort();
    files.into_iter().next()
}
