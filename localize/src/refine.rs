//! Agent B: render-and-compare refinement of an object-to-camera pose with the 3DGS model and
//! the kernels' se(3) pose gradient. The loss over a crop is `L1(rgb on the mask) +
//! w · L1(alpha, mask)`, plus, where the scene has depth, a truncated L1 of the rendered
//! against the observed depth on the mask; Adam on a left-multiplied twist ξ = (ρ, φ), a few
//! tens of iterations with early stop. The coarse pose is kept unless the loss improves.

use serde::{Deserialize, Serialize};
use x0_kernels::engine::{Engine, Model};
use x0_kernels::splat::{Camera, Gaussians, PixelGrads, Pose, RenderOutput};

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RefineConfig {
    pub iterations: usize,
    /// Stop after this many iterations without a 0.1% improvement.
    pub patience: usize,
    pub mask_weight: f64,
    /// Step sizes: rotation (rad) and translation (fraction of the depth).
    pub lr_rot: f64,
    pub lr_trans: f64,
    /// Coarse-to-fine levels: the blur (crop pixels) of the colour and silhouette terms per
    /// level, 0 = full resolution. Empty = one full-resolution level.
    pub blur_levels: Vec<f64>,
}

impl Default for RefineConfig {
    fn default() -> Self {
        RefineConfig {
            iterations: 30,
            patience: 8,
            mask_weight: 1.0,
            lr_rot: 0.03,
            lr_trans: 0.004,
            blur_levels: vec![3.0, 1.5, 0.0],
        }
    }
}

/// The crop a refinement compares against: its camera (intrinsics of the crop), RGB (0..1)
/// and object mask.
pub struct Target<'a> {
    pub cam: Camera,
    pub rgb: &'a [f32],
    pub mask: &'a [bool],
    /// The crop's observed depth, where the scene has depth.
    pub depth: Option<TargetDepth<'a>>,
}

/// Observed depth of a crop and how it is weighed.
#[derive(Clone, Copy)]
pub struct TargetDepth<'a> {
    /// mm per crop pixel; 0 = no reading.
    pub mm: &'a [f32],
    /// The depth error (mm) that costs as much as the colour's full range; larger errors are
    /// truncated there (occluders, sensor holes).
    pub scale_mm: f64,
}

/// Pixels where a render's expected depth is trusted: its alpha is at least this.
const DEPTH_MIN_ALPHA: f32 = 0.5;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RefineReport {
    pub iterations: usize,
    pub loss_start: f64,
    pub loss_end: f64,
    /// Silhouette IoU of the returned pose against the mask.
    pub iou: f64,
    pub improved: bool,
}

/// Separable Gaussian blur of a row-major `side`² image with `ch` interleaved channels, zero
/// outside the image: a symmetric linear map, so it is also its own adjoint (what the
/// gradient of a loss on blurred images goes back through).
fn gaussian_blur(img: &[f32], side: usize, ch: usize, sigma: f64) -> Vec<f32> {
    let r = (2.5 * sigma).ceil() as i64;
    let k: Vec<f32> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp() as f32)
        .collect();
    let norm: f32 = k.iter().sum();
    let n = side as i64;
    let pass = |src: &[f32], horizontal: bool| -> Vec<f32> {
        let mut res = vec![0f32; src.len()];
        for y in 0..n {
            for x in 0..n {
                for c in 0..ch {
                    let mut acc = 0f32;
                    for (j, w) in k.iter().enumerate() {
                        let d = j as i64 - r;
                        let (xx, yy) = if horizontal { (x + d, y) } else { (x, y + d) };
                        if xx >= 0 && yy >= 0 && xx < n && yy < n {
                            acc += w * src[((yy * n + xx) as usize) * ch + c];
                        }
                    }
                    res[((y * n + x) as usize) * ch + c] = acc / norm;
                }
            }
        }
        res
    };
    pass(&pass(img, true), false)
}

/// A target's colour (masked) and mask, blurred by `sigma` crop pixels: the coarse levels of
/// the refinement, whose wider basin lets a pose 10–20° off find its way in.
struct Blurred {
    sigma: f64,
    rgb: Vec<f32>,
    mask: Vec<f32>,
}

