//! Agent A: the coarse pose of one detection. Crop the detection at the templates' scale,
//! describe it, retrieve the templates whose patches it matches best (cosine top-k over the
//! bank on the engine), match patches into 2D–3D correspondences (mutual nearest neighbours
//! with a ratio test) and solve PnP + RANSAC per retrieved template and over all of them; the
//! candidates are verified by render-and-compare against the crop (colour, silhouette, and
//! depth where the scene has it). With depth, every candidate is first moved along its viewing
//! ray to meet the observed depth, which fixes the translation a silhouette leaves uncertain.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use x0_kernels::engine::Engine;
use x0_kernels::splat::{Camera, Gaussians, Pose};

use super::pnp::{RansacConfig, solve_ransac};
use super::refine::{Target, TargetDepth, align_depth, render_score};
use x0_onboard::bank::{CropFrame, FeatureBank, FeatureExtractor, Image, crop_square};

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CoarseConfig {
    /// The detection's box fills this fraction of the crop, as the object fills templates.
    pub crop_fill: f64,
    /// Templates retrieved per detection.
    pub top_templates: usize,
    /// Nearest bank patches per query patch for the template vote.
    pub vote_k: usize,
    /// Lowe's ratio on cosine distances.
    pub ratio: f64,
    /// RANSAC hypotheses per detection, shared across templates.
    pub hypotheses: usize,
    /// Candidates kept per detection before verification.
    pub max_candidates: usize,
    /// RANSAC threshold in patch strides (of the crop), converted to image pixels.
    pub threshold_strides: f64,
    /// In-plane turns of the crop tried against the templates (which keep the object's z up).
    pub in_plane_steps: usize,
    /// The depth error that costs as much as the colour's full range, as a fraction of the
    /// object's diameter (render-and-compare with depth).
    pub depth_scale_rel: f64,
    /// Weight of (1 − NCC) of the colour in the verification score.
    pub ncc_weight: f64,
    /// The best this many distinct candidates are also tried turned by the shape's
    /// self-similar turns ([`shape_turns`]), which a silhouette and depth cannot tell apart.
    pub turn_seeds: usize,
    /// The best this many distinct candidates (turned ones included) are polished by this
    /// many refinement iterations before the final comparison: a correct pose 15° off scores
    /// about as well as an exactly fitted wrong half-turn, a polished one clearly better.
    pub polish_seeds: usize,
    /// Refinement iterations of that polish.
    pub polish_iterations: usize,
    /// Candidates whose verification score is within this fraction of the best's count
    /// towards the spread U.
    pub spread_margin: f64,
    /// Two renders whose mean colour difference over their silhouettes is below this are
    /// the same view (a symmetry), not an ambiguity.
    pub twin_difference: f64,
    /// A shape turn whose renders of the model differ by less than this (mean over template
    /// views, [`turn_differences`]) is a symmetry of the object ([`Symmetry`]).
    pub symmetry_difference: f64,
    /// Adaptive routing's fast path (ε, η), set by the eval job: see [`coarse_pose`].
    #[serde(skip)]
    pub early_exit: Option<(f64, f64)>,
}

impl Default for CoarseConfig {
    fn default() -> Self {
        CoarseConfig {
            crop_fill: 0.8,
            top_templates: 4,
            vote_k: 5,
            ratio: 0.95,
            hypotheses: 256,
            max_candidates: 20,
            threshold_strides: 1.0,
            in_plane_steps: 8,
            depth_scale_rel: 0.2,
            ncc_weight: 0.2,
            turn_seeds: 3,
            polish_seeds: 2,
            polish_iterations: 10,
            spread_margin: 0.15,
            twin_difference: 0.04,
            symmetry_difference: 0.09,
            early_exit: None,
        }
    }
}

/// One detection to localise: the image, its intrinsics and the detection's mask and box.
pub struct Detection<'a> {
    pub rgb: &'a [u8],
    pub width: u32,
    pub height: u32,
    pub k: [f64; 9],
    pub mask: &'a [bool],
    /// x, y, w, h (pixels).
    pub bbox: [f64; 4],
    /// The image's depth (mm, 0 = no reading), where the scene has depth.
    pub depth: Option<&'a [f32]>,
}

/// The coarse estimate with what the router needs.
#[derive(Clone, Debug)]
pub struct Coarse {
    pub pose: Pose,
    /// Inlier ratio of the chosen candidate's correspondences.
    pub inlier_ratio: f64,
    pub inliers: usize,
    pub correspondences: usize,
    pub rms_px: f64,
    /// Silhouette IoU of the chosen candidate against the detection mask.
    pub iou: f64,
    /// Spread of the hypotheses: the largest rotation angle (rad) from the chosen candidate
    /// to any candidate whose verification score is within `spread_margin` of its score.
    pub spread_rad: f64,
    /// The chosen candidate's colour NCC against the crop.
    pub ncc: f64,
    pub candidates: usize,
    /// Mean NLL of the crop's descriptors under the object's density model (novelty S).
    pub novelty: f64,
    /// The crop (RGB, mask, camera) the refinement compares against.
    pub crop_rgb: Vec<f32>,
    pub crop_mask: Vec<bool>,
    pub crop_cam: Camera,
    /// The crop's depth (mm, 0 = no reading; empty without depth) and its cost scale (mm).
    pub crop_depth: Vec<f32>,
    pub depth_scale_mm: f64,
    /// Where the pose came from: `pnp`, `template` (template rotation and box-based
    /// translation) or `turn` (a better candidate turned by one of the shape's self-similar
    /// turns, [`shape_turns`]).
    pub source: &'static str,
    /// The best proposed candidate (before the turns and the polish) and its confidence
    /// IoU·√NCC: what the stage knew after verifying what the correspondences proposed.
    pub initial_pose: Pose,
    pub initial_confidence: f64,
    /// The stage stopped there (adaptive routing's fast path, see [`coarse_pose`]).
    pub early_exit: bool,
    /// Wall time of the stage's steps (ms): `match` (describe, retrieve, match, PnP),
    /// `verify` (depth alignment and scoring of the proposed candidates), `turns`, `polish`.
    pub stage_ms: Vec<(&'static str, f64)>,
}

impl Coarse {
    /// C: how well the verified pose explains the crop: its silhouette IoU, lowered when its
    /// colour does not correlate with the crop's.
    pub fn confidence(&self) -> f64 {
        self.iou * self.ncc.clamp(0.0, 1.0).sqrt()
    }

