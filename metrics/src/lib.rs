//! `x0 eval`: BOP metrics that agree with the official toolkit (`scripts/eval_bop19_pose.py`, `eval_bop24_pose.py`): MSSD, MSPD and
//! VSD errors, 6D localization recall and AR (bop19), 6D detection AP (bop24), with the
//! toolkit's target handling, top-n and top-100 rules, matching and quirks.

pub mod jitter;
pub mod pose_error;
pub mod score;

use pose_error::{Intrinsics, RT, Sym};
use rayon::prelude::*;
use score::EstErrors;
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;
use x0_bop::layout::DatasetLayout;
use x0_bop::models::{Mesh, read_models_info};
use x0_bop::results::{Estimate, ResultFileName};
use x0_bop::scene::{SceneAnnotations, TargetBop19, TargetBop24, camera_k, targets_are_bop19};
use x0_bop::validate::{Severity, ValidateOptions, validate_text};
use x0_bop::{BopError, read_json, registry};
use x0_render::Camera;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Bop(#[from] BopError),
    #[error("{0}")]
    Invalid(String),
}

pub use x0_bop::Task;

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ErrorKind {
    Vsd,
    Mssd,
    Mspd,
}

impl ErrorKind {
    pub fn name(self) -> &'static str {
        match self {
            ErrorKind::Vsd => "vsd",
            ErrorKind::Mssd => "mssd",
            ErrorKind::Mspd => "mspd",
        }
    }
}

#[derive(Clone, Debug)]
pub struct EvalOptions {
    pub results: PathBuf,
    pub dataset: PathBuf,
    /// Default: the results file name's split (and split type).
    pub split: Option<String>,
    /// Default: the dataset's `test_targets_bop19.json` or `test_targets_bop24.json`.
    pub targets: Option<PathBuf>,
    pub task: Task,
    /// Default: vsd, mssd, mspd for bop19; mssd, mspd for bop24.
    pub errors: Option<Vec<ErrorKind>>,
    /// VSD δ in mm (default 15, 5 for itodd).
    pub vsd_delta: Option<f64>,
}

/// Thresholds as the toolkit makes them with `numpy.arange` (start + i·step in f64).
pub fn fraction_thresholds() -> Vec<f64> {
    (0..10).map(|i| 0.05 + i as f64 * 0.05).collect()
}
fn mspd_thresholds() -> Vec<f64> {
    (1..=10).map(|i| (5 * i) as f64).collect()
}
fn mssd_mm_thresholds() -> Vec<f64> {
    (1..=10).map(|i| (2 * i) as f64).collect()
}

/// Scores of one error type (for VSD: every τ × θ pair).
#[derive(Clone, Debug, Serialize)]
pub struct ErrorScores {
    /// `vsd`, `mssd`, `mspd` or `mssd_mm`.
    pub error: String,
    pub thresholds: Vec<f64>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub vsd_taus: Vec<f64>,
    /// bop19: pooled recall per (τ,) θ; bop24: mAP over objects per θ.
    pub per_threshold: Vec<f64>,
    /// AR (bop19) or mAP (bop24) of this error type.
    pub average: f64,
    /// Per object: mean recall (bop19) or mean AP (bop24) over the thresholds.
    pub per_object: BTreeMap<u32, f64>,
    /// Per scene: mean recall over the thresholds (bop19 only).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub per_scene: BTreeMap<u32, f64>,
    /// Valid GT instances per object (bop19) or GTs with visibility ≥ 0.1 (bop24).
    pub targets_per_object: BTreeMap<u32, usize>,
}

#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub results: PathBuf,
    pub result_name: String,
    pub dataset: String,
    pub split: String,
    pub task: Task,
    /// The toolkit's final keys (`scores_bop19.json` / `scores_bop24.json`).
    pub scores: BTreeMap<String, f64>,
    pub errors: Vec<ErrorScores>,
    pub estimates_loaded: usize,
    pub estimates_evaluated: usize,
    pub target_images: usize,
    /// Warnings (e.g. a dataset name the toolkit does not know).
    pub notes: Vec<String>,
    pub seconds: f64,
}

/// (scene, image, object) → (est_id, estimate) in load order.
type EstimateGroups<'a> = HashMap<(u32, u32, u32), Vec<(usize, &'a Estimate)>>;

struct Model {
    pts: Vec<[f64; 3]>,
    syms: Vec<Sym>,
    diameter: f64,
    mesh: Mesh,
}