impl Blurred {
    fn new(t: &Target, sigma: f64) -> Blurred {
        let side = t.cam.width as usize;
        let masked: Vec<f32> = (0..t.rgb.len())
            .map(|i| if t.mask[i / 3] { t.rgb[i] } else { 0.0 })
            .collect();
        let mask: Vec<f32> = t.mask.iter().map(|&m| m as u8 as f32).collect();
        Blurred {
            sigma,
            rgb: gaussian_blur(&masked, side, 3, sigma),
            mask: gaussian_blur(&mask, side, 1, sigma),
        }
    }
}

/// The loss at `pose` and its pixel gradients; also the silhouette IoU. With `blur`, the
/// colour and silhouette terms compare the blurred render (premultiplied colour, alpha) with
/// the blurred target instead.
fn loss_and_grads(
    out: &x0_kernels::splat::RenderOutput,
    t: &Target,
    w_mask: f64,
    blur: Option<&Blurred>,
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
    let hidden = occluded(out, t);
    // The silhouette's target: the mask, and where the render is hidden behind something the
    // depth sees in front of it (an occluder: the detection's mask stops there, the object
    // does not).
    let silhouette = |i: usize| t.mask[i] || hidden.as_ref().is_some_and(|h| h[i]);
    if let Some(b) = blur {
        let side = t.cam.width as usize;
        let bc = gaussian_blur(&out.color, side, 3, b.sigma);
        let ba = gaussian_blur(&out.alpha, side, 1, b.sigma);
        let occluded_mask = hidden.as_ref().map(|_| {
            let m: Vec<f32> = (0..n).map(|i| silhouette(i) as u8 as f32).collect();
            gaussian_blur(&m, side, 1, b.sigma)
        });
        let bm = occluded_mask.as_deref().unwrap_or(&b.mask);
        let (mut gc, mut ga) = (vec![0f32; n * 3], vec![0f32; n]);
        for i in 0..n {
            for c in 0..3 {
                let d = bc[i * 3 + c] - b.rgb[i * 3 + c];
                loss += d.abs() as f64 / (3.0 * inside);
                gc[i * 3 + c] = (d.signum() as f64 / (3.0 * inside)) as f32;
            }
            let d = ba[i] - bm[i];
            loss += w_mask * d.abs() as f64 / inside;
            ga[i] = (w_mask * d.signum() as f64 / inside) as f32;
        }
        dl.color = gaussian_blur(&gc, side, 3, b.sigma);
        dl.alpha = gaussian_blur(&ga, side, 1, b.sigma);
    }
    for i in 0..n {
        let m = t.mask[i];
        if blur.is_none() {
            if m {
                for c in 0..3 {
                    let d = out.color[i * 3 + c] - t.rgb[i * 3 + c];
                    loss += d.abs() as f64 / (3.0 * inside);
                    dl.color[i * 3 + c] = (d.signum() as f64 / (3.0 * inside)) as f32;
                }
            }
            let d = out.alpha[i] - silhouette(i) as u8 as f32;
            loss += w_mask * d.abs() as f64 / inside;
            dl.alpha[i] = (w_mask * d.signum() as f64 / inside) as f32;
        }
        if let Some(td) = &t.depth {
            let (obs, al) = (td.mm[i], out.alpha[i]);
            if m && obs > 0.0 && al >= DEPTH_MIN_ALPHA {
                // r = D/α − d_obs, with D = Σ wᵢ zᵢ the rendered (alpha-weighted) depth.
                let z = out.depth[i] / al;
                let r = (z - obs) as f64 / td.scale_mm;
                if r.abs() < 1.0 {
                    loss += r.abs() / inside;
                    let g = r.signum() / (td.scale_mm * inside);
                    dl.depth[i] = (g / al as f64) as f32;
                    dl.alpha[i] -= (g * z as f64 / al as f64) as f32;
                } else {
                    loss += 1.0 / inside;
                }
            }
        }
        let a = out.alpha[i] > 0.5;
        inter += (a && m) as usize;
        union += (a || m) as usize;
    }
    (loss, dl, inter as f64 / union.max(1) as f64)
}

