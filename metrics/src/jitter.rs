//! Jitter of pose estimates over video frames: the mean frame-to-frame acceleration of the
//! estimated pose against the ground truth's. For every single-instance object and every three
//! consecutive frames k−1, k, k+1 with an estimate (the best-scored one per image),
//! translation acceleration a_k = t_{k+1} − 2 t_k + t_{k−1} (mm per frame²) and rotation
//! acceleration α_k = log(R_{k+1} R_kᵀ) − log(R_k R_{k−1}ᵀ) (deg per frame²); jitter is the mean of
//! ‖a_est − a_gt‖ and of ‖α_est − α_gt‖. Each estimate's rotation is first mapped through the
//! object's symmetry closest to the GT (as MSSD does), so that switching between equivalent
//! poses is not counted.

use nalgebra::{Matrix3, Vector3};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;
use x0_bop::layout::DatasetLayout;
use x0_bop::models::read_models_info;
use x0_bop::results::read_results;
use x0_bop::scene::SceneAnnotations;
use x0_core::geom::so3_log;

#[derive(Clone, Debug, Default, Serialize)]
pub struct JitterReport {
    /// Frame triples measured.
    pub triples: usize,
    /// Mean ‖a_est − a_gt‖ in mm / frame².
    pub translation_mm: f64,
    /// Mean ‖α_est − α_gt‖ in degrees / frame².
    pub rotation_deg: f64,
    /// The ground truth's own mean acceleration (how smooth the true motion is).
    pub gt_translation_mm: f64,
    pub gt_rotation_deg: f64,
}

/// A rotation and a translation (mm).
type Rt = (Matrix3<f64>, Vector3<f64>);
/// A score with its pose.
type Scored = (f64, Matrix3<f64>, Vector3<f64>);

/// Jitter of `results` against the dataset's GT (`split` folder).
pub fn jitter(
    results: &Path,
    dataset: &Path,
    split: &str,
) -> Result<JitterReport, x0_bop::BopError> {
    let layout = DatasetLayout::new(dataset);
    let mut info_path = layout.models_eval_dir().join("models_info.json");
    if !info_path.is_file() {
        info_path = layout.models_dir().join("models_info.json");
    }
    let info = read_models_info(&info_path)?;
    let syms: BTreeMap<u32, Vec<Matrix3<f64>>> = info
        .iter()
        .map(|(o, i)| {
            (
                *o,
                super::pose_error::symmetry_transformations(i, 0.01)
                    .into_iter()
                    .map(|s| s.r)
                    .collect(),
            )
        })
        .collect();
    // Best-scored estimate per (scene, object, image).
    let mut best: BTreeMap<(u32, u32), BTreeMap<u32, Scored>> = BTreeMap::new();
    for e in read_results(results)? {
        let slot = best.entry((e.scene_id, e.obj_id)).or_default();
        let cur = slot.get(&e.im_id).map(|b| b.0).unwrap_or(f64::NEG_INFINITY);
        if e.score > cur {
            slot.insert(
                e.im_id,
                (
                    e.score,
                    Matrix3::from_row_slice(&e.r),
                    Vector3::new(e.t[0], e.t[1], e.t[2]),
                ),
            );
        }
    }
    let mut scenes: BTreeMap<u32, SceneAnnotations> = BTreeMap::new();
    let mut rep = JitterReport::default();
    for ((scene_id, obj_id), per_im) in &best {
        if !scenes.contains_key(scene_id) {
            scenes.insert(
                *scene_id,
                SceneAnnotations::load_from(&layout.scene_layout(split, *scene_id))?,
            );
        }
        let scene = &scenes[scene_id];
        let gt_of = |im: u32| -> Option<Rt> {
            let list = scene.gt.get(&im)?;
            let mut it = list.iter().filter(|g| g.obj_id == *obj_id);
            let g = it.next()?;
            if it.next().is_some() {
                return None; // several instances: which one an estimate is, is ambiguous
            }
            let p = g.pose();
            Some((p.r, p.t))
        };
        let sym = syms
            .get(obj_id)
            .cloned()
            .unwrap_or_else(|| vec![Matrix3::identity()]);
        // Symmetry-resolved estimates and their GT, per image.
        let mut seq: BTreeMap<u32, (Rt, Rt)> = BTreeMap::new();
        for (im, (_, r, t)) in per_im {
            let Some(g) = gt_of(*im) else { continue };
            let r_best = sym
                .iter()
                .map(|s| r * s)
                .min_by(|a, b| {
                    let da = (a * g.0.transpose()).trace();
                    let db = (b * g.0.transpose()).trace();
                    db.total_cmp(&da)
                })
                .unwrap_or(*r);
            seq.insert(*im, ((r_best, *t), g));
        }
        for (&k, cur) in &seq {
            let (Some(prev), Some(next)) = (seq.get(&(k.wrapping_sub(1))), seq.get(&(k + 1)))
            else {
                continue;
            };
            if k == 0 {
                continue;
            }
            let acc = |p: &Rt, c: &Rt, n: &Rt| {
                (
                    n.1 - 2.0 * c.1 + p.1,
                    so3_log(&(n.0 * c.0.transpose())) - so3_log(&(c.0 * p.0.transpose())),
                )
            };
            let (ae, be) = acc(&prev.0, &cur.0, &next.0);
            let (ag, bg) = acc(&prev.1, &cur.1, &next.1);
            rep.triples += 1;
            rep.translation_mm += (ae - ag).norm();
            rep.rotation_deg += (be - bg).norm().to_degrees();
            rep.gt_translation_mm += ag.norm();
            rep.gt_rotation_deg += bg.norm().to_degrees();
        }
    }
    if rep.triples > 0 {
        let n = rep.triples as f64;
        rep.translation_mm /= n;
        rep.rotation_deg /= n;
        rep.gt_translation_mm /= n;
        rep.gt_rotation_deg /= n;
    }
    Ok(rep)
}