    /// The crop as a render-and-compare target.
    pub fn target(&self) -> Target<'_> {
        Target {
            cam: self.crop_cam,
            rgb: &self.crop_rgb,
            mask: &self.crop_mask,
            depth: (!self.crop_depth.is_empty()).then_some(TargetDepth {
                mm: &self.crop_depth,
                scale_mm: self.depth_scale_mm,
            }),
        }
    }
}

/// An object point (mm) and the image pixel it is seen at.
type Correspondence = (Vector3<f64>, [f64; 2]);

fn kpose(r: &Matrix3<f64>, t: &Vector3<f64>) -> Pose {
    x0_onboard::hull::to_kernel_pose(&x0_core::geom::Pose::new(*r, *t))
}

fn template_pose(a: &[f64; 12]) -> (Matrix3<f64>, Vector3<f64>) {
    (
        Matrix3::from_row_slice(&a[..9]),
        Vector3::new(a[9], a[10], a[11]),
    )
}

/// `[x, y, w, h]` of a row-major mask `w` pixels wide (w = x_max − x_min + 1), if any pixel
/// is set.
pub fn bbox_of(mask: &[bool], w: u32) -> Option<[f64; 4]> {
    let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0u32, 0u32);
    for (i, _) in mask.iter().enumerate().filter(|(_, m)| **m) {
        let (x, y) = (i as u32 % w, i as u32 / w);
        (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
    }
    (x0 <= x1).then(|| {
        [
            x0 as f64,
            y0 as f64,
            (x1 - x0 + 1) as f64,
            (y1 - y0 + 1) as f64,
        ]
    })
}

/// The principal axes of the model's Gaussian centres about `centre`: the variances along
/// them and the axes (columns).
fn principal_axes(model: &Gaussians, centre: &Vector3<f64>) -> (Vector3<f64>, Matrix3<f64>) {
    let n = model.len().max(1) as f64;
    let mut cov = Matrix3::zeros();
    for m in &model.means {
        let d = Vector3::new(m[0] as f64, m[1] as f64, m[2] as f64) - centre;
        cov += d * d.transpose() / n;
    }
    let eig = nalgebra::SymmetricEigen::new(cov);
    (eig.eigenvalues, eig.eigenvectors)
}

/// The turns (object frame, about `centre`) that map a box-like shape of the model's
/// Gaussian centres onto itself or close to it: the half-turns and the two quarter-turns about
/// each of its three principal axes (9 rotations). A silhouette and depth can hardly tell
/// these apart; colour can, once the pose is close.
pub fn shape_turns(model: &Gaussians, centre: &Vector3<f64>) -> Vec<Matrix3<f64>> {
    symmetry_turns(model, centre)
        .into_iter()
        .take(9)
        .map(|(_, f)| f)
        .collect()
}

/// How close the two variances across a principal axis must be (relative) for the shape to
/// count as round about it.
const ROUND_REL: f64 = 0.2;

/// The turns tried as symmetries, each with the index of its principal axis: the 9
/// [`shape_turns`] first (three per axis), then, about each axis across which the shape is
/// round (its two other variances within [`ROUND_REL`]), the turns of 3-, 5- and 6-fold
/// symmetry. An n-fold symmetry with n ≥ 3 makes the covariance across its axis isotropic,
/// so no other axis can have one: a regular n-gon prism's twins, which half- and
/// quarter-turns miss for n = 3, 5, 6.
pub fn symmetry_turns(model: &Gaussians, centre: &Vector3<f64>) -> Vec<(usize, Matrix3<f64>)> {
    use std::f64::consts::{FRAC_PI_2, PI, TAU};
    let (var, axes) = principal_axes(model, centre);
    let axis = |i: usize| nalgebra::Unit::new_normalize(axes.column(i).into_owned());
    let turn =
        |i: usize, angle: f64| *nalgebra::Rotation3::from_axis_angle(&axis(i), angle).matrix();
    let mut turns: Vec<(usize, Matrix3<f64>)> = (0..3)
        .flat_map(|i| [PI, FRAC_PI_2, -FRAC_PI_2].map(|a| (i, turn(i, a))))
        .collect();
    for i in 0..3 {
        let (a, b) = (var[(i + 1) % 3], var[(i + 2) % 3]);
        if (a - b).abs() > ROUND_REL * a.max(b) {
            continue;
        }
        let mut angles: Vec<f64> = Vec::new();
        for n in [3u32, 5, 6] {
            for k in 1..n {
                let a = TAU * k as f64 / n as f64;
                let a = if a > PI { a - TAU } else { a };
                let quarter = (a / FRAC_PI_2 - (a / FRAC_PI_2).round()).abs() < 1e-9;
                if !quarter && !angles.iter().any(|&b| (a - b).abs() < 1e-9) {
                    angles.push(a);
                }
            }
        }
        turns.extend(angles.into_iter().map(|a| (i, turn(i, a))));
    }
    turns
}

