//! What a scene's eval job localises: the target images (and, for bop19, each target object's
//! instance count), the detections of each (the dataset's default detections or, only with
//! `oracle_masks`, the GT visible masks), the best of them kept per object, and each image's
//! depth.

use super::{EvalError, EvalParams};
use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use x0_bop::Task;
use x0_bop::image::{Gray16Image, Mask};
use x0_bop::layout::{DatasetLayout, SceneLayout};
use x0_bop::scene::{SceneCamera, read_scene_gt};

/// Target image → (object → instance count; empty for bop24).
pub(super) type Targets = BTreeMap<u32, BTreeMap<u32, u32>>;

/// The scene's target images from the task's targets file.
pub(super) fn scene_targets(p: &EvalParams, layout: &DatasetLayout) -> Result<Targets, EvalError> {
    let mut targets: Targets = BTreeMap::new();
    match p.task {
        Task::Bop19 => {
            for t in x0_bop::scene::read_targets_bop19(&layout.targets_bop19_path())? {
                if t.scene_id == p.scene_id {
                    targets
                        .entry(t.im_id)
                        .or_default()
                        .insert(t.obj_id, t.inst_count);
                }
            }
        }
        Task::Bop24 => {
            for t in x0_bop::scene::read_targets_bop24(&layout.targets_bop24_path())? {
                if t.scene_id == p.scene_id {
                    targets.entry(t.im_id).or_default();
                }
            }
        }
    }
    Ok(targets)
}

/// The detections of each target image: the GT visible masks with `oracle_masks` (the only
/// time `scene_gt.json` is read), else the detections file.
pub(super) fn read_detections(
    p: &EvalParams,
    layout: &DatasetLayout,
    sl: &SceneLayout,
    targets: &Targets,
) -> Result<BTreeMap<u32, Vec<Det>>, EvalError> {
    if p.oracle_masks {
        oracle_detections(sl, targets)
    } else {
        let path = match &p.detections {
            Some(d) => d.clone(),
            None => default_detections(layout, &p.split)?,
        };
        file_detections(p.scene_id, &path, targets)
    }
}

fn oracle_detections(
    sl: &SceneLayout,
    targets: &Targets,
) -> Result<BTreeMap<u32, Vec<Det>>, EvalError> {
    let mut dets: BTreeMap<u32, Vec<Det>> = BTreeMap::new();
    for (im_id, insts) in &read_scene_gt(&sl.scene_gt())? {
        if !targets.contains_key(im_id) {
            continue;
        }
        for (gt_id, g) in insts.iter().enumerate() {
            let mp = sl.mask_visib(*im_id, gt_id);
            let m = Mask::read_png(&mp)?;
            if let Some(bbox) = crate::coarse::bbox_of(&m.data, m.width) {
                dets.entry(*im_id).or_default().push(Det {
                    obj_id: g.obj_id,
                    score: 1.0,
                    bbox,
                    mask: m.data,
                });
            }
        }
    }
    Ok(dets)
}

fn file_detections(
    scene_id: u32,
    path: &std::path::Path,
    targets: &Targets,
) -> Result<BTreeMap<u32, Vec<Det>>, EvalError> {
    let mut dets: BTreeMap<u32, Vec<Det>> = BTreeMap::new();
    for (i, d) in x0_bop::detections::read_detections(path)?
        .into_iter()
        .enumerate()
    {
        if d.scene_id != scene_id || !targets.contains_key(&d.image_id) {
            continue;
        }
        let Some(seg) = &d.segmentation else {
            return Err(EvalError::BadInput(format!(
                "{}: [{i}] has no segmentation; x0 needs detection masks",
                path.display()
            )));
        };
        let mask = seg
            .decode()
            .map_err(|m| EvalError::BadInput(format!("{}: [{i}]: {m}", path.display())))?;
        dets.entry(d.image_id).or_default().push(Det {
            obj_id: d.category_id,
            score: d.score,
            bbox: d.bbox,
            mask,
        });
    }
    Ok(dets)
}

