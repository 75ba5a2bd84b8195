//! The second step of `evaluate`: every evaluated estimate's raw errors (MSSD, MSPD, VSD per
//! τ) against each GT instance of its object in its image, per target image in parallel, in the
//! toolkit's order.

use crate::load::{Loaded, Model, TargetImage};
use crate::pose_error::{self, Intrinsics, RT};
use crate::{ErrorKind, EvalError, Task};
use rayon::prelude::*;
use std::collections::HashMap;
use x0_bop::results::Estimate;
use x0_bop::scene::camera_k;
use x0_render::Camera;

/// Per-estimate raw errors: per GT of the same object, the error values per type.
pub(crate) struct RawErrors {
    pub scene_id: u32,
    pub im_id: u32,
    pub obj_id: u32,
    pub est_id: usize,
    pub score: f64,
    /// gt_id → (mssd, mspd, vsd per τ)
    pub gts: Vec<(usize, f64, f64, Vec<f64>)>,
}

/// (scene, image, object) → (est_id, estimate) in load order.
type EstimateGroups<'a> = HashMap<(u32, u32, u32), Vec<(usize, &'a Estimate)>>;

/// The raw errors of every evaluated estimate, target image by target image.
pub(crate) fn raw_errors(
    l: &Loaded,
    task: Task,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Vec<Vec<RawErrors>>, EvalError> {
    let mut groups: EstimateGroups = HashMap::new();
    for e in &l.ests {
        let g = groups.entry((e.scene_id, e.im_id, e.obj_id)).or_default();
        let id = g.len();
        g.push((id, e));
    }
    let done = std::sync::atomic::AtomicUsize::new(0);
    let total = l.ordered.len();
    l.ordered
        .par_iter()
        .map(|t| {
            let errors = image_errors(l, task, &groups, t);
            progress(
                done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1,
                total,
            );
            errors
        })
        .collect()
}

/// One target image's view of the scene: intrinsics, camera and (for VSD) the test depth's
/// distance image.
struct View {
    intr: Intrinsics,
    cam: Camera,
    dist_test: Option<Vec<f64>>,
}

fn view(l: &Loaded, t: &TargetImage) -> Result<View, EvalError> {
    let a = &l.scenes[&t.scene_id];
    let sl = &a.files;
    let k = camera_k(&sl.scene_camera(), &a.camera, t.im_id)?;
    let intr = Intrinsics {
        k: nalgebra::Matrix3::from_row_slice(&k),
    };
    let cam = Camera::from_k(&k, l.im_size.0, l.im_size.1);
    let dist_test = if l.wants(ErrorKind::Vsd) {
        let depth = x0_bop::image::Gray16Image::read_png(&sl.depth(t.im_id))?;
        if (depth.width, depth.height) != l.im_size {
            return Err(EvalError::Input(format!(
                "{}: depth is {}x{}, the dataset's image size is {}x{}",
                sl.depth(t.im_id).display(),
                depth.width,
                depth.height,
                l.im_size.0,
                l.im_size.1
            )));
        }
        let scale = a.camera[&t.im_id].depth_scale.unwrap_or(1.0) as f32;
        let z: Vec<f32> = depth.data.iter().map(|&v| v as f32 * scale).collect();
        Some(pose_error::depth_to_dist(&z, &cam))
    } else {
        None
    };
    Ok(View {
        intr,
        cam,
        dist_test,
    })
}

fn image_errors(
    l: &Loaded,
    task: Task,
    groups: &EstimateGroups,
    t: &TargetImage,
) -> Result<Vec<RawErrors>, EvalError> {
    let v = view(l, t)?;
    let mut gt_dist_cache: HashMap<usize, Vec<f64>> = HashMap::new();
    let mut out = Vec::new();
    for &(obj_id, n) in &t.objects {
        let Some(group) = groups.get(&(t.scene_id, t.im_id, obj_id)) else {
            continue;
        };
        let mut sorted: Vec<&(usize, &Estimate)> = group.iter().collect();
        sorted.sort_by(|a, b| b.1.score.total_cmp(&a.1.score));
        if task == Task::Bop19 {
            sorted.truncate(n as usize);
        }
        let model = l.models.get(&obj_id).ok_or_else(|| {
            EvalError::Invalid(format!(
                "object {obj_id} is not one of the dataset's objects"
            ))
        })?;
        for (est_id, e) in sorted {
            out.push(estimate_errors(
                l,
                task,
                &v,
                t,
                model,
                (*est_id, e),
                &mut gt_dist_cache,
            ));
        }
    }
    Ok(out)
}

/// One estimate's errors against each GT of its object in the image.
fn estimate_errors(
    l: &Loaded,
    task: Task,
    v: &View,
    t: &TargetImage,
    model: &Model,
    (est_id, e): (usize, &Estimate),
    gt_dist_cache: &mut HashMap<usize, Vec<f64>>,
) -> RawErrors {
    let est = RT::from_bop(&e.r, &e.t);
    let mut rec = RawErrors {
        scene_id: t.scene_id,
        im_id: t.im_id,
        obj_id: e.obj_id,
        est_id,
        score: e.score,
        gts: Vec::new(),
    };
    let dist_est = v.dist_test.as_ref().map(|_| {
        pose_error::depth_to_dist(&pose_error::render_depth(&model.mesh, &est, &v.cam), &v.cam)
    });
    let gts = &l.scenes[&t.scene_id].gt[&t.im_id];
    for (gt_id, g) in gts.iter().enumerate() {
        if g.obj_id != e.obj_id {
            continue;
        }
        let gt = RT::from_bop(&g.cam_r_m2c, &g.cam_t_m2c);
        let mssd = if l.wants(ErrorKind::Mssd) || task == Task::Bop24 {
            if (est.t - gt.t).norm() >= model.diameter {
                f64::INFINITY
            } else {
                pose_error::mssd(&est, &gt, &model.pts, &model.syms)
            }
        } else {
            f64::NAN
        };
        let mspd = if l.wants(ErrorKind::Mspd) {
            pose_error::mspd(&est, &gt, &v.intr, &model.pts, &model.syms)
        } else {
            f64::NAN
        };
        let vsd = match (&v.dist_test, &dist_est) {
            (Some(dt), Some(de)) => {
                if !pose_error::overlapping_sphere_projections(0.5 * model.diameter, &est.t, &gt.t)
                {
                    vec![1.0; l.taus.len()]
                } else {
                    let dg = gt_dist_cache.entry(gt_id).or_insert_with(|| {
                        pose_error::depth_to_dist(
                            &pose_error::render_depth(&model.mesh, &gt, &v.cam),
                            &v.cam,
                        )
                    });
                    pose_error::vsd(dt, de, dg, l.vsd_delta, &l.taus, model.diameter)
                }
            }
            _ => Vec::new(),
        };
        rec.gts.push((gt_id, mssd, mspd, vsd));
    }
    rec
}