/// The model's own symmetries among its shape's turns ([`shape_turns`]), found by rendering
/// ([`turn_differences`]): a turn whose renders differ by less than `symmetry_difference`.
#[derive(Clone, Debug, Default)]
pub struct Symmetry {
    /// Object-frame turns about the model centre that render the model the same.
    pub turns: Vec<Matrix3<f64>>,
    /// Object-frame axes whose half- and quarter-turns are all symmetries: every turn about
    /// them is taken for one (a solid of revolution).
    pub axes: Vec<Vector3<f64>>,
    /// The model centre the turns are about (object frame, mm).
    pub centre: Vector3<f64>,
}

impl Symmetry {
    pub fn of_model(
        engine: &Engine,
        model: &Gaussians,
        bank: &FeatureBank,
        cfg: &CoarseConfig,
    ) -> Symmetry {
        let centre = super::refine::model_centre(model);
        let turns = symmetry_turns(model, &centre);
        let size = bank.template_size;
        let cam = Camera {
            fx: bank.template_k[0],
            fy: bank.template_k[1],
            cx: bank.template_k[2],
            cy: bank.template_k[3],
            width: size,
            height: size,
            near: 1.0,
            far: 1e6,
        };
        let n = bank.templates.len();
        let views: Vec<(Matrix3<f64>, Vector3<f64>)> = (0..n.min(8))
            .map(|i| template_pose(&bank.templates[i * n / n.min(8)].pose))
            .collect();
        let fs: Vec<Matrix3<f64>> = turns.iter().map(|(_, f)| *f).collect();
        let diffs = turn_differences(engine, model, &centre, &cam, &views, &fs);
        tracing::debug!(?diffs, "turn differences");
        Symmetry::from_differences(&turns, &diffs, cfg.symmetry_difference, centre)
    }

    /// The symmetries among `turns` (each with its axis index, as [`symmetry_turns`] gives
    /// them) whose render differences are under `threshold`. An axis all of whose turns are
    /// symmetries (its half- and quarter-turns and, where the shape is round about it, its
    /// 3-, 5- and 6-fold turns) is a solid of revolution's: every turn about it is.
    pub fn from_differences(
        turns: &[(usize, Matrix3<f64>)],
        diffs: &[f64],
        threshold: f64,
        centre: Vector3<f64>,
    ) -> Symmetry {
        let sym: Vec<bool> = diffs.iter().map(|&d| d < threshold).collect();
        let axes = (0..3)
            .filter_map(|i| {
                let on: Vec<(&Matrix3<f64>, bool)> = turns
                    .iter()
                    .zip(&sym)
                    .filter(|((a, _), _)| *a == i)
                    .map(|((_, f), &s)| (f, s))
                    .collect();
                // The axis from a turn off the half-turn, where the log is well defined.
                let (f, _) = on.get(1).filter(|_| on.iter().all(|&(_, s)| s))?;
                Some(x0_core::geom::so3_log(f).normalize())
            })
            .collect();
        Symmetry {
            turns: turns
                .iter()
                .zip(sym)
                .filter_map(|((_, f), s)| s.then_some(*f))
                .collect(),
            axes,
            centre,
        }
    }

    /// Whether rotation `b` is rotation `a` followed by one of the symmetries (within `tol`
    /// rad): the two poses render the same.
    pub fn is_twin(&self, a: &Matrix3<f64>, b: &Matrix3<f64>, tol: f64) -> bool {
        let rel = a.transpose() * b;
        self.turns
            .iter()
            .any(|f| x0_core::geom::rotation_angle_between(&rel, f) < tol)
            || self
                .axes
                .iter()
                .any(|ax| (rel * ax).dot(ax).clamp(-1.0, 1.0).acos() < tol)
    }

    /// The pose (R, t), or its twin by the symmetric turn that brings its rotation nearest to
    /// `anchor`: R f and t + R (c − f c), the same object seen the same.
    pub fn nearest_pose(
        &self,
        r: &Matrix3<f64>,
        t: &Vector3<f64>,
        anchor: &Matrix3<f64>,
    ) -> (Matrix3<f64>, Vector3<f64>) {
        let c = self.centre;
        self.turns
            .iter()
            .map(|f| (r * f, t + r * (c - f * c)))
            .chain(std::iter::once((*r, *t)))
            .min_by(|x, y| {
                x0_core::geom::rotation_angle_between(&x.0, anchor)
                    .total_cmp(&x0_core::geom::rotation_angle_between(&y.0, anchor))
            })
            .unwrap_or((*r, *t))
    }

    /// `r`, or `r` followed by the symmetric turn that brings it nearest to `anchor`.
    pub fn nearest(&self, r: &Matrix3<f64>, anchor: &Matrix3<f64>) -> Matrix3<f64> {
        self.nearest_pose(r, &Vector3::zeros(), anchor).0
    }
}

/// What the coarse stage needs of one object: its 3DGS model, its feature bank and its
/// symmetries.
pub struct CoarseObject<'a> {
    pub model: &'a Gaussians,
    pub bank: &'a FeatureBank,
    pub symmetry: &'a Symmetry,
}

/// How far each of `turns` (object frame, about `centre`) is from being a symmetry of
/// the model itself: the mean [`render_difference`] between the model seen from `views` and
/// seen turned, from the same views ([`Symmetry::of_model`] takes up to 8 of the bank's
/// template views). A symmetry's turn renders the same (differences of the fit's own
/// asymmetry, a few hundredths); any other turn shows the texture or the outline moved.
pub fn turn_differences(
    engine: &Engine,
    model: &Gaussians,
    centre: &Vector3<f64>,
    cam: &Camera,
    views: &[(Matrix3<f64>, Vector3<f64>)],
    turns: &[Matrix3<f64>],
) -> Vec<f64> {
    let renders: Vec<_> = views
        .iter()
        .map(|(r, t)| engine.render(model, cam, &kpose(r, t), [0.0; 3]).ok())
        .collect();
    turns
        .iter()
        .map(|f| {
            let (mut sum, mut k) = (0.0, 0usize);
            for ((r, t), base) in views.iter().zip(&renders) {
                let turned = kpose(&(r * f), &(t + r * (centre - f * centre)));
                if let (Some(a), Ok(b)) = (base, engine.render(model, cam, &turned, [0.0; 3])) {
                    sum += render_difference(a, &b);
                    k += 1;
                }
            }
            if k == 0 { 1.0 } else { sum / k as f64 }
        })
        .collect()
}

