//! The first step of `evaluate`: everything the scores are computed from, read and checked in
//! the toolkit's order: the validated results, the image size, the models with their symmetry
//! sets, the targets in the toolkit's visiting order, the scenes' annotations.

use crate::pose_error::{self, Sym};
use crate::{ErrorKind, EvalError, EvalOptions, Task, fraction_thresholds};
use rayon::prelude::*;
use std::collections::{BTreeMap, HashMap};
use x0_bop::layout::DatasetLayout;
use x0_bop::models::{Mesh, read_models_info};
use x0_bop::results::{Estimate, ResultFileName};
use x0_bop::scene::{SceneAnnotations, TargetBop19, TargetBop24, targets_are_bop19};
use x0_bop::validate::{Severity, ValidateOptions, validate_text};
use x0_bop::{BopError, read_json, registry};

/// An object as the metrics see it.
pub(crate) struct Model {
    /// The eval model's vertices (mm).
    pub pts: Vec<[f64; 3]>,
    /// The toolkit's symmetry set (continuous symmetries discretised).
    pub syms: Vec<Sym>,
    pub diameter: f64,
    /// For VSD's depth renders.
    pub mesh: Mesh,
}

/// A target image and what to evaluate in it.
pub(crate) struct TargetImage {
    pub scene_id: u32,
    pub im_id: u32,
    /// (obj_id, inst_count) in the order the toolkit visits them.
    pub objects: Vec<(u32, u32)>,
}

/// Everything loaded for one evaluation.
pub(crate) struct Loaded {
    pub name: ResultFileName,
    pub split: String,
    /// The results file's name without its extension.
    pub result_name: String,
    /// Warnings for the report.
    pub notes: Vec<String>,
    /// The estimates to evaluate (bop24: the top 100 per image), in load order.
    pub ests: Vec<Estimate>,
    pub estimates_loaded: usize,
    /// Image size (VSD) and the width MSPD is normalised by (the registry's).
    pub im_size: (u32, u32),
    pub obj_ids: Vec<u32>,
    pub models: HashMap<u32, Model>,
    pub kinds: Vec<ErrorKind>,
    pub vsd_delta: f64,
    /// VSD's τ values.
    pub taus: Vec<f64>,
    /// Target images grouped by scene, scenes in order of first appearance.
    pub ordered: Vec<TargetImage>,
    pub scene_order: Vec<u32>,
    /// Mean time per image, −1 when any estimate has no time.
    pub average_time: f64,
    pub scenes: HashMap<u32, SceneAnnotations>,
}

impl Loaded {
    pub fn wants(&self, k: ErrorKind) -> bool {
        self.kinds.contains(&k)
    }
}

pub(crate) fn load(opts: &EvalOptions) -> Result<Loaded, EvalError> {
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
    let mut ests = validated_estimates(opts, &split, &mut notes)?;
    let estimates_loaded = ests.len();
    let ImageSize {
        registry_obj_ids,
        size: im_size,
        vsd,
    } = image_size(&name, &layout, &mut notes)?;
    let kinds = opts.errors.clone().unwrap_or_else(|| match opts.task {
        Task::Bop19 => vec![ErrorKind::Vsd, ErrorKind::Mssd, ErrorKind::Mspd],
        Task::Bop24 => vec![ErrorKind::Mssd, ErrorKind::Mspd],
    });
    if opts.task == Task::Bop24 && kinds.contains(&ErrorKind::Vsd) {
        return Err(EvalError::Input(
            "the detection task (bop24) has no VSD; use --errors mssd,mspd".into(),
        ));
    }
    if !vsd && kinds.contains(&ErrorKind::Vsd) {
        return Err(EvalError::Input(format!(
            "the toolkit does not evaluate VSD on {} (it supports MSSD and MSPD there); use --task bop24, or --errors mssd,mspd",
            name.dataset
        )));
    }
    let (obj_ids, models) = load_models(&layout, registry_obj_ids)?;
    let vsd_delta = opts
        .vsd_delta
        .unwrap_or(if name.dataset == "itodd" { 5.0 } else { 15.0 });
    let targets_path = opts
        .targets
        .clone()
        .unwrap_or_else(|| opts.task.targets_path(&layout));
    let (mut ordered, scene_order) = read_targets(opts.task, &targets_path)?;
    if opts.task == Task::Bop24 {
        let cap = if name.dataset == "xyzibd" { 200 } else { 100 };
        ests = top_per_image(ests, cap);
    }
    let average_time = average_time(&ests);
    let scenes = load_scenes(&layout, &split, &scene_order)?;
    if opts.task == Task::Bop24 {
        objects_from_gt(&mut ordered, &scenes, &targets_path)?;
    } else {
        check_targets_in_gt(&ordered, &scenes, &targets_path)?;
    }
    Ok(Loaded {
        name,
        split,
        result_name,
        notes,
        ests,
        estimates_loaded,
        im_size,
        obj_ids,
        models,
        kinds,
        vsd_delta,
        taus: fraction_thresholds(),
        ordered,
        scene_order,
        average_time,
        scenes,
    })
}