/// The pixels outside the target's mask where the render covers the object (alpha at least
/// [`DEPTH_MIN_ALPHA`]) and the observed depth is in front of the rendered one by more than
/// half the depth scale: something occludes the object there. `None` without depth or where
/// there is no such pixel.
fn occluded(out: &x0_kernels::splat::RenderOutput, t: &Target) -> Option<Vec<bool>> {
    let td = t.depth.as_ref()?;
    let margin = 0.5 * td.scale_mm as f32;
    let hidden: Vec<bool> = (0..t.mask.len())
        .map(|i| {
            let (obs, al) = (td.mm[i], out.alpha[i]);
            !t.mask[i] && obs > 0.0 && al >= DEPTH_MIN_ALPHA && obs < out.depth[i] / al - margin
        })
        .collect();
    hidden.iter().any(|&h| h).then_some(hidden)
}

/// How the verification score weighs its terms besides the colour L1 (and the depth term
/// where the target has depth).
#[derive(Clone, Copy, Debug)]
pub struct ScoreWeights {
    /// × L1 of the silhouette.
    pub mask: f64,
    /// × (1 − NCC) of the colour over the whole overlap.
    pub ncc: f64,
    /// × (1 − the pooled local structure of the grey levels, [`crate::compare`]).
    pub structure: f64,
    /// Half-width (crop pixels) of the structure's windows.
    pub structure_radius: usize,
    /// The structure is taken at the best shift of the render by up to this many crop pixels.
    pub structure_shift: usize,
    /// Relight the render to the crop ([`crate::relight`]) before its colour is compared.
    pub relight: bool,
}

/// The render-and-compare loss of `g` at `pose` (L1 of the colour on the mask, `w.mask` ×
/// L1 of the silhouette, the depth term where the target has depth, `w.ncc` × (1 − NCC) of
/// the colour where render and mask overlap, `w.structure` × (1 − local structure)) and the
/// silhouette IoU: the verification score of a candidate pose. The correlations are what tell
/// apart poses that the silhouette and depth cannot (a box's half-turns): they ignore the
/// gain and offset a test image's lighting puts on the colours, the local one per window, so
/// a small print that the global statistic dilutes still counts. A failed render scores
/// (∞, 0).
pub fn render_score(
    engine: &Engine,
    g: &Model,
    t: &Target,
    pose: &Pose,
    w: &ScoreWeights,
) -> (f64, f64) {
    render_scores(engine, g, t, std::slice::from_ref(pose), w)[0]
}

/// [`render_score`] of each of `poses`, rendered as one batch of views
/// ([`Engine::render_views`]: the same renders, fewer launches and reads).
pub fn render_scores(
    engine: &Engine,
    g: &Model,
    t: &Target,
    poses: &[Pose],
    w: &ScoreWeights,
) -> Vec<(f64, f64)> {
    match engine.render_views(g, &t.cam, poses, [0.0; 3]) {
        Ok(outs) => outs
            .into_iter()
            .map(|out| score_render(out, t, w))
            .collect(),
        Err(_) => vec![(f64::INFINITY, 0.0); poses.len()],
    }
}

/// The verification score ([`render_score`]) of a render against the target.
fn score_render(out: RenderOutput, t: &Target, w: &ScoreWeights) -> (f64, f64) {
    let out = if w.relight {
        crate::relight::relight(&out, &t.cam, t.rgb, t.mask).unwrap_or(out)
    } else {
        out
    };
    let (l, _, iou) = loss_and_grads(&out, t, w.mask, None);
    let ncc = if w.ncc > 0.0 {
        colour_ncc(&out, t)
    } else {
        1.0
    };
    let structure = if w.structure > 0.0 {
        let side = t.cam.width as usize;
        // Nothing to compare (an untextured object): no term.
        crate::compare::render_structure(
            &out,
            t.rgb,
            t.mask,
            side,
            w.structure_radius,
            w.structure_shift,
        )
        .unwrap_or(1.0)
    } else {
        1.0
    };
    (
        l + w.ncc * (1.0 - ncc) + w.structure * (1.0 - structure),
        iou,
    )
}