/// Mean absolute colour difference (premultiplied, per channel) of two renders over the
/// pixels either covers (alpha > 0.5); 1 where neither covers any.
fn render_difference(
    a: &x0_kernels::splat::RenderOutput,
    b: &x0_kernels::splat::RenderOutput,
) -> f64 {
    let (mut sum, mut n) = (0.0, 0usize);
    for i in 0..a.alpha.len() {
        if a.alpha[i] > 0.5 || b.alpha[i] > 0.5 {
            n += 1;
            for c in 0..3 {
                sum += (a.color[i * 3 + c] - b.color[i * 3 + c]).abs() as f64 / 3.0;
            }
        }
    }
    if n == 0 { 1.0 } else { sum / n as f64 }
}

/// The indices of the `k` best-scoring poses (lowest score first) that are at least 20° of
/// rotation apart from each other; unscored (infinite) ones are skipped.
fn distinct_best(poses: &[Pose], scored: &[(f64, f64)], k: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..poses.len()).collect();
    order.sort_by(|&a, &b| scored[a].0.total_cmp(&scored[b].0));
    let mut seeds: Vec<usize> = Vec::new();
    for i in order {
        if seeds.len() < k
            && scored[i].0.is_finite()
            && seeds
                .iter()
                .all(|&j| rot_angle(&poses[i], &poses[j]) > 0.35)
        {
            seeds.push(i);
        }
    }
    seeds
}

fn rot_angle(a: &Pose, b: &Pose) -> f64 {
    let mut tr = 0.0;
    for i in 0..3 {
        for j in 0..3 {
            tr += a.r[i][j] * b.r[i][j];
        }
    }
    ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos()
}

/// The spread of the candidates around `best`: the largest rotation (rad) to a candidate whose
/// verification score is within `spread_margin` of the best's, a candidate that renders the
/// same as the best (a symmetry of the object: no metric or refinement tells the two apart)
/// excepted; with the best's colour NCC against the target.
fn spread_around(
    engine: &Engine,
    object: &CoarseObject,
    target: &Target,
    poses: &[Pose],
    scored: &[(f64, f64)],
    best: usize,
    cfg: &CoarseConfig,
) -> (f64, f64) {
    let (model, symmetry) = (object.model, object.symmetry);
    let close = scored[best].0 + cfg.spread_margin * scored[best].0.abs();
    let best_render = engine
        .render(model, &target.cam, &poses[best], [0.0; 3])
        .ok();
    let ncc = best_render
        .as_ref()
        .map_or(-1.0, |out| super::refine::colour_ncc(out, target));
    let spread = (0..poses.len())
        .filter(|&i| i != best && scored[i].0 <= close)
        .map(|i| (i, rot_angle(&poses[i], &poses[best])))
        .filter(|&(i, angle)| {
            if angle < 0.35 {
                return true;
            }
            let rot = |p: &Pose| Matrix3::from_fn(|a, b| p.r[a][b]);
            if symmetry.is_twin(&rot(&poses[best]), &rot(&poses[i]), 0.35) {
                return false;
            }
            match (
                &best_render,
                engine.render(model, &target.cam, &poses[i], [0.0; 3]),
            ) {
                (Some(a), Ok(b)) => render_difference(a, &b) > cfg.twin_difference,
                _ => true,
            }
        })
        .map(|(_, angle)| angle)
        .fold(0.0, f64::max);
    (spread, ncc)
}