/// The results file's rows, validated first: invalid rows are reported, not guessed at.
fn validated_estimates(
    opts: &EvalOptions,
    split: &str,
    notes: &mut Vec<String>,
) -> Result<Vec<Estimate>, EvalError> {
    let text =
        std::fs::read_to_string(&opts.results).map_err(|e| BopError::io(&opts.results, e))?;
    let vopts = ValidateOptions {
        dataset: Some(opts.dataset.clone()),
        split: Some(split.to_string()),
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
    Ok(report.parsed.rows.into_iter().map(|(_, e)| e).collect())
}

/// The registry's object ids and image size for VSD and the width MSPD normalises by; for a
/// dataset the toolkit does not know, the size from `camera.json` (with a note).
fn image_size(
    name: &ResultFileName,
    layout: &DatasetLayout,
    notes: &mut Vec<String>,
) -> Result<ImageSize, EvalError> {
    if let Some(r) = registry::lookup(&name.dataset) {
        return Ok(ImageSize {
            registry_obj_ids: Some(r.obj_ids.clone()),
            size: r.im_size,
            vsd: r.vsd,
        });
    }
    let path = layout.root.join("camera.json");
    let cam: serde_json::Value = read_json(&path)?;
    let dim = |key: &str| {
        cam[key]
            .as_u64()
            .ok_or_else(|| BopError::json(&path, key, "expected an integer"))
    };
    let w = dim("width")? as u32;
    let h = dim("height")? as u32;
    notes.push(format!(
        "dataset {:?} is not in the toolkit's registry: image size {w}x{h} taken from camera.json (the official toolkit would refuse this dataset)",
        name.dataset
    ));
    Ok(ImageSize {
        registry_obj_ids: None,
        size: (w, h),
        vsd: true,
    })
}

/// The image size of a dataset, and its object ids where the registry has them.
struct ImageSize {
    registry_obj_ids: Option<Vec<u32>>,
    size: (u32, u32),
    /// Whether the toolkit evaluates VSD on the dataset (not on the multi-sensor sets).
    vsd: bool,
}

/// Every object's eval model and symmetry set (objects: the registry's, else
/// `models_info.json`'s).
fn load_models(
    layout: &DatasetLayout,
    obj_ids_registry: Option<Vec<u32>>,
) -> Result<(Vec<u32>, HashMap<u32, Model>), EvalError> {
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
    Ok((obj_ids, models))
}

/// The target images in file order, then grouped by scene as a nested dict would (scenes in
/// order of first appearance), with the scene order.
fn read_targets(
    task: Task,
    targets_path: &std::path::Path,
) -> Result<(Vec<TargetImage>, Vec<u32>), EvalError> {
    let empty = || {
        EvalError::Input(format!(
            "{}: the targets list is empty; expected the test images to score",
            targets_path.display()
        ))
    };
    let is19 = targets_are_bop19(targets_path)?;
    if task == Task::Bop19 && !is19 {
        // An empty list has no `obj_id` either: say what is wrong with it.
        if x0_bop::scene::read_target_images(targets_path)?.is_empty() {
            return Err(empty());
        }
        return Err(EvalError::Input(format!(
            "{}: localization (bop19) needs targets with obj_id and inst_count",
            targets_path.display()
        )));
    }
    let mut targets: Vec<TargetImage> = Vec::new();
    let mut index: HashMap<(u32, u32), usize> = HashMap::new();
    let mut push_target = |scene_id: u32, im_id: u32, obj: Option<(u32, u32)>| {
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
    if is19 && task == Task::Bop19 {
        let t: Vec<TargetBop19> = read_json(targets_path)?;
        for x in t {
            push_target(x.scene_id, x.im_id, Some((x.obj_id, x.inst_count)));
        }
    } else {
        let t: Vec<TargetBop24> = read_json(targets_path)?;
        for x in t {
            push_target(x.scene_id, x.im_id, None);
        }
    }
    if targets.is_empty() {
        return Err(empty());
    }
    let mut scene_order: Vec<u32> = Vec::new();
    for t in &targets {
        if !scene_order.contains(&t.scene_id) {
            scene_order.push(t.scene_id);
        }
    }
    let mut by_scene: BTreeMap<u32, Vec<TargetImage>> = BTreeMap::new();
    for t in targets {
        by_scene.entry(t.scene_id).or_default().push(t);
    }
    let mut ordered = Vec::new();
    for s in &scene_order {
        ordered.extend(by_scene.remove(s).unwrap_or_default());
    }
    Ok((ordered, scene_order))
}

/// Detection: the top `cap` estimates per image by score, images in order of first
/// appearance.
fn top_per_image(ests: Vec<Estimate>, cap: usize) -> Vec<Estimate> {
    let mut groups: Vec<Vec<Estimate>> = Vec::new();
    let mut gi: HashMap<(u32, u32), usize> = HashMap::new();
    for e in ests {
        let i = *gi.entry((e.scene_id, e.im_id)).or_insert_with(|| {
            groups.push(Vec::new());
            groups.len() - 1
        });
        groups[i].push(e);
    }
    groups
        .into_iter()
        .flat_map(|mut g| {
            g.sort_by(|a, b| b.score.total_cmp(&a.score));
            g.truncate(cap);
            g
        })
        .collect()
}

/// The mean of the images' times (each image's first time, summed in order of first
/// appearance so that the same file always gives the same bits), −1 when any estimate has a
/// negative (unknown) time.
fn average_time(ests: &[Estimate]) -> f64 {
    let mut seen: std::collections::HashSet<(u32, u32)> = std::collections::HashSet::new();
    let mut times: Vec<f64> = Vec::new();
    let mut available = true;
    for e in ests {
        if e.time < 0.0 {
            available = false;
        } else if seen.insert((e.scene_id, e.im_id)) {
            times.push(e.time);
        }
    }
    if available && !times.is_empty() {
        times.iter().sum::<f64>() / times.len() as f64
    } else {
        -1.0
    }
}

fn load_scenes(
    layout: &DatasetLayout,
    split: &str,
    scene_order: &[u32],
) -> Result<HashMap<u32, SceneAnnotations>, EvalError> {
    Ok(scene_order
        .par_iter()
        .map(|&s| {
            let sl = layout.scene_layout(split, s);
            let a = SceneAnnotations::load_from(&sl)?;
            if a.gt_info.is_none() {
                return Err(BopError::invalid(
                    &sl.scene_gt_info(),
                    "missing; the metrics need the GT visibilities",
                ));
            }
            Ok((s, a))
        })
        .collect::<Result<_, BopError>>()?)
}

fn missing_image(targets_path: &std::path::Path, t: &TargetImage) -> BopError {
    BopError::invalid(
        targets_path,
        format!(
            "target scene {} image {} is not in its scene_gt.json",
            t.scene_id, t.im_id
        ),
    )
}

/// Every target image must be in its scene's `scene_gt.json`.
fn check_targets_in_gt(
    ordered: &[TargetImage],
    scenes: &HashMap<u32, SceneAnnotations>,
    targets_path: &std::path::Path,
) -> Result<(), EvalError> {
    for t in ordered {
        if !scenes[&t.scene_id].gt.contains_key(&t.im_id) {
            return Err(missing_image(targets_path, t).into());
        }
    }
    Ok(())
}

/// Detection: the per-image objects come from the GT (any visibility).
fn objects_from_gt(
    ordered: &mut [TargetImage],
    scenes: &HashMap<u32, SceneAnnotations>,
    targets_path: &std::path::Path,
) -> Result<(), EvalError> {
    for t in ordered.iter_mut() {
        let gts = scenes[&t.scene_id]
            .gt
            .get(&t.im_id)
            .ok_or_else(|| missing_image(targets_path, t))?;
        t.objects.clear();
        for g in gts {
            match t.objects.iter_mut().find(|(o, _)| *o == g.obj_id) {
                Some(e) => e.1 += 1,
                None => t.objects.push((g.obj_id, 1)),
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn est(im_id: u32, time: f64) -> Estimate {
        Estimate {
            scene_id: 1,
            im_id,
            obj_id: 1,
            score: 1.0,
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            t: [0.0, 0.0, 500.0],
            time,
        }
    }

    #[test]
    fn the_average_time_sums_images_in_order_of_first_appearance() {
        // (0.1 + 0.2) + 0.3 and 0.1 + (0.2 + 0.3) differ in the last bit: the order is fixed.
        let ests = [est(1, 0.1), est(2, 0.2), est(1, 9.0), est(3, 0.3)];
        for _ in 0..16 {
            assert_eq!(
                average_time(&ests).to_bits(),
                ((0.1 + 0.2 + 0.3) / 3.0f64).to_bits()
            );
        }
        assert_eq!(average_time(&[est(1, 0.5), est(2, -1.0)]), -1.0);
        assert_eq!(average_time(&[]), -1.0);
    }
}