/// Normalised cross-correlation of the rendered colour (un-premultiplied) with the crop's,
/// per channel over the pixels in the mask the render covers, averaged over channels; −1
/// where fewer than 16 pixels overlap or a channel is flat.
pub fn colour_ncc(out: &x0_kernels::splat::RenderOutput, t: &Target) -> f64 {
    let (mut n, mut sx, mut sy, mut sxx, mut syy, mut sxy) = (
        0.0f64,
        [0.0f64; 3],
        [0.0f64; 3],
        [0.0f64; 3],
        [0.0f64; 3],
        [0.0f64; 3],
    );
    for i in 0..t.mask.len() {
        let al = out.alpha[i];
        if !t.mask[i] || al < DEPTH_MIN_ALPHA {
            continue;
        }
        n += 1.0;
        for c in 0..3 {
            let (x, y) = (t.rgb[i * 3 + c] as f64, (out.color[i * 3 + c] / al) as f64);
            sx[c] += x;
            sy[c] += y;
            sxx[c] += x * x;
            syy[c] += y * y;
            sxy[c] += x * y;
        }
    }
    if n < 16.0 {
        return -1.0;
    }
    let mut ncc = 0.0;
    for c in 0..3 {
        let cov = sxy[c] / n - sx[c] * sy[c] / (n * n);
        let vx = sxx[c] / n - (sx[c] / n).powi(2);
        let vy = syy[c] / n - (sy[c] / n).powi(2);
        if vx <= 1e-10 || vy <= 1e-10 {
            return -1.0;
        }
        ncc += cov / (vx * vy).sqrt() / 3.0;
    }
    ncc
}

/// Moves `pose` along the viewing ray of its origin so that its rendered depth meets the
/// observed depth of the crop (the median difference over the pixels both cover): the
/// translation a silhouette alone leaves least certain. `None` without depth or overlap.
pub fn align_depth(engine: &Engine, g: &Model, t: &Target, pose: &Pose) -> Option<Pose> {
    align_depths(engine, g, t, std::slice::from_ref(pose))[0]
}

/// [`align_depth`] of each of `poses`, rendered as one batch of views (none rendered without
/// depth).
pub fn align_depths(engine: &Engine, g: &Model, t: &Target, poses: &[Pose]) -> Vec<Option<Pose>> {
    if t.depth.is_none() {
        return vec![None; poses.len()];
    }
    match engine.render_views(g, &t.cam, poses, [0.0; 3]) {
        Ok(outs) => outs
            .iter()
            .zip(poses)
            .map(|(out, p)| depth_aligned(out, t, p))
            .collect(),
        Err(_) => vec![None; poses.len()],
    }
}

/// `pose` moved along its ray by the median difference of the observed and `out`'s rendered
/// depth ([`align_depth`]).
fn depth_aligned(out: &RenderOutput, t: &Target, pose: &Pose) -> Option<Pose> {
    let td = t.depth.as_ref()?;
    let diff: Vec<f32> = (0..t.mask.len())
        .filter(|&i| t.mask[i] && td.mm[i] > 0.0 && out.alpha[i] >= DEPTH_MIN_ALPHA)
        .map(|i| td.mm[i] - out.depth[i] / out.alpha[i])
        .collect();
    moved_to_depth(pose, diff)
}

/// `pose` moved along its ray by the median of `diff` (observed minus rendered depth, mm,
/// one per pixel both cover); `None` with fewer than 16 pixels or an implausible move.
pub(crate) fn moved_to_depth(pose: &Pose, mut diff: Vec<f32>) -> Option<Pose> {
    if diff.len() < 16 || pose.t[2] <= 0.0 {
        return None;
    }
    let mid = diff.len() / 2;
    let (_, d, _) = diff.select_nth_unstable_by(mid, f32::total_cmp);
    let s = (pose.t[2] + *d as f64) / pose.t[2];
    if !(s.is_finite() && s > 0.2 && s < 5.0) {
        return None;
    }
    let mut p = *pose;
    for v in &mut p.t {
        *v *= s;
    }
    Some(p)
}