/// The coarse pose of one detection. With `cfg.early_exit = Some((ε, η))` (adaptive routing's
/// fast path), the stage stops after verifying what the correspondences proposed when the
/// best of those already has confidence IoU·√NCC ≥ ε and spread ≤ η: the turns and the polish
/// are for the detections whose answer is in doubt.
pub fn coarse_pose(
    engine: &Engine,
    object: &CoarseObject,
    extractor: &dyn FeatureExtractor,
    det: &Detection,
    cfg: &CoarseConfig,
    seed: u64,
) -> Result<Option<Coarse>, String> {
    let early_exit = cfg.early_exit;
    let (model, bank, symmetry) = (object.model, object.bank, object.symmetry);
    let mut clock = std::time::Instant::now();
    let mut stage_ms: Vec<(&'static str, f64)> = Vec::new();
    let mut lap = |name: &'static str| {
        stage_ms.push((name, clock.elapsed().as_secs_f64() * 1e3));
        clock = std::time::Instant::now();
    };
    let size = bank.template_size;
    let (crop, cmask, (scale, x0, y0)) = crop_square(
        det.rgb,
        det.mask,
        det.width,
        det.height,
        det.bbox,
        size,
        cfg.crop_fill,
    );
    let crop_cam = Camera {
        fx: det.k[0] * scale,
        fy: det.k[4] * scale,
        cx: (det.k[2] - x0) * scale,
        cy: (det.k[5] - y0) * scale,
        width: size,
        height: size,
        near: 1.0,
        far: 1e6,
    };
    if bank.is_empty() {
        return Ok(None);
    }
    let dim = bank.dim;
    let nt = bank.templates.len();
    // The crop at each in-plane angle (templates keep the object's z up, test views do not):
    // descriptors, image pixel of each patch centre, and the template votes.
    struct Turn {
        queries: Vec<f32>,
        q_px: Vec<[f64; 2]>,
        stride: u32,
    }
    let steps = cfg.in_plane_steps.max(1);
    let mut turns = Vec::with_capacity(steps);
    let mut votes: Vec<(f64, usize, usize)> = Vec::new(); // (vote, turn, template)
    let mut novelty = f64::NAN;
    for a in 0..steps {
        let frame = CropFrame::around(
            det.bbox,
            size,
            cfg.crop_fill,
            std::f64::consts::TAU * a as f64 / steps as f64,
        );
        let (rgb_a, mask_a) = if a == 0 {
            (crop.clone(), cmask.clone())
        } else {
            frame.sample(det.rgb, det.mask, det.width, det.height)
        };
        let d = extractor
            .describe(
                &Image {
                    width: size,
                    height: size,
                    rgb: &rgb_a,
                },
                &mask_a,
            )
            .map_err(|e| e.to_string())?;
        let q_idx: Vec<usize> = (0..d.valid.len()).filter(|&i| d.valid[i]).collect();
        if q_idx.len() < 4 {
            turns.push(Turn {
                queries: vec![],
                q_px: vec![],
                stride: d.stride,
            });
            continue;
        }
        let queries: Vec<f32> = q_idx
            .iter()
            .flat_map(|&i| d.desc[i * dim..(i + 1) * dim].iter().copied())
            .collect();
        if a == 0 {
            novelty = bank.gmm.mean_nll(&queries);
        }
        let q_px: Vec<[f64; 2]> = q_idx
            .iter()
            .map(|&i| {
                let (u, v) = d.centre(i);
                frame.to_image(u, v)
            })
            .collect();
        let k = cfg.vote_k.clamp(1, 64).min(bank.len());
        let top = engine
            .topk(&queries, &bank.desc, dim, k)
            .map_err(|e| e.to_string())?;
        let mut v = vec![0f64; nt];
        for q in 0..q_idx.len() {
            let mut seen = vec![false; nt];
            for j in 0..k {
                let (b, s) = (
                    top.indices[q * k + j] as usize,
                    top.scores[q * k + j] as f64,
                );
                let t = bank.template_of[b] as usize;
                if !seen[t] {
                    seen[t] = true;
                    v[t] += s.max(0.0);
                }
            }
        }
        votes.extend(v.iter().enumerate().map(|(t, &s)| (s, a, t)));
        turns.push(Turn {
            queries,
            q_px,
            stride: d.stride,
        });
    }
    if !novelty.is_finite() {
        return Ok(None);
    }
    votes.sort_by(|x, y| y.0.total_cmp(&x.0));
    votes.truncate(cfg.top_templates.max(1));
    // Patches of each template.
    let mut by_t: Vec<Vec<usize>> = vec![Vec::new(); nt];
    for (i, &t) in bank.template_of.iter().enumerate() {
        by_t[t as usize].push(i);
    }
    let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>() as f64;
    let mut per_template: Vec<Vec<Correspondence>> = Vec::new();
    for &(_, a, t) in &votes {
        let (queries, q_px) = (&turns[a].queries, &turns[a].q_px);
        let nq = q_px.len();
        let pats = &by_t[t];
        if pats.len() < 4 || nq < 4 {
            continue;
        }
        // Similarities query × template patch.
        let sims: Vec<Vec<f64>> = (0..nq)
            .map(|q| {
                let qd = &queries[q * dim..(q + 1) * dim];
                pats.iter()
                    .map(|&p| dot(qd, &bank.desc[p * dim..(p + 1) * dim]))
                    .collect()
            })
            .collect();
        let best_q_of_p: Vec<usize> = (0..pats.len())
            .map(|j| {
                (0..nq)
                    .max_by(|&a, &b| sims[a][j].total_cmp(&sims[b][j]))
                    .unwrap_or(0)
            })
            .collect();
        let mut corr = Vec::new();
        for q in 0..nq {
            let (mut b1, mut b2) = ((0usize, f64::MIN), f64::MIN);
            for (j, &s) in sims[q].iter().enumerate() {
                if s > b1.1 {
                    b2 = b1.1;
                    b1 = (j, s);
                } else if s > b2 {
                    b2 = s;
                }
            }
            let dist = |s: f64| (2.0 - 2.0 * s).max(0.0).sqrt();
            let ratio_ok = b2 == f64::MIN || dist(b1.1) < cfg.ratio * dist(b2);
            if best_q_of_p[b1.0] == q && ratio_ok {
                let p = pats[b1.0];
                let x = Vector3::new(
                    bank.points[p * 3] as f64,
                    bank.points[p * 3 + 1] as f64,
                    bank.points[p * 3 + 2] as f64,
                );
                corr.push((x, q_px[q]));
            }
        }
        per_template.push(corr);
    }
    let stride = turns.first().map_or(bank.stride, |t| t.stride);
    let thr = (cfg.threshold_strides * stride as f64 / scale).max(1.5);
    let budget = (cfg.hypotheses / per_template.len().max(1)).max(8);
    let mut cands: Vec<(Pose, f64, usize, usize, f64, &'static str)> = Vec::new();
    let solve = |corr: &[Correspondence], iters: usize, s: u64| {
        if corr.len() < 6 {
            return None;
        }
        let x: Vec<Vector3<f64>> = corr.iter().map(|c| c.0).collect();
        let p2: Vec<[f64; 2]> = corr.iter().map(|c| c.1).collect();
        let rc = RansacConfig {
            threshold_px: thr,
            max_iterations: iters,
            min_iterations: iters.min(20),
            seed: s,
            ..Default::default()
        };
        solve_ransac(&det.k, &x, &p2, &rc)
            .filter(|r| r.num_inliers >= 6 && r.t.z > 0.0)
            .map(|r| {
                (
                    kpose(&r.r, &r.t),
                    r.num_inliers as f64 / corr.len() as f64,
                    r.num_inliers,
                    corr.len(),
                    r.rms_px,
                    "pnp",
                )
            })
    };
    for (i, corr) in per_template.iter().enumerate() {
        cands.extend(solve(corr, budget, seed ^ i as u64));
    }
    let all: Vec<Correspondence> = per_template.concat();
    cands.extend(solve(&all, cfg.hypotheses, seed ^ 0xa11));
    // Template candidates (and the fallback where PnP finds nothing): each retrieved
    // template's rotation turned by its in-plane angle; depth from the ratio of the template's
    // silhouette box to the detection's, and the model centre placed where the template's
    // silhouette box puts it relative to the detection's box.
    let centre = super::refine::model_centre(model);
    let q_side = det.bbox[2].max(det.bbox[3]).max(1.0);
    let q_centre = [
        det.bbox[0] + det.bbox[2] / 2.0,
        det.bbox[1] + det.bbox[3] / 2.0,
    ];
    for &(_, a, t) in &votes {
        let tpl = &bank.templates[t];
        let (rt, tt) = template_pose(&tpl.pose);
        let mask: Vec<bool> = tpl.mask.iter().map(|&m| m == 1).collect();
        let Some([bx, by, bw, bh]) = bbox_of(&mask, size) else {
            continue;
        };
        let t_side = bw.max(bh);
        let pc = rt * centre + tt;
        // Model centre in the template, relative to its silhouette box centre, in box units.
        let (fu, fv) = (bank.template_k[0], bank.template_k[1]);
        let (uc, vc) = (
            fu * pc.x / pc.z + bank.template_k[2],
            fv * pc.y / pc.z + bank.template_k[3],
        );
        let (ou, ov) = (
            (uc - (bx + bw / 2.0)) / t_side,
            (vc - (by + bh / 2.0)) / t_side,
        );
        let z = pc.z * (t_side / fu) * (det.k[0] / q_side);
        let th = std::f64::consts::TAU * a as f64 / steps as f64;
        let (c, s) = (th.cos(), th.sin());
        let rz = Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0);
        let r = rz * rt;
        // The crop at angle θ maps crop offsets to image offsets turned by θ.
        let (du, dv) = (ou * q_side, ov * q_side);
        let (u, v) = (q_centre[0] + c * du - s * dv, q_centre[1] + s * du + c * dv);
        let dir = Vector3::new((u - det.k[2]) / det.k[0], (v - det.k[5]) / det.k[4], 1.0);
        let t = dir * z - r * centre;
        cands.push((kpose(&r, &t), 0.0, 0, 0, f64::NAN, "template"));
    }
    cands.truncate(cfg.max_candidates.max(1));
    if cands.is_empty() {
        return Ok(None);
    }
    lap("match");
    let crop_depth = det.depth.map_or_else(Vec::new, |d| {
        CropFrame::around(det.bbox, size, cfg.crop_fill, 0.0).sample_depth(d, det.width, det.height)
    });
    let diameter = 2.0
        * model
            .means
            .iter()
            .map(|m| (Vector3::new(m[0] as f64, m[1] as f64, m[2] as f64) - centre).norm())
            .fold(0.0, f64::max);
    let depth_scale_mm = (cfg.depth_scale_rel * diameter).max(1.0);
    let target = Target {
        cam: crop_cam,
        rgb: &crop,
        mask: &cmask,
        depth: (!crop_depth.is_empty()).then_some(TargetDepth {
            mm: &crop_depth,
            scale_mm: depth_scale_mm,
        }),
    };
    if target.depth.is_some() {
        for c in &mut cands {
            if let Some(p) = align_depth(engine, model, &target, &c.0) {
                c.0 = p;
            }
        }
    }
    // Verification: the render-and-compare loss (colour tells apart what the silhouette
    // cannot, e.g. the flips of a box).
    let verify = |p: &Pose| render_score(engine, model, &target, p, 1.0, cfg.ncc_weight);
    let mut scored: Vec<(f64, f64)> = cands.iter().map(|c| verify(&c.0)).collect();
    let best0 = (0..cands.len())
        .min_by(|&a, &b| scored[a].0.total_cmp(&scored[b].0))
        .expect("non-empty");
    // The proposed candidates' poses (the turns and the polish add to and change `cands`).
    let poses: Vec<Pose> = cands.iter().map(|c| c.0).collect();
    let initial_pose = poses[best0];
    let (spread0, ncc0) = spread_around(engine, object, &target, &poses, &scored, best0, cfg);
    let initial_confidence = scored[best0].1 * ncc0.clamp(0.0, 1.0).sqrt();
    lap("verify");
    let exit_now = early_exit.is_some_and(|(eps, eta)| initial_confidence >= eps && spread0 <= eta);
    // The best distinct candidates turned by the shape's self-similar turns: the right one of
    // a box's half-turns may be missing from what the correspondences proposed.
    let proposed = cands.len();
    if cfg.turn_seeds > 0 && !exit_now {
        // A symmetric turn would only propose a twin.
        let turns: Vec<Matrix3<f64>> = shape_turns(model, &centre)
            .into_iter()
            .filter(|f| !symmetry.is_twin(&Matrix3::identity(), f, 0.1))
            .collect();
        let seeds = distinct_best(&poses, &scored[..proposed], cfg.turn_seeds);
        for &i in &seeds {
            let c = cands[i];
            let r = Matrix3::from_fn(|a, b| c.0.r[a][b]);
            let t = Vector3::new(c.0.t[0], c.0.t[1], c.0.t[2]);
            for f in &turns {
                let mut p = kpose(&(r * f), &(t + r * (centre - f * centre)));
                if target.depth.is_some()
                    && let Some(q) = align_depth(engine, model, &target, &p)
                {
                    p = q;
                }
                scored.push(verify(&p));
                cands.push((p, c.1, c.2, c.3, c.4, "turn"));
            }
        }
    }
    lap("turns");
    if cfg.polish_seeds > 0 && cfg.polish_iterations > 0 && !exit_now {
        let rc = super::refine::RefineConfig {
            iterations: cfg.polish_iterations,
            ..Default::default()
        };
        let poses: Vec<Pose> = cands.iter().map(|c| c.0).collect();
        let seeds = distinct_best(&poses, &scored, cfg.polish_seeds);
        for &i in &seeds {
            let (p, rep) = super::refine::refine(engine, model, &target, &cands[i].0, &rc)?;
            if rep.improved {
                let s = verify(&p);
                if s.0 < scored[i].0 {
                    cands[i].0 = p;
                    scored[i] = s;
                }
            }
        }
    }
    lap("polish");
    for (c, sc) in cands.iter().zip(&scored) {
        tracing::trace!(source = c.5, score = sc.0, iou = sc.1, r = ?c.0.r, t = ?c.0.t, "candidate");
    }
    let ious: Vec<f64> = scored.iter().map(|s| s.1).collect();
    let best = (0..cands.len())
        .min_by(|&a, &b| scored[a].0.total_cmp(&scored[b].0))
        .expect("non-empty");
    // The spread: how far the candidates that verify about as well as the best are from it.
    let (spread, ncc) = if exit_now {
        (spread0, ncc0)
    } else {
        let poses: Vec<Pose> = cands.iter().map(|c| c.0).collect();
        spread_around(engine, object, &target, &poses, &scored, best, cfg)
    };
    let c = &cands[best];
    Ok(Some(Coarse {
        pose: c.0,
        inlier_ratio: c.1,
        inliers: c.2,
        correspondences: c.3,
        rms_px: c.4,
        iou: ious[best],
        spread_rad: spread,
        ncc,
        candidates: cands.len(),
        novelty,
        crop_rgb: crop,
        crop_mask: cmask,
        crop_cam,
        crop_depth,
        depth_scale_mm,
        source: c.5,
        initial_pose,
        initial_confidence,
        early_exit: exit_now,
        stage_ms,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_half_turns_of_a_box_map_it_onto_itself() {
        let g = crate::testutil::textured_box();
        let centre = Vector3::zeros();
        let turns = shape_turns(&g, &centre);
        assert_eq!(turns.len(), 9);
        let pts: Vec<Vector3<f64>> = g
            .means
            .iter()
            .map(|m| Vector3::new(m[0] as f64, m[1] as f64, m[2] as f64))
            .collect();
        // The largest distance from a turned centre to the nearest original one.
        let mismatch = |f: &Matrix3<f64>| {
            pts.iter()
                .map(|p| {
                    let q = f * p;
                    pts.iter().map(|o| (q - o).norm()).fold(f64::MAX, f64::min)
                })
                .fold(0.0, f64::max)
        };
        let mut fits: Vec<f64> = turns.iter().map(mismatch).collect();
        fits.sort_by(f64::total_cmp);
        // Three half-turns fit (within the 2.5 mm grid); the box's sides differ, so no
        // quarter-turn does.
        assert!(fits[2] < 1.0, "{fits:?}");
        assert!(fits[3] > 4.0, "{fits:?}");
        for f in &turns {
            assert!((f.determinant() - 1.0).abs() < 1e-9);
            assert!((f * f.transpose() - Matrix3::identity()).norm() < 1e-9);
        }
    }

    /// Three views of an object `depth` mm in front of the camera, each showing other faces.
    fn views_at(depth: f64) -> Vec<(Matrix3<f64>, Vector3<f64>)> {
        [(0.5, -0.6, 0.3), (2.0, 0.4, -1.0), (-1.2, 1.1, 2.5)]
            .iter()
            .map(|&(a, b, c)| {
                (
                    *nalgebra::Rotation3::from_euler_angles(a, b, c).matrix(),
                    Vector3::new(0.0, 0.0, depth),
                )
            })
            .collect()
    }

    #[test]
    fn symmetries_are_found_by_rendering() {
        let engine = Engine::cpu("test");
        let textured = crate::testutil::textured_box();
        let mut plain = textured.clone();
        let k = plain.sh.len() / plain.len() / 3;
        for n in 0..plain.len() {
            for c in 0..3 {
                plain.sh[(n * k) * 3 + c] = 0.8;
                for j in 1..k {
                    plain.sh[(n * k + j) * 3 + c] = 0.0;
                }
            }
        }
        let cam = crate::testutil::camera();
        let views = views_at(400.0);
        let turns = shape_turns(&textured, &Vector3::zeros());
        let cfg = CoarseConfig::default();
        let centre = super::super::refine::model_centre(&textured);
        let d_tex = turn_differences(&engine, &textured, &centre, &cam, &views, &turns);
        let d_plain = turn_differences(&engine, &plain, &centre, &cam, &views, &turns);
        // The texture moves under every turn; a plain box looks the same after its three
        // half-turns, and no quarter-turn fits its outline.
        assert!(
            d_tex.iter().all(|&d| d > cfg.symmetry_difference),
            "{d_tex:?}"
        );
        let sym: Vec<usize> = (0..9)
            .filter(|&i| d_plain[i] < cfg.symmetry_difference)
            .collect();
        assert_eq!(sym, vec![0, 3, 6], "{d_plain:?}");
    }

    /// A regular `n`-gon prism (circumradius 40 mm, height 110 mm) of small Gaussians on its
    /// faces, every side and every cap sector coloured alike: n-fold symmetric in shape and
    /// texture, and nothing more (the colour is asymmetric within a side).
    fn nfold_prism(n: usize) -> Gaussians {
        let (r, h, step) = (40.0f64, 110.0f64, 2.5f64);
        let corner = |k: usize| {
            let a = std::f64::consts::TAU * k as f64 / n as f64;
            Vector3::new(r * a.cos(), r * a.sin(), 0.0)
        };
        let side = (corner(0) - corner(1)).norm();
        let colour = |u: f64, v: f64, cap: f64| {
            [
                0.5 + 0.45 * (u * 7.0 + v * 2.0 + cap).sin(),
                0.5 + 0.45 * (u * 3.0 - v * 5.0).cos(),
                0.5 + 0.45 * (v * 4.0 + u * u * 6.0 + 2.0 * cap).sin(),
            ]
        };
        let (mut means, mut colours) = (Vec::new(), Vec::new());
        for k in 0..n {
            let (a, b) = (corner(k), corner(k + 1));
            let (nu, nv) = ((side / step) as usize, (h / step) as usize);
            for i in 0..=nu {
                for j in 0..=nv {
                    let (u, v) = (i as f64 / nu as f64, j as f64 / nv as f64);
                    let p = a + (b - a) * u + Vector3::new(0.0, 0.0, (v - 0.5) * h);
                    means.push([p.x as f32, p.y as f32, p.z as f32]);
                    colours.push(colour(u, v, 0.0));
                }
            }
            for cap in [-1.0, 1.0] {
                let m = (r / step) as usize;
                for i in 0..=m {
                    for j in 0..=(m - i) {
                        let (u, v) = (i as f64 / m as f64, j as f64 / m as f64);
                        let p = a * u + b * v + Vector3::new(0.0, 0.0, cap * h / 2.0);
                        means.push([p.x as f32, p.y as f32, p.z as f32]);
                        colours.push(colour(u, v, cap));
                    }
                }
            }
        }
        let count = means.len();
        Gaussians {
            means,
            log_scales: vec![[1.6f32.ln(); 3]; count],
            quats: vec![[1.0, 0.0, 0.0, 0.0]; count],
            opacity_logits: vec![3.0; count],
            sh: colours
                .iter()
                .flat_map(|c| c.map(|v| ((v - 0.5) / 0.282_094_8) as f32))
                .collect(),
            sh_degree: 0,
        }
    }

    #[test]
    fn the_turns_of_a_triangular_prism_are_found() {
        let engine = Engine::cpu("test");
        let g = nfold_prism(3);
        let centre = super::super::refine::model_centre(&g);
        let turns = symmetry_turns(&g, &centre);
        // Round about its axis alone: the 9 shape turns and 8 more about the prism's axis.
        assert_eq!(turns.len(), 17);
        let cam = crate::testutil::camera();
        let views = views_at(500.0);
        let fs: Vec<Matrix3<f64>> = turns.iter().map(|(_, f)| *f).collect();
        let diffs = turn_differences(&engine, &g, &centre, &cam, &views, &fs);
        let cfg = CoarseConfig::default();
        let s = Symmetry::from_differences(&turns, &diffs, cfg.symmetry_difference, centre);
        // Exactly the two thirds of a turn about z; no axis of revolution.
        assert_eq!(s.turns.len(), 2, "{diffs:?}");
        for f in &s.turns {
            let w = x0_core::geom::so3_log(f);
            assert!((w.norm() - std::f64::consts::TAU / 3.0).abs() < 1e-6, "{w}");
            assert!(w.normalize().z.abs() > 0.999, "{w}");
        }
        assert!(s.axes.is_empty());
        // A solid of revolution's axis takes every turn about it.
        let all = vec![0.0; turns.len()];
        let rev = Symmetry::from_differences(&turns, &all, cfg.symmetry_difference, centre);
        assert_eq!(rev.axes.len(), 3);
        let only_z: Vec<f64> = turns
            .iter()
            .map(|(_, f)| {
                let w = x0_core::geom::so3_log(f);
                if w.normalize().z.abs() > 0.999 {
                    0.0
                } else {
                    1.0
                }
            })
            .collect();
        let rev_z = Symmetry::from_differences(&turns, &only_z, cfg.symmetry_difference, centre);
        assert_eq!(rev_z.axes.len(), 1);
        assert!(rev_z.axes[0].z.abs() > 0.999);
    }

    #[test]
    fn twins_are_the_symmetric_turns_and_the_axes() {
        let half_z =
            *nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI)
                .matrix();
        let quarter_x =
            *nalgebra::Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2)
                .matrix();
        let r = *nalgebra::Rotation3::from_euler_angles(0.3, -1.0, 2.0).matrix();
        let s = Symmetry {
            turns: vec![half_z],
            axes: vec![],
            centre: Vector3::new(0.0, 0.0, 10.0),
        };
        assert!(s.is_twin(&r, &(r * half_z), 0.1));
        assert!(!s.is_twin(&r, &(r * quarter_x), 0.1));
        assert!(x0_core::geom::rotation_angle_between(&s.nearest(&(r * half_z), &r), &r) < 1e-9);
        // The twin of a pose about the centre keeps the centre where it was.
        let t = Vector3::new(5.0, -3.0, 400.0);
        let (r2, t2) = s.nearest_pose(&r, &t, &(r * half_z));
        assert!(x0_core::geom::rotation_angle_between(&r2, &(r * half_z)) < 1e-9);
        assert!((r2 * s.centre + t2 - (r * s.centre + t)).norm() < 1e-9);
        // A solid of revolution about y: any turn about y is a twin, a turn about x is not.
        let rev = Symmetry {
            turns: vec![],
            axes: vec![Vector3::y()],
            centre: Vector3::zeros(),
        };
        let about_y = *nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), 0.7).matrix();
        assert!(rev.is_twin(&r, &(r * about_y), 0.1));
        assert!(!rev.is_twin(&r, &(r * quarter_x), 0.1));
    }
}