/// Per-estimate raw errors: per GT of the same object, the error values per type.
struct RawErrors {
    scene_id: u32,
    im_id: u32,
    obj_id: u32,
    est_id: usize,
    score: f64,
    /// gt_id → (mssd, mspd, vsd per τ)
    gts: Vec<(usize, f64, f64, Vec<f64>)>,
}

/// A target image and what to evaluate in it.
struct TargetImage {
    scene_id: u32,
    im_id: u32,
    /// (obj_id, inst_count) in the order the toolkit visits them.
    objects: Vec<(u32, u32)>,
}

/// Evaluate a results file.
pub fn evaluate(opts: &EvalOptions) -> Result<EvalReport, EvalError> {
    let start = Instant::now();
    let file_name = opts
        .results
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let name = ResultFileName::parse(&file_name).map_err(EvalError::Invalid)?;
    let split = opts
        .split
        .clone()
        .unwrap_or_else(|| match &name.split_type {
            Some(t) => format!("{}_{t}", name.split),
            None => name.split.clone(),
        });
    let result_name = file_name.split('.').next().unwrap_or_default().to_string();
    let layout = DatasetLayout::new(&opts.dataset);
    let mut notes = Vec::new();

    // Validate first: invalid rows are reported, not guessed at.
    let text =
        std::fs::read_to_string(&opts.results).map_err(|e| BopError::io(&opts.results, e))?;
    let vopts = ValidateOptions {
        dataset: Some(opts.dataset.clone()),
        split: Some(split.clone()),
        ..Default::default()
    };
    let report = validate_text(&opts.results, &text, &vopts)?;
    let errors: Vec<String> = report
        .problems
        .iter()
        .filter(|p| p.severity == Severity::Error)
        .map(|p| {
            format!(
                "{}{}",
                p.line.map(|l| format!("line {l}: ")).unwrap_or_default(),
                p.message
            )
        })
        .collect();
    if !errors.is_empty() {
        let shown: Vec<&str> = errors.iter().take(10).map(|s| s.as_str()).collect();
        return Err(EvalError::Invalid(format!(
            "{} is not a valid results file ({} errors; run `x0 validate` for all):\n  {}",
            opts.results.display(),
            errors.len(),
            shown.join("\n  ")
        )));
    }
    for p in report
        .problems
        .iter()
        .filter(|p| p.severity == Severity::Warning && p.line.is_none())
    {
        notes.push(p.message.clone());
    }
    let mut ests: Vec<Estimate> = report.parsed.rows.into_iter().map(|(_, e)| e).collect();
    let estimates_loaded = ests.len();

    // Registry: image size for VSD and the width MSPD normalises by.
    let reg = registry::lookup(&name.dataset);
    let (obj_ids_registry, im_size) = match &reg {
        Some(r) => (Some(r.obj_ids.clone()), r.im_size),
        None => {
            let cam: serde_json::Value = read_json(&layout.root.join("camera.json"))?;
            let w = cam["width"].as_u64().ok_or_else(|| {
                BopError::json(
                    &layout.root.join("camera.json"),
                    "width",
                    "expected an integer",
                )
            })? as u32;
            let h = cam["height"].as_u64().ok_or_else(|| {
                BopError::json(
                    &layout.root.join("camera.json"),
                    "height",
                    "expected an integer",
                )
            })? as u32;
            notes.push(format!(
                "dataset {:?} is not in the toolkit's registry: image size {w}x{h} taken from camera.json (the official toolkit would refuse this dataset)",
                name.dataset
            ));
            (None, (w, h))
        }
    };
    let width_factor = 640.0 / im_size.0 as f64;

    // Models.
    let info_path = layout.models_eval_dir().join("models_info.json");
    let info = read_models_info(&info_path)?;
    let obj_ids: Vec<u32> = obj_ids_registry.unwrap_or_else(|| info.keys().copied().collect());
    let models: HashMap<u32, Model> = obj_ids
        .par_iter()
        .map(|&id| {
            let mi = info.get(&id).ok_or_else(|| {
                BopError::json(
                    &info_path,
                    id.to_string(),
                    format!("object {id} has no entry; every object of the dataset needs one"),
                )
            })?;
            let mesh = Mesh::read(&DatasetLayout::model_path(&layout.models_eval_dir(), id))?;
            let pts = mesh
                .vertices
                .iter()
                .map(|v| [v[0] as f64, v[1] as f64, v[2] as f64])
                .collect();
            Ok((
                id,
                Model {
                    pts,
                    syms: pose_error::symmetry_transformations(mi, 0.01),
                    diameter: mi.diameter,
                    mesh,
                },
            ))
        })
        .collect::<Result<_, BopError>>()?;

    // Error types.
    let kinds = opts.errors.clone().unwrap_or_else(|| match opts.task {
        Task::Bop19 => vec![ErrorKind::Vsd, ErrorKind::Mssd, ErrorKind::Mspd],
        Task::Bop24 => vec![ErrorKind::Mssd, ErrorKind::Mspd],
    });
    let want = |k: ErrorKind| kinds.contains(&k);
    if opts.task == Task::Bop24 && want(ErrorKind::Vsd) {
        return Err(EvalError::Invalid(
            "the detection task (bop24) has no VSD; use --errors mssd,mspd".into(),
        ));
    }
    let vsd_delta = opts
        .vsd_delta
        .unwrap_or(if name.dataset == "itodd" { 5.0 } else { 15.0 });
    let taus = fraction_thresholds();

    // Targets, in file order.
    let targets_path = opts.targets.clone().unwrap_or_else(|| match opts.task {
        Task::Bop19 => layout.targets_bop19_path(),
        Task::Bop24 => layout.targets_bop24_path(),
    });
    let is19 = targets_are_bop19(&targets_path)?;
    if opts.task == Task::Bop19 && !is19 {
        return Err(EvalError::Invalid(format!(
            "{}: localization (bop19) needs targets with obj_id and inst_count",
            targets_path.display()
        )));
    }
    let mut targets: Vec<TargetImage> = Vec::new();
    let mut index: HashMap<(u32, u32), usize> = HashMap::new();
    let mut push_target =
        |scene_id: u32, im_id: u32, obj: Option<(u32, u32)>, targets: &mut Vec<TargetImage>| {
            let i = *index.entry((scene_id, im_id)).or_insert_with(|| {
                targets.push(TargetImage {
                    scene_id,
                    im_id,
                    objects: Vec::new(),
                });
                targets.len() - 1
            });
            if let Some((o, n)) = obj {
                // A later entry for the same object replaces the earlier one, as a dict would.
                match targets[i].objects.iter_mut().find(|(oo, _)| *oo == o) {
                    Some(e) => e.1 = n,
                    None => targets[i].objects.push((o, n)),
                }
            }
        };
    if is19 && opts.task == Task::Bop19 {
        let t: Vec<TargetBop19> = read_json(&targets_path)?;
        for x in t {
            push_target(
                x.scene_id,
                x.im_id,
                Some((x.obj_id, x.inst_count)),
                &mut targets,
            );
        }
    } else {
        let t: Vec<TargetBop24> = read_json(&targets_path)?;
        for x in t {
            push_target(x.scene_id, x.im_id, None, &mut targets);
        }
    }
    // Scenes in order of first appearance, images grouped under them as a nested dict would.
    let mut scene_order: Vec<u32> = Vec::new();
    for t in &targets {
        if !scene_order.contains(&t.scene_id) {
            scene_order.push(t.scene_id);
        }
    }
    let mut ordered: Vec<&mut TargetImage> = Vec::new();
    {
        let mut by_scene: BTreeMap<u32, Vec<&mut TargetImage>> = BTreeMap::new();
        for t in targets.iter_mut() {
            by_scene.entry(t.scene_id).or_default().push(t);
        }
        for s in &scene_order {
            ordered.extend(by_scene.remove(s).unwrap_or_default());
        }
    }

    // Detection: the top-N estimates per image by score, images in order of first appearance.
    if opts.task == Task::Bop24 {
        let cap = if name.dataset == "xyzibd" { 200 } else { 100 };
        let mut groups: Vec<Vec<Estimate>> = Vec::new();
        let mut gi: HashMap<(u32, u32), usize> = HashMap::new();
        for e in ests {
            let i = *gi.entry((e.scene_id, e.im_id)).or_insert_with(|| {
                groups.push(Vec::new());
                groups.len() - 1
            });
            groups[i].push(e);
        }
        ests = groups
            .into_iter()
            .flat_map(|mut g| {
                g.sort_by(|a, b| b.score.total_cmp(&a.score));
                g.truncate(cap);
                g
            })
            .collect();
    }
    let average_time = {
        let mut times: HashMap<(u32, u32), f64> = HashMap::new();
        let mut available = true;
        for e in &ests {
            if e.time < 0.0 {
                available = false;
            } else {
                times.entry((e.scene_id, e.im_id)).or_insert(e.time);
            }
        }
        if available && !times.is_empty() {
            times.values().sum::<f64>() / times.len() as f64
        } else {
            -1.0
        }
    };
    let mut groups: EstimateGroups = HashMap::new();
    for e in &ests {
        let g = groups.entry((e.scene_id, e.im_id, e.obj_id)).or_default();
        let id = g.len();
        g.push((id, e));
    }

    // Scene annotations.
    let scenes: HashMap<u32, SceneAnnotations> = scene_order
        .par_iter()
        .map(|&s| {
            let a = SceneAnnotations::load(&layout.scene_dir(&split, s))?;
            if a.gt_info.is_none() {
                return Err(BopError::invalid(
                    &layout.scene_dir(&split, s),
                    "scene_gt_info.json is missing; the metrics need the GT visibilities",
                ));
            }
            Ok((s, a))
        })
        .collect::<Result<_, BopError>>()?;
    // Detection: the per-image objects come from the GT (any visibility).
    for t in ordered.iter_mut() {
        let a = &scenes[&t.scene_id];
        let gts = a.gt.get(&t.im_id).ok_or_else(|| {
            BopError::invalid(
                &targets_path,
                format!(
                    "target scene {} image {} is not in its scene_gt.json",
                    t.scene_id, t.im_id
                ),
            )
        })?;
        if opts.task == Task::Bop24 {
            t.objects.clear();
            for g in gts {
                match t.objects.iter_mut().find(|(o, _)| *o == g.obj_id) {
                    Some(e) => e.1 += 1,
                    None => t.objects.push((g.obj_id, 1)),
                }
            }
        }
    }

    // Errors, per target image in parallel (order preserved).
    let per_image: Vec<Vec<RawErrors>> = ordered
        .par_iter()
        .map(|t| -> Result<Vec<RawErrors>, EvalError> {
            let a = &scenes[&t.scene_id];
            let sc = layout
                .scene_dir(&split, t.scene_id)
                .join("scene_camera.json");
            let k = camera_k(&sc, &a.camera, t.im_id)?;
            let intr = Intrinsics {
                k: nalgebra::Matrix3::from_row_slice(&k),
            };
            let cam = Camera::from_k(&k, im_size.0, im_size.1);
            let gts = &a.gt[&t.im_id];
            let dist_test = if want(ErrorKind::Vsd) {
                let sl = x0_bop::layout::SceneLayout::new(layout.scene_dir(&split, t.scene_id));
                let depth = x0_bop::image::Gray16Image::read_png(&sl.depth(t.im_id))?;
                if (depth.width, depth.height) != im_size {
                    return Err(EvalError::Invalid(format!(
                        "{}: depth is {}x{}, the dataset's image size is {}x{}",
                        sl.depth(t.im_id).display(),
                        depth.width,
                        depth.height,
                        im_size.0,
                        im_size.1
                    )));
                }
                let scale = a.camera[&t.im_id].depth_scale.unwrap_or(1.0) as f32;
                let z: Vec<f32> = depth.data.iter().map(|&v| v as f32 * scale).collect();
                Some(pose_error::depth_to_dist(&z, &cam))
            } else {
                None
            };
            let mut gt_dist_cache: HashMap<usize, Vec<f64>> = HashMap::new();
            let mut out = Vec::new();
            for &(obj_id, n) in &t.objects {
                let Some(group) = groups.get(&(t.scene_id, t.im_id, obj_id)) else {
                    continue;
                };
                let mut sorted: Vec<&(usize, &Estimate)> = group.iter().collect();
                sorted.sort_by(|a, b| b.1.score.total_cmp(&a.1.score));
                if opts.task == Task::Bop19 {
                    sorted.truncate(n as usize);
                }
                let model = models.get(&obj_id).ok_or_else(|| {
                    EvalError::Invalid(format!(
                        "object {obj_id} is not one of the dataset's objects"
                    ))
                })?;
                for (est_id, e) in sorted {
                    let est = RT::from_bop(&e.r, &e.t);
                    let mut rec = RawErrors {
                        scene_id: t.scene_id,
                        im_id: t.im_id,
                        obj_id,
                        est_id: *est_id,
                        score: e.score,
                        gts: Vec::new(),
                    };
                    let dist_est = dist_test.as_ref().map(|_| {
                        pose_error::depth_to_dist(
                            &pose_error::render_depth(&model.mesh, &est, &cam),
                            &cam,
                        )
                    });
                    for (gt_id, g) in gts.iter().enumerate() {
                        if g.obj_id != obj_id {
                            continue;
                        }
                        let gt = RT::from_bop(&g.cam_r_m2c, &g.cam_t_m2c);
                        let mssd = if want(ErrorKind::Mssd) || opts.task == Task::Bop24 {
                            if (est.t - gt.t).norm() >= model.diameter {
                                f64::INFINITY
                            } else {
                                pose_error::mssd(&est, &gt, &model.pts, &model.syms)
                            }
                        } else {
                            f64::NAN
                        };
                        let mspd = if want(ErrorKind::Mspd) {
                            pose_error::mspd(&est, &gt, &intr, &model.pts, &model.syms)
                        } else {
                            f64::NAN
                        };
                        let vsd = match (&dist_test, &dist_est) {
                            (Some(dt), Some(de)) => {
                                if !pose_error::overlapping_sphere_projections(
                                    0.5 * model.diameter,
                                    &est.t,
                                    &gt.t,
                                ) {
                                    vec![1.0; taus.len()]
                                } else {
                                    let dg = gt_dist_cache.entry(gt_id).or_insert_with(|| {
                                        pose_error::depth_to_dist(
                                            &pose_error::render_depth(&model.mesh, &gt, &cam),
                                            &cam,
                                        )
                                    });
                                    pose_error::vsd(dt, de, dg, vsd_delta, &taus, model.diameter)
                                }
                            }
                            _ => Vec::new(),
                        };
                        rec.gts.push((gt_id, mssd, mspd, vsd));
                    }
                    out.push(rec);
                }
            }
            Ok(out)
        })
        .collect::<Result<_, _>>()?;
    let raw: Vec<&RawErrors> = per_image.iter().flatten().collect();

    // GT validity and visibility per target image.
    let mut valid: HashMap<(u32, u32), Vec<bool>> = HashMap::new();
    let mut visib: HashMap<(u32, u32), Vec<f64>> = HashMap::new();
    for t in &ordered {
        let a = &scenes[&t.scene_id];
        let gts = &a.gt[&t.im_id];
        let info = a
            .gt_info
            .as_ref()
            .expect("checked")
            .get(&t.im_id)
            .ok_or_else(|| {
                BopError::invalid(
                    &layout
                        .scene_dir(&split, t.scene_id)
                        .join("scene_gt_info.json"),
                    format!("image {} has no entry", t.im_id),
                )
            })?;
        let vf: Vec<f64> = info.iter().map(|i| i.visib_fract).collect();
        let mut v = vec![true; gts.len()];
        if opts.task == Task::Bop19 {
            // The inst_count most visible instances of each target object (visib_gt_min = -1).
            let mut order: Vec<usize> = (0..gts.len()).collect();
            order.sort_by(|&x, &y| vf[y].total_cmp(&vf[x]));
            let mut to_add: HashMap<u32, u32> = t.objects.iter().copied().collect();
            for g in order {
                let o = gts[g].obj_id;
                match to_add.get_mut(&o) {
                    Some(n) if *n > 0 => {
                        v[g] = true;
                        *n -= 1;
                    }
                    _ => v[g] = false,
                }
            }
        }
        valid.insert((t.scene_id, t.im_id), v);
        visib.insert((t.scene_id, t.im_id), vf);
    }

    let mut scores = BTreeMap::new();
    let mut error_scores = Vec::new();
    let scene_ids: Vec<u32> = scene_order.clone();
    // (name, thresholds, per-estimate normalised error for gt, optional τ index)
    type Norm<'a> = Box<dyn Fn(&RawErrors, usize) -> f64 + Sync + 'a>;
    let mut plans: Vec<(String, Vec<f64>, Vec<Norm>)> = Vec::new();
    for &k in &kinds {
        match k {
            ErrorKind::Mssd => {
                let m = &models;
                plans.push((
                    "mssd".into(),
                    fraction_thresholds(),
                    vec![Box::new(move |r: &RawErrors, i: usize| {
                        r.gts[i].1 / m[&r.obj_id].diameter
                    })],
                ));
                if opts.task == Task::Bop24 {
                    plans.push((
                        "mssd_mm".into(),
                        mssd_mm_thresholds(),
                        vec![Box::new(|r: &RawErrors, i: usize| r.gts[i].1)],
                    ));
                }
            }
            ErrorKind::Mspd => plans.push((
                "mspd".into(),
                mspd_thresholds(),
                vec![Box::new(move |r: &RawErrors, i: usize| {
                    width_factor * r.gts[i].2
                })],
            )),
            ErrorKind::Vsd => {
                let norms: Vec<Norm> = (0..taus.len())
                    .map(|ti| Box::new(move |r: &RawErrors, i: usize| r.gts[i].3[ti]) as Norm)
                    .collect();
                plans.push(("vsd".into(), fraction_thresholds(), norms));
            }
        }
    }
    for (ename, ths, norms) in &plans {
        let mut per_threshold = Vec::new();
        let mut obj_acc: BTreeMap<u32, Vec<f64>> = BTreeMap::new();
        let mut scene_acc: BTreeMap<u32, Vec<f64>> = BTreeMap::new();
        let mut targets_per_object = BTreeMap::new();
        for norm in norms {
            for &th in ths {
                // Errors normalised for this (τ,) θ.
                let recs: Vec<EstErrors> = raw
                    .iter()
                    .map(|r| EstErrors {
                        scene_id: r.scene_id,
                        im_id: r.im_id,
                        obj_id: r.obj_id,
                        est_id: r.est_id,
                        score: r.score,
                        errors: (0..r.gts.len()).map(|i| (r.gts[i].0, norm(r, i))).collect(),
                    })
                    .collect();
                // Match per (image, object).
                let mut by_group: BTreeMap<(u32, u32, u32), Vec<usize>> = BTreeMap::new();
                for (i, r) in recs.iter().enumerate() {
                    by_group
                        .entry((r.scene_id, r.im_id, r.obj_id))
                        .or_default()
                        .push(i);
                }
                let mut gt_match: HashMap<(u32, u32, usize), usize> = HashMap::new();
                for ((s, im, _), idx) in &by_group {
                    let errs: Vec<&EstErrors> = idx.iter().map(|&i| &recs[i]).collect();
                    for (ei, g) in score::match_poses(&errs, th, &valid[&(*s, *im)]) {
                        gt_match.insert((*s, *im, g), idx[ei]);
                    }
                }
                match opts.task {
                    Task::Bop19 => {
                        let (mut tars, mut tps) = (0usize, 0usize);
                        let mut ot: BTreeMap<u32, (usize, usize)> = BTreeMap::new();
                        let mut st: BTreeMap<u32, (usize, usize)> = BTreeMap::new();
                        for t in &ordered {
                            let gts = &scenes[&t.scene_id].gt[&t.im_id];
                            for (g, gt) in gts.iter().enumerate() {
                                if !valid[&(t.scene_id, t.im_id)][g] {
                                    continue;
                                }
                                let hit = gt_match.contains_key(&(t.scene_id, t.im_id, g)) as usize;
                                tars += 1;
                                tps += hit;
                                let o = ot.entry(gt.obj_id).or_default();
                                o.0 += 1;
                                o.1 += hit;
                                let s = st.entry(t.scene_id).or_default();
                                s.0 += 1;
                                s.1 += hit;
                            }
                        }
                        per_threshold.push(if tars == 0 {
                            0.0
                        } else {
                            tps as f64 / tars as f64
                        });
                        for (o, (n, h)) in ot {
                            obj_acc.entry(o).or_default().push(h as f64 / n as f64);
                            targets_per_object.insert(o, n);
                        }
                        for (s, (n, h)) in st {
                            scene_acc.entry(s).or_default().push(h as f64 / n as f64);
                        }
                    }
                    Task::Bop24 => {
                        let mut aps = Vec::new();
                        for &obj in &obj_ids {
                            let mut n_gt = 0usize;
                            let mut matched = std::collections::HashSet::new();
                            let mut ignored = std::collections::HashSet::new();
                            for t in &ordered {
                                let gts = &scenes[&t.scene_id].gt[&t.im_id];
                                for (g, gt) in gts.iter().enumerate() {
                                    if gt.obj_id != obj {
                                        continue;
                                    }
                                    let m = gt_match.get(&(t.scene_id, t.im_id, g));
                                    if visib[&(t.scene_id, t.im_id)][g] >= 0.1 {
                                        n_gt += 1;
                                        if let Some(&ei) = m {
                                            matched.insert(ei);
                                        }
                                    } else if let Some(&ei) = m {
                                        ignored.insert(ei);
                                    }
                                }
                            }
                            targets_per_object.insert(obj, n_gt);
                            if n_gt == 0 {
                                continue;
                            }
                            let mut mine: Vec<usize> = (0..recs.len())
                                .filter(|&i| recs[i].obj_id == obj && !ignored.contains(&i))
                                .collect();
                            mine.sort_by(|&a, &b| recs[b].score.total_cmp(&recs[a].score));
                            let tp: Vec<bool> = mine.iter().map(|i| matched.contains(i)).collect();
                            let ap = score::ap_from_tp(&tp, n_gt);
                            obj_acc.entry(obj).or_default().push(ap);
                            aps.push(ap);
                        }
                        per_threshold.push(if aps.is_empty() {
                            f64::NAN
                        } else {
                            aps.iter().sum::<f64>() / aps.len() as f64
                        });
                    }
                }
            }
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let per_object: BTreeMap<u32, f64> = obj_acc.iter().map(|(k, v)| (*k, mean(v))).collect();
        let average = match opts.task {
            Task::Bop19 => mean(&per_threshold),
            // mean over objects of the mean AP over thresholds.
            Task::Bop24 => {
                if per_object.is_empty() {
                    f64::NAN
                } else {
                    mean(&per_object.values().copied().collect::<Vec<_>>())
                }
            }
        };
        error_scores.push(ErrorScores {
            error: ename.clone(),
            thresholds: ths.clone(),
            vsd_taus: if ename == "vsd" {
                taus.clone()
            } else {
                Vec::new()
            },
            per_threshold,
            average,
            per_object,
            per_scene: scene_acc
                .iter()
                .filter(|(k, _)| scene_ids.contains(k))
                .map(|(k, v)| (*k, mean(v)))
                .collect(),
            targets_per_object,
        });
    }
    let get = |n: &str| {
        error_scores
            .iter()
            .find(|e| e.error == n)
            .map(|e| e.average)
    };
    match opts.task {
        Task::Bop19 => {
            for e in &error_scores {
                scores.insert(format!("bop19_average_recall_{}", e.error), e.average);
            }
            if let (Some(v), Some(m), Some(p)) = (get("vsd"), get("mssd"), get("mspd")) {
                scores.insert("bop19_average_recall".into(), (v + m + p) / 3.0);
            }
            scores.insert("bop19_average_time_per_image".into(), average_time);
        }
        Task::Bop24 => {
            for e in &error_scores {
                scores.insert(format!("bop24_mAP_{}", e.error), e.average);
            }
            if let (Some(m), Some(p)) = (get("mssd"), get("mspd")) {
                scores.insert("bop24_mAP".into(), (m + p) / 2.0);
            }
            if let Some(m) = get("mssd") {
                scores.insert("bop25_mAP".into(), m);
            }
            if let Some(m) = get("mssd_mm") {
                scores.insert("bop25_mAP_mm".into(), m);
            }
            scores.insert("bop24_average_time_per_image".into(), average_time);
        }
    }
    Ok(EvalReport {
        results: opts.results.clone(),
        result_name,
        dataset: name.dataset.clone(),
        split,
        task: opts.task,
        scores,
        errors: error_scores,
        estimates_loaded,
        estimates_evaluated: raw.len(),
        target_images: ordered.len(),
        notes,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Write `scores_bop19.json` / `scores_bop24.json` (the toolkit's keys) and `x0_eval.json`
/// (everything) into `dir`.
pub fn write_report(dir: &Path, report: &EvalReport) -> Result<Vec<PathBuf>, BopError> {
    let name = match report.task {
        Task::Bop19 => "scores_bop19.json",
        Task::Bop24 => "scores_bop24.json",
    };
    let a = dir.join(name);
    x0_bop::write_json(&a, &report.scores)?;
    let b = dir.join("x0_eval.json");
    let text =
        serde_json::to_string_pretty(report).map_err(|e| BopError::invalid(&b, e.to_string()))?;
    x0_core::fsutil::atomic_write(&b, text.as_bytes()).map_err(|e| BopError::io(&b, e))?;
    Ok(vec![a, b])
}