/// Keep, per image and target object, the best `inst_count + extra` detections (bop19; every
/// detection for bop24), best score first. Returns the objects that are still detected.
pub(super) fn keep_best(
    dets: &mut BTreeMap<u32, Vec<Det>>,
    targets: &Targets,
    task: Task,
    extra: usize,
) -> BTreeSet<u32> {
    let mut needed_objs = BTreeSet::new();
    for (im_id, list) in dets.iter_mut() {
        let want = &targets[im_id];
        list.sort_by(|a, b| b.score.total_cmp(&a.score));
        let mut kept: BTreeMap<u32, usize> = BTreeMap::new();
        list.retain(|d| {
            let limit = match task {
                Task::Bop19 => match want.get(&d.obj_id) {
                    Some(n) => *n as usize + extra,
                    None => 0,
                },
                Task::Bop24 => usize::MAX,
            };
            let c = kept.entry(d.obj_id).or_default();
            *c += 1;
            *c <= limit
        });
        needed_objs.extend(list.iter().map(|d| d.obj_id));
    }
    needed_objs
}

/// A detection with its mask, before localisation.
pub(super) struct Det {
    pub obj_id: u32,
    pub score: f64,
    /// x, y, w, h (pixels).
    pub bbox: [f64; 4],
    /// Row-major, the image's size.
    pub mask: Vec<bool>,
}

/// Whether a detections file's stem names `split`: `METHOD_DATASET-SPLIT`, or the official
/// files' `METHOD_DATASET-SPLIT_ID` (e.g. `cnos-fastsam_ycbv-test_8fe0af7b-….json`).
fn names_split(stem: &str, split: &str) -> bool {
    let Some((_, rest)) = stem.split_once('_') else {
        return false;
    };
    let tail = format!("-{split}");
    rest.ends_with(&tail) || rest.contains(&format!("{tail}_"))
}

/// The default detections file of `split` in `default_detections/` (the first by name).
pub fn default_detections(layout: &DatasetLayout, split: &str) -> Result<PathBuf, EvalError> {
    let dir = layout.default_detections_dir();
    let mut found: Vec<PathBuf> = std::fs::read_dir(&dir)
        .map_err(|e| {
            EvalError::BadInput(format!(
                "{}: {e}; give the detections file explicitly, or use oracle masks",
                dir.display()
            ))
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().is_some_and(|x| x == "json")
                && p.file_stem()
                    .is_some_and(|s| names_split(&s.to_string_lossy(), split))
        })
        .collect();
    found.sort();
    found.into_iter().next().ok_or_else(|| {
        EvalError::BadInput(format!(
            "{}: no detections file named METHOD_DATASET-{split}[_ID].json; pass --detections FILE",
            dir.display()
        ))
    })
}

/// The image's depth in mm (0 = no reading) if the scene has a depth image for it: the raw
/// 16-bit values times the image's `depth_scale` from scene_camera.json.
pub(super) fn read_depth(
    sl: &SceneLayout,
    camera: &SceneCamera,
    im_id: u32,
    width: u32,
    height: u32,
) -> Result<Option<Vec<f32>>, EvalError> {
    let Ok(path) = sl.find_image("depth", im_id) else {
        return Ok(None);
    };
    let d = Gray16Image::read_png(&path)?;
    if (d.width, d.height) != (width, height) {
        return Err(EvalError::BadInput(format!(
            "{}: a {}x{} depth image for a {width}x{height} RGB image",
            path.display(),
            d.width,
            d.height
        )));
    }
    let Some(scale) = camera.get(&im_id).and_then(|c| c.depth_scale) else {
        return Err(EvalError::BadInput(format!(
            "{}: image {im_id} has a depth image but no depth_scale (expected a positive \
             number, mm per depth unit)",
            sl.scene_camera().display()
        )));
    };
    Ok(Some(
        d.data.iter().map(|&v| (v as f64 * scale) as f32).collect(),
    ))
}

#[cfg(test)]
mod name_tests {
    use super::names_split;

    #[test]
    fn official_and_short_detection_file_names_name_their_split() {
        assert!(names_split("x0synth-gtnoise_tiny-test", "test"));
        assert!(names_split(
            "cnos-fastsam_ycbv-test_8fe0af7b-eb2c-4f39-a4d9-5f4a1d2e8d7c",
            "test"
        ));
        assert!(names_split("cnos-fastsamsam_hopev2-val_ab12", "val"));
        assert!(!names_split("cnos-fastsam_ycbv-test_8fe0af7b", "val"));
        assert!(!names_split("cnos-fastsam_ycbv-testx", "test"));
        assert!(!names_split("no-underscore-test", "test"));
    }
}