/// The mean of the model's Gaussian centres (object frame): the point a refinement turns the
/// object about and the coarse stage places and turns it by.
pub fn model_centre(g: &Gaussians) -> nalgebra::Vector3<f64> {
    let n = g.len().max(1) as f64;
    g.means.iter().fold(nalgebra::Vector3::zeros(), |acc, m| {
        acc + nalgebra::Vector3::new(m[0] as f64, m[1] as f64, m[2] as f64) / n
    })
}

/// Refines `start` by Adam, coarse to fine. The step is a rotation ω about the object's own
/// centre and a shift δ of that centre (the kernels' left-perturbation gradient, which
/// rotates about the camera, is mapped to it: g_δ = g_ρ, g_ω = g_φ − p_c × g_ρ), so that
/// turning the object does not also swing it across the image. The iterations are split evenly over
/// `cfg.blur_levels` (the last level takes the remainder), each level restarting Adam from
/// the best pose of the one before and stopping early after `patience` iterations without a
/// 0.1% gain. The result is kept only if its full-resolution loss is below the start's.
pub fn refine(
    engine: &Engine,
    g: &Model,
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
    let levels: Vec<Option<Blurred>> = if cfg.blur_levels.is_empty() {
        vec![None]
    } else {
        cfg.blur_levels
            .iter()
            .map(|&s| (s > 0.0).then(|| Blurred::new(target, s)))
            .collect()
    };
    let full_loss = |p: &Pose| -> Result<(f64, f64), String> {
        let out = engine
            .render(g, &target.cam, p, [0.0; 3])
            .map_err(|e| e.to_string())?;
        let (l, _, iou) = loss_and_grads(&out, target, cfg.mask_weight, None);
        Ok((l, iou))
    };
    let (loss_start, iou_start) = full_loss(start)?;
    let centre: [f64; 3] = model_centre(g).into();
    // Camera-space centre of the object at `p`.
    let p_c = |p: &Pose| -> [f64; 3] {
        std::array::from_fn(|i| (0..3).map(|j| p.r[i][j] * centre[j]).sum::<f64>() + p.t[i])
    };
    let (b1, b2, eps) = (0.9, 0.999, 1e-12);
    let mut pose = *start;
    let mut it = 0;
    let per_level = cfg.iterations / levels.len();
    for (li, blur) in levels.iter().enumerate() {
        let n_it = if li + 1 == levels.len() {
            cfg.iterations - per_level * li
        } else {
            per_level
        };
        let (mut m, mut v) = ([0.0f64; 6], [0.0f64; 6]);
        let mut best = (pose, f64::INFINITY);
        let mut since = 0;
        for k_it in 0..n_it {
            let mut cur = 0.0;
            let (_, gr) = engine
                .render_then_backward(g, &target.cam, &pose, [0.0; 3], &mut |out| {
                    let (l, dl, _) = loss_and_grads(out, target, cfg.mask_weight, blur.as_ref());
                    cur = l;
                    dl
                })
                .map_err(|e| e.to_string())?;
            it += 1;
            if cur < best.1 * 0.999 {
                best = (pose, cur);
                since = 0;
            } else {
                if cur < best.1 {
                    best = (pose, cur);
                }
                since += 1;
                if since >= cfg.patience {
                    break;
                }
            }
            let step = k_it + 1;
            let decay = 1.0 - 0.7 * step as f64 / n_it.max(1) as f64;
            let pc = p_c(&pose);
            let gp = gr.pose;
            let g_about_centre = [
                gp[0],
                gp[1],
                gp[2],
                gp[3] - (pc[1] * gp[2] - pc[2] * gp[1]),
                gp[4] - (pc[2] * gp[0] - pc[0] * gp[2]),
                gp[5] - (pc[0] * gp[1] - pc[1] * gp[0]),
            ];
            let mut xi = [0.0; 6];
            for k in 0..6 {
                let gk = g_about_centre[k];
                if !gk.is_finite() {
                    return Ok((*start, report(it, loss_start, loss_start, 0.0, false)));
                }
                m[k] = b1 * m[k] + (1.0 - b1) * gk;
                v[k] = b2 * v[k] + (1.0 - b2) * gk * gk;
                let mh = m[k] / (1.0 - b1.powi(step as i32));
                let vh = v[k] / (1.0 - b2.powi(step as i32));
                xi[k] = -lr[k] * decay * mh / (vh.sqrt() + eps);
            }
            // R' = Exp(ω) R, p_c' = p_c + δ, t' = p_c' − R' c.
            let (e, _) = x0_kernels::splat::se3_exp([0.0, 0.0, 0.0, xi[3], xi[4], xi[5]]);
            let r: [[f64; 3]; 3] = std::array::from_fn(|i| {
                std::array::from_fn(|j| (0..3).map(|k| e[i][k] * pose.r[k][j]).sum())
            });
            let t = std::array::from_fn(|i| {
                pc[i] + xi[i] - (0..3).map(|j| r[i][j] * centre[j]).sum::<f64>()
            });
            pose = Pose { r, t };
        }
        pose = best.0;
    }
    let (loss_end, iou) = full_loss(&pose)?;
    if loss_end >= loss_start {
        return Ok((*start, report(it, loss_start, loss_start, iou_start, false)));
    }
    Ok((pose, report(it, loss_start, loss_end, iou, true)))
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{camera, gt_pose, observe, textured_box};

    /// The observed crop as a target with depth (15 mm cost scale).
    fn depth_target<'a>(rgb: &'a [f32], mask: &'a [bool], depth: &'a [f32]) -> Target<'a> {
        Target {
            cam: camera(),
            rgb,
            mask,
            depth: Some(TargetDepth {
                mm: depth,
                scale_mm: 15.0,
            }),
        }
    }

    fn angle(a: &Pose, b: &Pose) -> f64 {
        let tr: f64 = (0..3)
            .flat_map(|i| (0..3).map(move |j| (i, j)))
            .map(|(i, j)| a.r[i][j] * b.r[i][j])
            .sum();
        ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees()
    }

    fn turned(p: &Pose, deg: f64, shift: [f64; 3]) -> Pose {
        // About the object's centre (the origin of the box): R' = Rz·R, t' = t + shift.
        let rz =
            nalgebra::Rotation3::from_euler_angles(0.0, 0.4 * deg.to_radians(), deg.to_radians());
        let r = nalgebra::Matrix3::from_fn(|i, j| p.r[i][j]);
        let r2 = rz.matrix() * r;
        Pose {
            r: std::array::from_fn(|i| std::array::from_fn(|j| r2[(i, j)])),
            t: std::array::from_fn(|i| p.t[i] + shift[i]),
        }
    }

    #[test]
    fn the_blur_is_its_own_adjoint() {
        let mut rng = x0_core::rng::Rng::new(3);
        let x: Vec<f32> = (0..32 * 32 * 3)
            .map(|_| rng.range(0.0, 1.0) as f32)
            .collect();
        let y: Vec<f32> = (0..32 * 32 * 3)
            .map(|_| rng.range(0.0, 1.0) as f32)
            .collect();
        let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(p, q)| (p * q) as f64).sum::<f64>();
        let bx = gaussian_blur(&x, 32, 3, 2.0);
        let by = gaussian_blur(&y, 32, 3, 2.0);
        let (l, r) = (dot(&bx, &y), dot(&x, &by));
        assert!((l - r).abs() < 1e-4 * l.abs(), "{l} vs {r}");
        // It smooths: the variance drops.
        let var = |a: &[f32]| {
            let m = a.iter().map(|&v| v as f64).sum::<f64>() / a.len() as f64;
            a.iter().map(|&v| (v as f64 - m).powi(2)).sum::<f64>() / a.len() as f64
        };
        assert!(var(&bx) < 0.5 * var(&x));
    }

    #[test]
    fn ncc_ignores_gain_and_offset_and_sees_a_turn() {
        let g = textured_box();
        let gt = gt_pose();
        let (rgb, mask, _) = observe(&g, &gt);
        let dimmed: Vec<f32> = rgb.iter().map(|&v| 0.6 * v + 0.1).collect();
        let t = Target {
            cam: camera(),
            rgb: &dimmed,
            mask: &mask,
            depth: None,
        };
        let at = |p: &Pose| {
            colour_ncc(
                &x0_kernels::splat::cpu::render(&g, &camera(), p, [0.0; 3]),
                &t,
            )
        };
        let same = at(&gt);
        assert!(same > 0.97, "{same}");
        let off = at(&turned(&gt, 25.0, [0.0; 3]));
        assert!(off < same - 0.2, "{off} vs {same}");
    }

    #[test]
    fn an_occluder_in_front_explains_the_missing_mask() {
        let engine = Engine::cpu("test");
        let g = textured_box();
        let gt = gt_pose();
        let (rgb, mask, depth) = observe(&g, &gt);
        // The crop's left half is hidden: the detection's mask stops at column 64. Behind it
        // the sensor sees either an occluder 100 mm in front of the object or a wall 100 mm
        // behind it.
        let cut: Vec<bool> = (0..mask.len()).map(|i| mask[i] && i % 128 >= 64).collect();
        let scene = |shift: f32| -> Vec<f32> {
            (0..mask.len())
                .map(|i| match (i % 128 >= 64, mask[i]) {
                    (true, true) => depth[i],
                    _ => gt.t[2] as f32 + shift,
                })
                .collect()
        };
        let (front, behind) = (scene(-100.0), scene(100.0));
        let w = ScoreWeights {
            mask: 1.0,
            ncc: 0.0,
            structure: 0.0,
            structure_radius: 4,
            structure_shift: 0,
            relight: false,
        };
        let score = |m: &[bool], d: &[f32]| {
            render_score(
                &engine,
                &Model::on_host(&g),
                &depth_target(&rgb, m, d),
                &gt,
                &w,
            )
            .0
        };
        let (occluded, visible) = (score(&cut, &front), score(&cut, &behind));
        // Behind an occluder the true pose costs about what it does unoccluded; before a wall
        // the part outside the mask is the pose's own error.
        let whole = score(&mask, &depth);
        assert!(occluded < whole + 0.1, "{occluded} vs {whole}");
        assert!(visible > occluded + 0.5, "{visible} vs {occluded}");
    }

    #[test]
    fn depth_alignment_finds_the_distance() {
        let engine = Engine::cpu("test");
        let g = textured_box();
        let gt = gt_pose();
        let (rgb, mask, depth) = observe(&g, &gt);
        let t = depth_target(&rgb, &mask, &depth);
        // 10% too close, as a silhouette's scale might put it.
        let mut near = gt;
        near.t = gt.t.map(|v| v * 0.9);
        let p = align_depth(&engine, &Model::on_host(&g), &t, &near).expect("overlap");
        let err = (0..3)
            .map(|i| (p.t[i] - gt.t[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(err < 3.0, "{err} mm from {:?}", p.t);
        let none = Target { depth: None, ..t };
        assert!(align_depth(&engine, &Model::on_host(&g), &none, &near).is_none());
    }

    #[test]
    fn refinement_turns_about_the_centre_back_to_the_pose() {
        let engine = Engine::cpu("test");
        let g = textured_box();
        let gt = gt_pose();
        let (rgb, mask, depth) = observe(&g, &gt);
        let t = depth_target(&rgb, &mask, &depth);
        let start = turned(&gt, 15.0, [4.0, -3.0, 10.0]);
        let (p, rep) = refine(
            &engine,
            &Model::on_host(&g),
            &t,
            &start,
            &RefineConfig::default(),
        )
        .unwrap();
        assert!(rep.improved && rep.loss_end < rep.loss_start, "{rep:?}");
        let (a0, a1) = (angle(&start, &gt), angle(&p, &gt));
        let te = (0..3)
            .map(|i| (p.t[i] - gt.t[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(a1 < 3.0 && a1 < 0.3 * a0, "rotation {a0:.1}° → {a1:.1}°");
        assert!(te < 4.0, "translation error {te:.1} mm");
    }
}
