//! Results files made from a dataset's ground truth (like the toolkit's
//! `create_pose_results_file_from_gt.py`): a perfect or perturbed submission for checking the
//! validator, the metrics and the merge.

use super::layout::DatasetLayout;
use super::results::Estimate;
use super::scene::{SceneAnnotations, read_targets_bop19, read_targets_bop24, targets_are_bop19};
use super::{BopError, Result};
use nalgebra::Vector3;
use std::collections::BTreeMap;
use std::path::Path;
use x0_core::geom::{Pose, axis_angle};
use x0_core::rng::Rng;

/// Gaussian perturbation of the GT poses.
#[derive(Clone, Copy, Debug, Default)]
pub struct Perturbation {
    /// Standard deviation of the rotation angle (degrees) about a random axis.
    pub rot_deg: f64,
    /// Standard deviation per translation axis (mm).
    pub trans_mm: f64,
    pub seed: u64,
}

/// One estimate per GT instance the targets ask for: for bop19 targets, the `inst_count`
/// instances of the object with the highest visibility; for bop24 targets, every instance in
/// the image. Rows are sorted by scene, image, object; every image gets `time` seconds.
pub fn results_from_gt(
    root: &Path,
    split: &str,
    targets: &Path,
    noise: &Perturbation,
    time: f64,
) -> Result<Vec<Estimate>> {
    let layout = DatasetLayout::new(root);
    let mut rng = Rng::new(noise.seed);
    // (scene, im) -> optional per-object counts (None: all instances).
    let mut wanted: BTreeMap<(u32, u32), Option<BTreeMap<u32, u32>>> = BTreeMap::new();
    if targets_are_bop19(targets)? {
        for t in read_targets_bop19(targets)? {
            wanted
                .entry((t.scene_id, t.im_id))
                .or_insert_with(|| Some(BTreeMap::new()))
                .as_mut()
                .expect("bop19")
                .insert(t.obj_id, t.inst_count);
        }
    } else {
        for t in read_targets_bop24(targets)? {
            wanted.insert((t.scene_id, t.im_id), None);
        }
    }
    let mut scenes: BTreeMap<u32, SceneAnnotations> = BTreeMap::new();
    let mut out = Vec::new();
    for ((scene_id, im_id), objs) in wanted {
        let scene = match scenes.entry(scene_id) {
            std::collections::btree_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::btree_map::Entry::Vacant(e) => e.insert(SceneAnnotations::load_from(
                &layout.scene_layout(split, scene_id),
            )?),
        };
        let gts = scene.gt.get(&im_id).ok_or_else(|| {
            BopError::invalid(
                targets,
                format!(
                    "target scene {scene_id} image {im_id} is not in that scene's scene_gt.json"
                ),
            )
        })?;
        let visib = |gt_id: usize| -> f64 {
            scene
                .gt_info
                .as_ref()
                .and_then(|i| i.get(&im_id))
                .and_then(|v| v.get(gt_id))
                .map_or(1.0, |g| g.visib_fract)
        };
        let mut chosen: Vec<usize> = Vec::new();
        match &objs {
            None => chosen.extend((0..gts.len()).filter(|&g| !gts[g].is_placeholder())),
            Some(counts) => {
                for (&obj_id, &n) in counts {
                    let mut ids: Vec<usize> = (0..gts.len())
                        .filter(|&g| gts[g].obj_id == obj_id && !gts[g].is_placeholder())
                        .collect();
                    ids.sort_by(|&a, &b| visib(b).total_cmp(&visib(a)));
                    chosen.extend(ids.into_iter().take(n as usize));
                }
            }
        }
        chosen.sort_by_key(|&g| (gts[g].obj_id, g));
        for g in chosen {
            let mut pose = gts[g].pose();
            if noise.rot_deg > 0.0 || noise.trans_mm > 0.0 {
                let axis = Vector3::new(rng.normal(), rng.normal(), rng.normal());
                let angle = (rng.normal() * noise.rot_deg).to_radians();
                let dr = if axis.norm() > 1e-12 {
                    axis_angle(axis, angle)
                } else {
                    nalgebra::Matrix3::identity()
                };
                let dt = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * noise.trans_mm;
                pose = Pose::new(pose.r * dr, pose.t + dt);
            }
            out.push(Estimate {
                scene_id,
                im_id,
                obj_id: gts[g].obj_id,
                score: visib(g).clamp(0.0, 1.0),
                r: pose.r_row_major(),
                t: pose.t_array(),
                time,
            });
        }
    }
    Ok(out)
}
