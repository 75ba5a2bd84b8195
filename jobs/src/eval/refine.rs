//! Agent B: render-and-compare refinement of an object-to-camera pose with the 3DGS model and
//! the kernels' se(3) pose gradient. The loss over a crop is `L1(rgb on the mask) +
//! w · L1(alpha, mask)`; Adam on a left-multiplied twist ξ = (ρ, φ), a few tens of iterations
//! with early stop. The coarse pose is kept unless the loss improves.

use serde::{Deserialize, Serialize};
use x0_kernels::engine::Engine;
use x0_kernels::splat::{Camera, Gaussians, PixelGrads, Pose};

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct RefineConfig {
    pub iterations: usize,
    /// Stop after this many iterations without a 0.1% improvement.
    pub patience: usize,
    pub mask_weight: f64,
    /// Step sizes: rotation (rad) and translation (fraction of the depth).
    pub lr_rot: f64,
    pub lr_trans: f64,
}

impl Default for RefineConfig {
    fn default() -> Self {
        RefineConfig {
            iterations: 30,
            patience: 8,
            mask_weight: 1.0,
            lr_rot: 0.01,
            lr_trans: 0.004,
        }
    }
}

/// The crop a refinement compares against: its camera (intrinsics of the crop), RGB (0..1)
/// and object mask.
pub struct Target<'a> {
    pub cam: Camera,
    pub rgb: &'a [f32],
    pub mask: &'a [bool],
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RefineReport {
    pub iterations: usize,
    pub loss_start: f64,
    pub loss_end: f64,
    /// Silhouette IoU of the returned pose against the mask.
    pub iou: f64,
    pub improved: bool,
}

/// The loss at `pose` and its pixel gradients; also the silhouette IoU.
fn loss_and_grads(
    out: &x0_kernels::splat::RenderOutput,
    t: &Target,
    w_mask: f64,
) -> (f64, PixelGrads, f64) {
    let n = t.mask.len();
    let inside = t.mask.iter().filter(|&&m| m).count().max(1) as f64;
    let mut dl = PixelGrads {
        color: vec![0.0; n * 3],
        alpha: vec![0.0; n],
        depth: vec![0.0; n],
    };
    let mut loss = 0.0;
    let (mut inter, mut union) = (0usize, 0usize);
    for i in 0..n {
        let m = t.mask[i];
        if m {
            for c in 0..3 {
                let d = out.color[i * 3 + c] - t.rgb[i * 3 + c];
                loss += d.abs() as f64 / (3.0 * inside);
                dl.color[i * 3 + c] = (d.signum() as f64 / (3.0 * inside)) as f32;
            }
        }
        let d = out.alpha[i] - m as u8 as f32;
        loss += w_mask * d.abs() as f64 / inside;
        dl.alpha[i] = (w_mask * d.signum() as f64 / inside) as f32;
        let a = out.alpha[i] > 0.5;
        inter += (a && m) as usize;
        union += (a || m) as usize;
    }
    (loss, dl, inter as f64 / union.max(1) as f64)
}

/// The render-and-compare loss of `g` at `pose` (L1 of the colour on the mask plus
/// `mask_weight` × L1 of the silhouette) and the silhouette IoU: the verification score of a
/// candidate pose. A failed render scores (∞, 0).
pub fn render_score(
    engine: &Engine,
    g: &Gaussians,
    t: &Target,
    pose: &Pose,
    mask_weight: f64,
) -> (f64, f64) {
    match engine.render(g, &t.cam, pose, [0.0; 3]) {
        Ok(out) => {
            let (l, _, iou) = loss_and_grads(&out, t, mask_weight);
            (l, iou)
        }
        Err(_) => (f64::INFINITY, 0.0),
    }
}

pub fn refine(
    engine: &Engine,
    g: &Gaussians,
    target: &Target,
    start: &Pose,
    cfg: &RefineConfig,
) -> Result<(Pose, RefineReport), String> {
    let depth = start.t[2].abs().max(1.0);
    let lr = [
        cfg.lr_trans * depth,
        cfg.lr_trans * depth,
        cfg.lr_trans * depth,
        cfg.lr_rot,
        cfg.lr_rot,
        cfg.lr_rot,
    ];
    let (b1, b2, eps) = (0.9, 0.999, 1e-12);
    let (mut m, mut v) = ([0.0f64; 6], [0.0f64; 6]);
    let mut pose = *start;
    let mut best = (*start, f64::INFINITY, 0.0);
    let mut loss_start = f64::NAN;
    let mut since = 0;
    let mut it = 0;
    while it < cfg.iterations {
        let mut cur = (0.0, 0.0);
        let (_, gr) = engine
            .render_then_backward(g, &target.cam, &pose, [0.0; 3], &mut |out| {
                let (l, dl, iou) = loss_and_grads(out, target, cfg.mask_weight);
                cur = (l, iou);
                dl
            })
            .map_err(|e| e.to_string())?;
        if it == 0 {
            loss_start = cur.0;
        }
        if cur.0 < best.1 * 0.999 {
            best = (pose, cur.0, cur.1);
            since = 0;
        } else {
            if cur.0 < best.1 {
                best = (pose, cur.0, cur.1);
            }
            since += 1;
            if since >= cfg.patience {
                break;
            }
        }
        it += 1;
        let decay = 1.0 - 0.7 * it as f64 / cfg.iterations.max(1) as f64;
        let mut xi = [0.0; 6];
        for k in 0..6 {
            let gk = gr.pose[k];
            if !gk.is_finite() {
                return Ok((*start, report(it, loss_start, loss_start, 0.0, false)));
            }
            m[k] = b1 * m[k] + (1.0 - b1) * gk;
            v[k] = b2 * v[k] + (1.0 - b2) * gk * gk;
            let mh = m[k] / (1.0 - b1.powi(it as i32));
            let vh = v[k] / (1.0 - b2.powi(it as i32));
            xi[k] = -lr[k] * decay * mh / (vh.sqrt() + eps);
        }
        pose = pose.left_perturb(xi);
    }
    let improved = best.1 < loss_start;
    if !improved {
        return Ok((*start, report(it, loss_start, loss_start, best.2, false)));
    }
    Ok((best.0, report(it, loss_start, best.1, best.2, true)))
}

fn report(iterations: usize, start: f64, end: f64, iou: f64, improved: bool) -> RefineReport {
    RefineReport {
        iterations,
        loss_start: start,
        loss_end: end,
        iou,
        improved,
    }
}
