//! Agent A: the coarse pose of one detection. Crop the detection at the templates' scale,
//! describe it, retrieve the templates whose patches it matches best (cosine top-k over the
//! bank on the engine), match patches into 2D–3D correspondences (mutual nearest neighbours
//! with a ratio test) and solve PnP + RANSAC per retrieved template and over all of them; the
//! candidates are verified by render-and-compare against the crop (colour, silhouette, and
//! depth where the scene has it). With depth, every candidate is first moved along its viewing
//! ray to meet the observed depth, which fixes the translation a silhouette leaves uncertain.
//!
//! The stages, in [`coarse_pose`]'s order: [`retrieve`] (in-plane crops, descriptors, template
//! votes), [`correspond`] (2D–3D matches), [`candidates`] (PnP, template and turned
//! candidates), verification (render-and-compare, `crate::refine::render_score`), then
//! [`verify`]'s choice of seeds and the spread U.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use x0_kernels::engine::{Engine, Model, SearchIndex};
use x0_kernels::splat::{Camera, Pose};

use crate::refine::{Target, TargetDepth, align_depth, align_depths, render_score, render_scores};
use x0_onboard::bank::{CropFrame, FeatureBank, crop_square};

mod candidates;
mod correspond;
mod retrieve;
mod verify;

pub use crate::symmetry::{Symmetry, shape_turns, symmetry_turns, turn_differences};
use candidates::PnpSetup;
pub use candidates::{Candidate, PnpEvidence, Source};
pub use retrieve::{DescribedCrops, describe_crops};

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
    /// Weight of (1 − local structure) of the grey levels in the verification score
    /// ([`crate::compare`]): where a print's edges are, which tells a pose from its turns.
    pub structure_weight: f64,
    /// Half-width (crop pixels) of the local structure's windows.
    pub structure_radius: usize,
    /// The local structure is taken at the best shift of the render against the crop by up
    /// to this many crop pixels ([`crate::compare::render_structure`]): a candidate placed on
    /// a detector's mask that is off by a pixel or two still has its print compared where it
    /// lies. 0 = as placed.
    pub structure_shift: usize,
    /// Relight each render to the crop before comparing colours ([`crate::relight`]): the
    /// test light's shading of each face is not taken for the object's print.
    pub relight: bool,
    /// The best this many proposed candidates are moved by depth ICP ([`crate::icp`]) where
    /// the scene has depth; 0 = none.
    pub icp_candidates: usize,
    pub icp: crate::icp::IcpConfig,
    /// Each turned candidate is also tried shifted in the image plane by up to this fraction
    /// of the crop's side, where its silhouette lies best on the mask ([`crate::recentre`]),
    /// and kept where it then verifies better: a turn keeps its seed's offset, and depth and
    /// ICP leave a long box's slide along its axis free. The proposals are left as they are
    /// (the fast path's confidence is theirs). 0 = no shift.
    pub recentre_range: f64,
    /// ... the best this many distinct candidates of each set of turns (those of the
    /// seeds, the chosen one's own).
    pub recentre_candidates: usize,
    /// ... and only where the shift raises the silhouette IoU by at least this much: the
    /// shift is for a pose misplaced by a good part of its size, not for the few pixels a
    /// detector's ragged mask is off (the polish and the refinement fit those).
    pub recentre_min_gain: f64,
    /// The best this many distinct candidates are also tried turned by the shape's
    /// self-similar turns ([`shape_turns`]), which a silhouette and depth cannot tell apart.
    pub turn_seeds: usize,
    /// The best this many distinct candidates (turned ones included) are polished by this
    /// many refinement iterations before the final comparison: a correct pose 15° off scores
    /// about as well as an exactly fitted wrong half-turn, a polished one clearly better. The
    /// chosen candidate's own turns and the axis sweep's turns are polished likewise, the best
    /// this many distinct ones of each (at least one).
    pub polish_seeds: usize,
    /// Refinement iterations of that polish.
    pub polish_iterations: usize,
    /// The chosen candidate's own turns are tried (and the best of them polished) again for
    /// as long as that makes a turned one the best, at most this many rounds in all: a
    /// polished turn can win and be a wrong half-turn of a rotation whose own turns, the
    /// right one among them, were never tried. 1 (or 0) = the first chosen candidate's turns
    /// only.
    pub turn_rounds: usize,
    /// About an axis the model's shape is round about ([`Symmetry::axes`]), the chosen
    /// candidate is also tried turned by every 360°/`axis_steps`: the shape cannot tell that
    /// angle, a print can. 0 = no sweep.
    pub axis_steps: usize,
    /// The fast path is left for a turn of the axis sweep only when it verifies better than
    /// the candidate by more than this fraction of its score.
    pub sweep_margin: f64,
    /// Candidates whose verification score is within this fraction of the best's count
    /// towards the spread U.
    pub spread_margin: f64,
    /// Two renders whose mean colour difference over their silhouettes is below this are
    /// the same view (a symmetry), not an ambiguity.
    pub twin_difference: f64,
    /// A shape turn whose renders of the model differ by less than this (mean over template
    /// views, [`turn_differences`]) is a symmetry of the object ([`Symmetry`]).
    pub symmetry_difference: f64,
    /// ... and whose renders' local texture structure correlates at least this much
    /// ([`crate::compare`]; models without texture skip this test).
    pub symmetry_structure: f64,
    /// ... and whose outline moves by no more than this many pixels in any template view
    /// ([`crate::symmetry::TurnComparison::outline`]): a symmetry keeps the outline from all
    /// sides, where a near-miss (a carton's gable turned a quarter, a block turned end over
    /// end) moves it from some.
    pub symmetry_outline: usize,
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
            structure_weight: 0.5,
            structure_radius: 4,
            structure_shift: 3,
            relight: true,
            icp_candidates: 8,
            icp: crate::icp::IcpConfig::default(),
            recentre_range: 0.25,
            recentre_candidates: 8,
            recentre_min_gain: 0.05,
            turn_seeds: 3,
            polish_seeds: 2,
            polish_iterations: 10,
            turn_rounds: 3,
            axis_steps: 24,
            sweep_margin: 0.02,
            spread_margin: 0.15,
            twin_difference: 0.04,
            symmetry_difference: 0.09,
            symmetry_structure: 0.5,
            symmetry_outline: 2,
            early_exit: None,
        }
    }
}

impl CoarseConfig {
    /// The verification score's weights ([`render_score`]).
    pub fn score_weights(&self) -> crate::refine::ScoreWeights {
        crate::refine::ScoreWeights {
            mask: 1.0,
            ncc: self.ncc_weight,
            structure: self.structure_weight,
            structure_radius: self.structure_radius,
            structure_shift: self.structure_shift,
            relight: self.relight,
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

impl Detection<'_> {
    /// The upright square crop around the box at `size`² (the box's longer side filling
    /// `fill` of it, as the object fills the templates), its mask, and (scale, x0, y0) from
    /// image to crop pixels.
    pub fn square_crop(&self, size: u32, fill: f64) -> (Vec<f32>, Vec<bool>, (f64, f64, f64)) {
        crop_square(
            self.rgb,
            self.mask,
            self.width,
            self.height,
            self.bbox,
            size,
            fill,
        )
    }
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
    /// The best-verifying candidate among those counted in the spread that is at least 20°
    /// from the chosen one and no symmetric twin of it: the refinement also refines it, and
    /// keeps whichever of the two then verifies better.
    pub rival: Option<Pose>,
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
    /// `verify` (depth alignment and scoring of the proposed candidates), `turns`, `polish`,
    /// `turn_best` (the chosen candidate's own turns), `axis_sweep` (the angle about an axis of
    /// revolution).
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

/// A kernel pose as nalgebra's rotation and translation ([`kpose`] the other way).
pub(crate) fn to_na(p: &Pose) -> (Matrix3<f64>, Vector3<f64>) {
    (
        Matrix3::from_fn(|i, j| p.r[i][j]),
        Vector3::new(p.t[0], p.t[1], p.t[2]),
    )
}

pub(crate) fn kpose(r: &Matrix3<f64>, t: &Vector3<f64>) -> Pose {
    x0_onboard::hull::to_kernel_pose(&x0_core::geom::Pose::new(*r, *t))
}

pub(crate) fn template_pose(a: &[f64; 12]) -> (Matrix3<f64>, Vector3<f64>) {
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

/// What the coarse stage needs of one object: its 3DGS model, its feature bank and its
/// symmetries.
pub struct CoarseObject<'a> {
    pub model: &'a Model<'a>,
    pub bank: &'a FeatureBank,
    /// The bank's descriptors made ready for search on the engine (once per scene).
    pub index: &'a SearchIndex,
    pub symmetry: &'a Symmetry,
}

/// The coarse pose of one detection. With `cfg.early_exit = Some((ε, η))` (adaptive routing's
/// fast path), the stage stops after verifying what the correspondences proposed when the
/// best of those already has confidence IoU·√NCC ≥ ε and spread ≤ η: the turns and the polish
/// are for the detections whose answer is in doubt.
pub fn coarse_pose(
    engine: &Engine,
    object: &CoarseObject,
    crops: &retrieve::DescribedCrops,
    det: &Detection,
    cfg: &CoarseConfig,
    seed: u64,
) -> Result<Option<Coarse>, String> {
    let (model, bank) = (object.model, object.bank);
    let mut laps = Laps::start();
    let size = bank.template_size;
    let (crop, cmask, (scale, x0, y0)) = det.square_crop(size, cfg.crop_fill);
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
    let Some(retrieval) = retrieve::retrieve(engine, (bank, object.index), crops, cfg)? else {
        return Ok(None);
    };
    let per_template = correspond::correspondences(bank, &retrieval, cfg);
    let stride = retrieval.crops.first().map_or(bank.stride, |c| c.stride);
    let setup = PnpSetup {
        threshold_px: (cfg.threshold_strides * stride as f64 / scale).max(1.5),
        per_template: (cfg.hypotheses / per_template.len().max(1)).max(8),
        all: cfg.hypotheses,
        seed,
    };
    let centre = crate::refine::model_centre(model);
    let mut cands = candidates::pnp_candidates(det, &per_template, &setup);
    cands.extend(candidates::template_candidates(
        bank, det, &retrieval, &centre,
    ));
    cands.truncate(cfg.max_candidates.max(1));
    if cands.is_empty() {
        return Ok(None);
    }
    laps.lap("match");
    let crop_depth = det.depth.map_or_else(Vec::new, |d| {
        CropFrame::around(det.bbox, size, cfg.crop_fill, 0.0).sample_depth(d, det.width, det.height)
    });
    let diameter = candidates::diameter(model, &centre);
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
    let verifier = Verifier {
        engine,
        object,
        target: &target,
        cfg,
        diameter,
        centre,
    };
    verifier.align_all(&mut cands);
    let mut scored = verifier.score_all(&cands);
    verifier.icp_best(&mut cands, &mut scored);
    let best0 = best_scored(&scored);
    // The proposed candidates' poses (the turns and the polish add to and change `cands`).
    let poses: Vec<Pose> = cands.iter().map(|c| c.pose).collect();
    let initial_pose = poses[best0];
    let spread0 = verifier.spread(&poses, &scored, best0);
    let initial_confidence = scored[best0].1 * spread0.ncc.clamp(0.0, 1.0).sqrt();
    laps.lap("verify");
    // The fast path also needs the best candidate to beat its own turns: a wrong half-turn
    // of a box can verify well and have no rival among the proposals.
    let exit_now = cfg
        .early_exit
        .is_some_and(|(eps, eta)| initial_confidence >= eps && spread0.rad <= eta)
        && !verifier.turned_beats(&cands[best0], scored[best0].0);
    if cfg.turn_seeds > 0 && !exit_now {
        verifier.add_turns(&poses, &mut cands, &mut scored);
        // A turned candidate is as far off as its seed was: depth ICP pulls the best in.
        verifier.icp_best(&mut cands, &mut scored);
    }
    laps.lap("turns");
    if cfg.polish_seeds > 0 && cfg.polish_iterations > 0 && !exit_now {
        verifier.polish(&mut cands, &mut scored)?;
    }
    laps.lap("polish");
    if cfg.turn_seeds > 0 && cfg.polish_iterations > 0 && !exit_now {
        verifier.turn_best(&mut cands, &mut scored)?;
    }
    laps.lap("turn_best");
    if !exit_now {
        verifier.sweep_axes(&mut cands, &mut scored)?;
    }
    laps.lap("axis_sweep");
    for (c, sc) in cands.iter().zip(&scored) {
        tracing::trace!(source = c.source.as_str(), score = sc.0, iou = sc.1, r = ?c.pose.r, t = ?c.pose.t, "candidate");
    }
    let best = best_scored(&scored);
    // The spread: how far the candidates that verify about as well as the best are from it.
    let spread = if exit_now {
        spread0
    } else {
        let poses: Vec<Pose> = cands.iter().map(|c| c.pose).collect();
        verifier.spread(&poses, &scored, best)
    };
    let c = &cands[best];
    Ok(Some(Coarse {
        pose: c.pose,
        inlier_ratio: c.evidence.inlier_ratio,
        inliers: c.evidence.inliers,
        correspondences: c.evidence.correspondences,
        rms_px: c.evidence.rms_px,
        iou: scored[best].1,
        spread_rad: spread.rad,
        ncc: spread.ncc,
        rival: spread.rival.map(|i| cands[i].pose),
        candidates: cands.len(),
        novelty: retrieval.novelty,
        crop_rgb: crop,
        crop_mask: cmask,
        crop_cam,
        crop_depth,
        depth_scale_mm,
        source: c.source.as_str(),
        initial_pose,
        initial_confidence,
        early_exit: exit_now,
        stage_ms: laps.into_inner(),
    }))
}

/// The turns about each of `axes` (object frame) by every 360°/`steps`, the identity left out.
fn axis_turns(axes: &[Vector3<f64>], steps: usize) -> Vec<Matrix3<f64>> {
    axes.iter()
        .flat_map(|a| {
            let axis = nalgebra::Unit::new_normalize(*a);
            (1..steps).map(move |k| {
                let angle = std::f64::consts::TAU * k as f64 / steps as f64;
                *nalgebra::Rotation3::from_axis_angle(&axis, angle).matrix()
            })
        })
        .collect()
}

/// The index of the best (lowest) verification score.
fn best_scored(scored: &[(f64, f64)]) -> usize {
    (0..scored.len())
        .min_by(|&a, &b| scored[a].0.total_cmp(&scored[b].0))
        .expect("non-empty")
}

/// Wall times of the stage's steps, in order.
struct Laps {
    clock: std::time::Instant,
    stage_ms: Vec<(&'static str, f64)>,
}

impl Laps {
    fn start() -> Self {
        Laps {
            clock: std::time::Instant::now(),
            stage_ms: Vec::new(),
        }
    }

    /// Close the step `name` and start the next.
    fn lap(&mut self, name: &'static str) {
        self.stage_ms
            .push((name, self.clock.elapsed().as_secs_f64() * 1e3));
        self.clock = std::time::Instant::now();
    }

    fn into_inner(self) -> Vec<(&'static str, f64)> {
        self.stage_ms
    }
}

/// Render-and-compare against one detection's crop: depth alignment, the verification score
/// (loss, silhouette IoU), and what is built on them (the turn search, the polish, U).
struct Verifier<'a> {
    engine: &'a Engine,
    object: &'a CoarseObject<'a>,
    target: &'a Target<'a>,
    cfg: &'a CoarseConfig,
    /// The model's diameter (mm), what depth ICP scales its thresholds by.
    diameter: f64,
    /// The model's centre (object frame), the point a shift in the image moves by as much.
    centre: Vector3<f64>,
}

impl Verifier<'_> {
    /// `pose` moved along its ray to meet the observed depth (unchanged without depth).
    fn align(&self, pose: &Pose) -> Pose {
        if self.target.depth.is_none() {
            return *pose;
        }
        align_depth(self.engine, self.object.model, self.target, pose).unwrap_or(*pose)
    }

    /// Each candidate moved along its ray to meet the observed depth ([`Self::align`]),
    /// rendered as one batch.
    fn align_all(&self, cands: &mut [Candidate]) {
        let poses: Vec<Pose> = cands.iter().map(|c| c.pose).collect();
        let aligned = align_depths(self.engine, self.object.model, self.target, &poses);
        for (c, a) in cands.iter_mut().zip(aligned) {
            if let Some(p) = a {
                c.pose = p;
            }
        }
    }

    /// The best `cfg.recentre_candidates` distinct candidates shifted in the image plane
    /// where their silhouettes lie best on the crop's mask (and moved along their rays to the
    /// observed depth there, [`crate::recentre`]), each kept where it then verifies better
    /// than its `scored`. Two batches of renders: one to find the shifts, one to score the
    /// shifted poses.
    fn recentre(&self, cands: &mut [Candidate], scored: &mut [(f64, f64)]) {
        let side = self.target.cam.width as usize;
        let range = (self.cfg.recentre_range * side as f64).round() as i32;
        if range < 1 || cands.is_empty() {
            return;
        }
        let all: Vec<Pose> = cands.iter().map(|c| c.pose).collect();
        let chosen = verify::distinct_best(&all, scored, self.cfg.recentre_candidates);
        let poses: Vec<Pose> = chosen.iter().map(|&i| all[i]).collect();
        let Ok(outs) =
            self.engine
                .render_views(self.object.model, &self.target.cam, &poses, [0.0; 3])
        else {
            return;
        };
        let moved: Vec<(usize, Pose)> = outs
            .iter()
            .zip(&poses)
            .zip(&chosen)
            .filter_map(|((out, pose), &i)| {
                let shift = crate::recentre::best_shift(&out.alpha, self.target.mask, side, range)?;
                (shift.iou >= scored[i].1 + self.cfg.recentre_min_gain).then_some(())?;
                let p = crate::recentre::shifted(out, self.target, pose, &self.centre, shift)?;
                Some((i, p))
            })
            .collect();
        let moved_poses: Vec<Pose> = moved.iter().map(|(_, p)| *p).collect();
        let moved_scores = render_scores(
            self.engine,
            self.object.model,
            self.target,
            &moved_poses,
            &self.cfg.score_weights(),
        );
        for ((i, p), s) in moved.into_iter().zip(moved_scores) {
            if s.0 < scored[i].0 {
                cands[i].pose = p;
                scored[i] = s;
            }
        }
    }

    /// [`Self::score`] of each candidate, rendered as one batch.
    fn score_all(&self, cands: &[Candidate]) -> Vec<(f64, f64)> {
        let poses: Vec<Pose> = cands.iter().map(|c| c.pose).collect();
        render_scores(
            self.engine,
            self.object.model,
            self.target,
            &poses,
            &self.cfg.score_weights(),
        )
    }

    /// The render-and-compare loss and the silhouette IoU: colour tells apart what the
    /// silhouette cannot, e.g. the flips of a box.
    fn score(&self, pose: &Pose) -> (f64, f64) {
        render_score(
            self.engine,
            self.object.model,
            self.target,
            pose,
            &self.cfg.score_weights(),
        )
    }

    /// U, the best's NCC and its rival ([`verify::spread_around`]).
    fn spread(&self, poses: &[Pose], scored: &[(f64, f64)], best: usize) -> verify::Spread {
        verify::spread_around(
            self.engine,
            self.object,
            self.target,
            poses,
            scored,
            best,
            self.cfg,
        )
    }

    /// The best distinct proposed candidates turned by the shape's self-similar turns (the
    /// right one of a box's half-turns may be missing from what the correspondences proposed),
    /// except the turns that are symmetries (they would only propose a twin); each aligned and
    /// scored.
    fn add_turns(
        &self,
        proposed: &[Pose],
        cands: &mut Vec<Candidate>,
        scored: &mut Vec<(f64, f64)>,
    ) {
        let seeds = verify::distinct_best(proposed, &scored[..proposed.len()], self.cfg.turn_seeds);
        let mut turned = Vec::new();
        for &i in &seeds {
            turned.extend(self.turned(&cands[i], &self.asymmetric_turns()));
        }
        self.align_all(&mut turned);
        let mut turned_scores = self.score_all(&turned);
        self.recentre(&mut turned, &mut turned_scores);
        scored.extend(turned_scores);
        cands.extend(turned);
    }

    /// `cand` turned by each of `turns` (object frame) about the point the shape's turns are
    /// about (`Symmetry::centre`).
    fn turned(&self, cand: &Candidate, turns: &[Matrix3<f64>]) -> Vec<Candidate> {
        candidates::turned(&self.object.symmetry.centre, cand, turns)
    }

    /// `seed` turned by each of the shape's turns that are not symmetries, each aligned.
    fn aligned_turns(&self, seed: &Candidate) -> Vec<Candidate> {
        let mut out = self.turned(seed, &self.asymmetric_turns());
        self.align_all(&mut out);
        out
    }

    /// `cfg.icp_candidates` candidates moved by depth ICP ([`crate::icp`]), each kept where
    /// it then verifies better: the best distinct ones ([`verify::distinct_best`]) first, so
    /// that a right rotation ranked below near copies of a wrong one is pulled in too, then
    /// the best of the rest.
    fn icp_best(&self, cands: &mut [Candidate], scored: &mut [(f64, f64)]) {
        if self.target.depth.is_none() || self.cfg.icp_candidates == 0 {
            return;
        }
        let poses: Vec<Pose> = cands.iter().map(|c| c.pose).collect();
        let mut order = verify::distinct_best(&poses, scored, self.cfg.icp_candidates);
        let mut rest: Vec<usize> = (0..cands.len()).filter(|i| !order.contains(i)).collect();
        rest.sort_by(|&a, &b| scored[a].0.total_cmp(&scored[b].0));
        order.extend(rest);
        for &i in order.iter().take(self.cfg.icp_candidates) {
            self.icp_one(&mut cands[i], &mut scored[i]);
        }
    }

    /// `cand` moved by depth ICP, kept where it then verifies better than `score`; unchanged
    /// without depth.
    fn icp_one(&self, cand: &mut Candidate, score: &mut (f64, f64)) {
        if self.target.depth.is_none() {
            return;
        }
        let Some(p) = crate::icp::icp(
            self.engine,
            self.object.model,
            self.target,
            &cand.pose,
            self.diameter,
            &self.cfg.icp,
        ) else {
            return;
        };
        let s = self.score(&p);
        if s.0 < score.0 {
            cand.pose = p;
            *score = s;
        }
    }

    /// The chosen candidate's own turns ([`Self::turn_one`]), then the new best's where one
    /// of those turns won, until the best is a candidate whose turns were tried or
    /// `cfg.turn_rounds` rounds are done. The turn search turned the proposals; after ICP and
    /// the polish the best can be a wrong turn of a rotation that none of them had.
    fn turn_best(
        &self,
        cands: &mut Vec<Candidate>,
        scored: &mut Vec<(f64, f64)>,
    ) -> Result<(), String> {
        let mut tried = Vec::new();
        for _ in 0..self.cfg.turn_rounds.max(1) {
            let best = best_scored(scored);
            if tried.contains(&best) {
                break;
            }
            tried.push(best);
            self.turn_one(best, cands, scored)?;
        }
        Ok(())
    }

    /// Candidate `seed` turned by the shape's turns (symmetries excepted), each aligned,
    /// moved by depth ICP where the scene has depth, and scored; the best distinct ones
    /// polished ([`Self::polish_best_since`]).
    fn turn_one(
        &self,
        seed: usize,
        cands: &mut Vec<Candidate>,
        scored: &mut Vec<(f64, f64)>,
    ) -> Result<(), String> {
        let first = cands.len();
        let mut turned = self.aligned_turns(&cands[seed]);
        let mut turned_scores = self.score_all(&turned);
        self.recentre(&mut turned, &mut turned_scores);
        for (mut c, mut s) in turned.into_iter().zip(turned_scores) {
            self.icp_one(&mut c, &mut s);
            cands.push(c);
            scored.push(s);
        }
        // The best turned ones get the polish too: ICP leaves a right rotation 10° off (a
        // face sliding along its own plane), and a wrong pose fitted exactly beats it there.
        self.polish_best_since(first, cands, scored)
    }

    /// The chosen candidate turned about each of the model's axes of revolution by every
    /// 360°/`cfg.axis_steps`, each scored, the best distinct ones polished. A shape round about an
    /// axis is taken for a solid of revolution when its print is nearly round too (a printed
    /// disc), and then no other search tries the angle about that axis: the correspondences
    /// alone would decide it. The turns keep the silhouette and the depth, so the texture
    /// terms decide among them.
    fn sweep_axes(
        &self,
        cands: &mut Vec<Candidate>,
        scored: &mut Vec<(f64, f64)>,
    ) -> Result<(), String> {
        let turns = self.sweep_turns();
        if turns.is_empty() {
            return Ok(());
        }
        let first = cands.len();
        let turned = self.turned(&cands[best_scored(scored)], &turns);
        scored.extend(self.score_all(&turned));
        cands.extend(turned);
        self.polish_best_since(first, cands, scored)
    }

    /// The axis sweep's turns: about each of the model's axes of revolution by every
    /// 360°/`cfg.axis_steps` (none without such an axis, or with fewer than 2 steps).
    fn sweep_turns(&self) -> Vec<Matrix3<f64>> {
        match self.cfg.axis_steps {
            steps if steps >= 2 => axis_turns(&self.object.symmetry.axes, steps),
            _ => Vec::new(),
        }
    }

    /// Polishes the best `cfg.polish_seeds` distinct candidates of those added since `first`
    /// ([`verify::distinct_best`]), as [`Self::polish`] does the proposals: of a seed's turns,
    /// the right one can be 8° off and verify worse than a wrong one that happens to lie
    /// closer to its own fit, until both are polished.
    fn polish_best_since(
        &self,
        first: usize,
        cands: &mut [Candidate],
        scored: &mut [(f64, f64)],
    ) -> Result<(), String> {
        let poses: Vec<Pose> = cands[first..].iter().map(|c| c.pose).collect();
        let seeds = verify::distinct_best(&poses, &scored[first..], self.cfg.polish_seeds.max(1));
        for i in seeds {
            self.polish_one(&mut cands[first + i], &mut scored[first + i])?;
        }
        Ok(())
    }

    /// The shape's self-similar turns (`Symmetry::shape_turns`) that are not symmetries of
    /// the model (those would only propose a twin).
    fn asymmetric_turns(&self) -> Vec<Matrix3<f64>> {
        let symmetry = self.object.symmetry;
        let twin = |f: &Matrix3<f64>| symmetry.is_twin(&Matrix3::identity(), f, 0.1);
        symmetry
            .shape_turns
            .iter()
            .filter(|f| !twin(f))
            .copied()
            .collect()
    }

    /// Whether one of the shape's turns of `cand` (symmetries excepted), aligned, verifies
    /// better than `score`, or one of the axis sweep's turns ([`Self::sweep_axes`]) better by
    /// more than `cfg.sweep_margin`: about the axis of a solid of revolution whose print is
    /// round too, every sweep turn renders the same and one of them verifies a hair better by
    /// noise alone, which is no reason to leave the fast path.
    fn turned_beats(&self, cand: &Candidate, score: f64) -> bool {
        // Lazily: the fast path stops at the first turn that beats the candidate.
        let turns = self.asymmetric_turns();
        let sweep = self.sweep_turns();
        let sweep_bar = score - self.cfg.sweep_margin * score.abs();
        self.turned(cand, &turns)
            .into_iter()
            .any(|c| self.score(&self.align(&c.pose)).0 < score)
            || self
                .turned(cand, &sweep)
                .into_iter()
                .any(|c| self.score(&c.pose).0 < sweep_bar)
    }

    /// A short refinement of the best distinct candidates, kept where it verifies better.
    fn polish(&self, cands: &mut [Candidate], scored: &mut [(f64, f64)]) -> Result<(), String> {
        let poses: Vec<Pose> = cands.iter().map(|c| c.pose).collect();
        let seeds = verify::distinct_best(&poses, scored, self.cfg.polish_seeds);
        for &i in &seeds {
            self.polish_one(&mut cands[i], &mut scored[i])?;
        }
        Ok(())
    }

    /// `cand` after `cfg.polish_iterations` of refinement, kept where it verifies better.
    fn polish_one(&self, cand: &mut Candidate, score: &mut (f64, f64)) -> Result<(), String> {
        let rc = crate::refine::RefineConfig {
            iterations: self.cfg.polish_iterations,
            ..Default::default()
        };
        let (p, rep) =
            crate::refine::refine(self.engine, self.object.model, self.target, &cand.pose, &rc)?;
        if rep.improved {
            let s = self.score(&p);
            if s.0 < score.0 {
                cand.pose = p;
                *score = s;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use x0_kernels::splat::Gaussians;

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
        let d_tex = turn_differences(
            &engine,
            &Model::on_host(&textured),
            &centre,
            &cam,
            &views,
            &turns,
        );
        let d_plain = turn_differences(
            &engine,
            &Model::on_host(&plain),
            &centre,
            &cam,
            &views,
            &turns,
        );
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

    #[test]
    fn a_faint_print_turned_is_no_symmetry_though_its_colour_barely_changes() {
        let engine = Engine::cpu("test");
        let mut faint = crate::testutil::textured_box();
        // The same print at a fifth of its contrast: every SH coefficient scaled towards grey.
        for v in faint.sh.iter_mut() {
            *v *= 0.2;
        }
        let cam = crate::testutil::camera();
        let views = views_at(400.0);
        let turns = shape_turns(&faint, &Vector3::zeros());
        let cfg = CoarseConfig::default();
        let centre = super::super::refine::model_centre(&faint);
        let cmp = crate::symmetry::turn_comparisons(
            &engine,
            &Model::on_host(&faint),
            &centre,
            &cam,
            &views,
            &turns,
        );
        // Two of the half-turns (the third maps the print's grey levels onto themselves and
        // only its hues differ) fit the outline and change the mean colour little: the colour
        // test alone would take them for symmetries; the structure refuses them.
        for i in [3, 6] {
            assert!(cmp[i].colour < cfg.symmetry_difference, "{cmp:?}");
            let s = cmp[i].structure.expect("textured");
            assert!(s < cfg.symmetry_structure, "{cmp:?}");
        }
    }

    /// A plain grey square prism (40 × 40 mm, 95 mm tall) under a gable roof 25 mm high whose
    /// ridge runs along x, of small Gaussians on its surface: a milk carton without print.
    fn gable_carton() -> Gaussians {
        let step = 2.5f64;
        let (h, top, roof) = (20.0f64, 40.0f64, 25.0f64);
        let grid = |n: f64| (0..=((2.0 * n / step) as usize)).map(move |i| i as f64 * step - n);
        let ridge = |y: f64| top + roof * (1.0 - y.abs() / h);
        let mut means = Vec::new();
        for a in grid(h) {
            for z in (0..=(95.0 / step) as usize).map(|k| k as f64 * step - 55.0) {
                for p in [[h, a, z], [-h, a, z], [a, h, z], [a, -h, z]] {
                    means.push(p);
                }
            }
            for b in grid(h) {
                means.push([a, b, -55.0]);
                means.push([a, b, ridge(b)]);
            }
            // The gable ends: triangles at x = ±20.
            for z in (0..=(roof / step) as usize).map(|k| top + k as f64 * step) {
                if z <= ridge(a) {
                    means.push([h, a, z]);
                    means.push([-h, a, z]);
                }
            }
        }
        let means: Vec<[f32; 3]> = means.iter().map(|p| p.map(|v| v as f32)).collect();
        let colours = vec![[0.6; 3]; means.len()];
        crate::testutil::dots(means, &colours)
    }

    #[test]
    fn a_turn_that_moves_the_outline_from_some_view_is_no_symmetry() {
        let engine = Engine::cpu("test");
        let g = gable_carton();
        let centre = super::super::refine::model_centre(&g);
        let turns = shape_turns(&g, &centre);
        let cfg = CoarseConfig::default();
        let cmp = crate::symmetry::turn_comparisons(
            &engine,
            &Model::on_host(&g),
            &centre,
            &crate::testutil::camera(),
            &views_at(450.0),
            &turns,
        );
        let about_z = |f: &Matrix3<f64>, angle: f64| {
            let w = x0_core::geom::so3_log(f);
            w.normalize().z.abs() > 0.99 && (w.norm() - angle).abs() < 1e-3
        };
        let half = turns.iter().position(|f| about_z(f, std::f64::consts::PI));
        let quarters: Vec<usize> = (0..turns.len())
            .filter(|&i| about_z(&turns[i], std::f64::consts::FRAC_PI_2))
            .collect();
        assert_eq!(quarters.len(), 2, "{turns:?}");
        // Untextured: no structure to look at. The half-turn about the carton's axis keeps
        // its outline from every view; the quarter-turns swing the gable round.
        let half = half.expect("the half-turn about z");
        assert!(cmp[half].structure.is_none(), "{cmp:?}");
        assert!(cmp[half].outline <= cfg.symmetry_outline, "{cmp:?}");
        // The colour alone would take the quarter-turns for symmetries.
        for i in quarters {
            assert!(cmp[i].colour < cfg.symmetry_difference, "{cmp:?}");
            assert!(cmp[i].outline > cfg.symmetry_outline, "{cmp:?}");
        }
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
        crate::testutil::dots(means, &colours)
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
        let diffs = turn_differences(&engine, &Model::on_host(&g), &centre, &cam, &views, &fs);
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
            near_axes: Vec::new(),
            centre: Vector3::new(0.0, 0.0, 10.0),
            shape_turns: Vec::new(),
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
            near_axes: Vec::new(),
            centre: Vector3::zeros(),
            shape_turns: Vec::new(),
        };
        let about_y = *nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), 0.7).matrix();
        assert!(rev.is_twin(&r, &(r * about_y), 0.1));
        assert!(!rev.is_twin(&r, &(r * quarter_x), 0.1));
    }

    /// A model rendered at a pose by the test camera: colour, silhouette and depth.
    struct Observed {
        rgb: Vec<f32>,
        mask: Vec<bool>,
        depth: Vec<f32>,
    }

    impl Observed {
        fn of(g: &Gaussians, pose: &Pose) -> Observed {
            let (rgb, mask, depth) = crate::testutil::observe(g, pose);
            Observed { rgb, mask, depth }
        }

        /// The observation as a target, its depth weighed at 16 mm.
        fn target(&self) -> Target<'_> {
            Target {
                cam: crate::testutil::camera(),
                rgb: &self.rgb,
                mask: &self.mask,
                depth: Some(TargetDepth {
                    mm: &self.depth,
                    scale_mm: 16.0,
                }),
            }
        }
    }

    #[test]
    fn the_fast_path_takes_no_sweep_turn_within_a_hair_for_a_rival() {
        use std::f64::consts::PI;
        let engine = Engine::cpu("test");
        let centre = Vector3::zeros();
        let r = nalgebra::Rotation3::from_euler_angles(0.6, 0.0, 0.4);
        let gt = kpose(r.matrix(), &Vector3::new(4.0, -6.0, 400.0));
        let cand = Candidate {
            pose: gt,
            evidence: PnpEvidence::NONE,
            source: Source::Pnp,
        };
        let bank = crate::testutil::bare_bank(128, 1, None);
        let cfg = CoarseConfig::default();
        // The disc's flips declared, so that only the sweep about z can offer a rival.
        let half = |a: Vector3<f64>| {
            *nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(a), PI).matrix()
        };
        let rings = ringed_disc();
        let symmetry = Symmetry {
            turns: vec![half(Vector3::x()), half(Vector3::y())],
            axes: vec![Vector3::z()],
            near_axes: Vec::new(),
            centre,
            shape_turns: shape_turns(&rings, &centre),
        };
        // (model, candidate's rotation about z): a disc printed with rings at its true pose,
        // whose turns about z all render alike; the printed disc 100° off, whose right turn
        // renders otherwise.
        let off =
            *nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), 100f64.to_radians()).matrix();
        for (model, turn, rival) in [
            (&rings, Matrix3::identity(), false),
            (&printed_disc(), off, true),
        ] {
            let seen = Observed::of(model, &gt);
            let target = seen.target();
            let object = CoarseObject {
                model: &Model::on_host(model),
                bank: &bank,
                index: &engine.index(&bank.desc, bank.dim).unwrap(),
                symmetry: &symmetry,
            };
            let verifier = test_verifier(&engine, &object, &target, &cfg, centre);
            let start = candidates::turned(&centre, &cand, &[turn]).remove(0);
            // The ringed disc's sweep turns verify within a hair of it (here: when its own score
            // is taken 0.5% worse, as noise can make it): no rival. The printed disc's right
            // turn verifies 8% better.
            let score = verifier.score(&start.pose).0;
            assert_eq!(verifier.turned_beats(&start, score), rival);
            let beats = verifier.turned_beats(&start, 1.005 * score);
            assert_eq!(beats, rival, "printed: {rival}");
        }
    }

    #[test]
    fn the_rival_is_the_best_distinct_candidate_within_the_margin() {
        use std::f64::consts::PI;
        let engine = Engine::cpu("test");
        let g = crate::testutil::textured_box();
        let r = nalgebra::Rotation3::from_euler_angles(0.5, -0.6, 0.3);
        let gt = kpose(r.matrix(), &Vector3::new(0.0, 0.0, 400.0));
        let seen = Observed::of(&g, &gt);
        let target = seen.target();
        let bank = crate::testutil::bare_bank(128, 1, None);
        let symmetry = Symmetry::default();
        let object = CoarseObject {
            model: &Model::on_host(&g),
            bank: &bank,
            index: &engine.index(&bank.desc, bank.dim).unwrap(),
            symmetry: &symmetry,
        };
        let start = Candidate {
            pose: gt,
            evidence: PnpEvidence::NONE,
            source: Source::Pnp,
        };
        let about_z = |deg: f64| {
            *nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), deg.to_radians()).matrix()
        };
        // The best, a near copy, two distinct turns within the margin, one outside it.
        let poses: Vec<Pose> = [0.0, 5.0, 90.0, 180.0, -90.0]
            .iter()
            .map(|&deg| candidates::turned(&Vector3::zeros(), &start, &[about_z(deg)])[0].pose)
            .collect();
        let scored = [
            (1.0, 0.9),
            (1.01, 0.9),
            (1.08, 0.8),
            (1.05, 0.8),
            (1.5, 0.5),
        ];
        let cfg = CoarseConfig::default();
        let spread = verify::spread_around(&engine, &object, &target, &poses, &scored, 0, &cfg);
        assert_eq!(spread.rival, Some(3));
        assert!((spread.rad - PI).abs() < 1e-6, "{}", spread.rad);
        // The near copy alone is no rival.
        let spread = verify::spread_around(
            &engine,
            &object,
            &target,
            &poses[..2],
            &scored[..2],
            0,
            &cfg,
        );
        assert_eq!(spread.rival, None);
        // A declared symmetry's twin is none either.
        let half = Symmetry {
            turns: vec![about_z(180.0)],
            ..Symmetry::default()
        };
        let object = CoarseObject {
            symmetry: &half,
            ..object
        };
        let spread = verify::spread_around(&engine, &object, &target, &poses, &scored, 0, &cfg);
        assert_eq!(spread.rival, Some(2));
    }

    /// [`printed_disc`]'s shape printed with rings (round in shape and print).
    fn ringed_disc() -> Gaussians {
        let means = printed_disc().means;
        let colours: Vec<[f64; 3]> = means
            .iter()
            .map(|m| {
                let r = (m[0] as f64).hypot(m[1] as f64);
                let ring = if m[2] > 4.0 && ((r / 8.0) as usize).is_multiple_of(2) {
                    0.9
                } else {
                    0.3
                };
                [ring; 3]
            })
            .collect();
        crate::testutil::dots(means, &colours)
    }

    /// A disc (radius 40 mm, 10 mm thick, axis z) printed on its top face with one bright
    /// sector and a dark bar: round in shape, not in print.
    fn printed_disc() -> Gaussians {
        let mut means = Vec::new();
        let mut colours = Vec::new();
        let step = 2.5f32;
        for i in -16..=16 {
            for j in -16..=16 {
                let (x, y) = (i as f32 * step, j as f32 * step);
                if x.hypot(y) > 40.0 {
                    continue;
                }
                let phi = y.atan2(x);
                let top = if (0.0..1.0).contains(&phi) {
                    0.95
                } else if x.abs() < 4.0 && y < -10.0 {
                    0.05
                } else {
                    0.5
                };
                for (z, c) in [(5.0, top), (-5.0, 0.5)] {
                    means.push([x, y, z]);
                    colours.push(c);
                }
            }
        }
        for k in 0..100 {
            let phi = std::f32::consts::TAU * k as f32 / 100.0;
            for z in [-2.5f32, 0.0, 2.5] {
                means.push([40.0 * phi.cos(), 40.0 * phi.sin(), z]);
                colours.push(0.5);
            }
        }
        let colours: Vec<[f64; 3]> = colours.iter().map(|&c| [c; 3]).collect();
        crate::testutil::dots(means, &colours)
    }

    #[test]
    fn the_sweep_about_an_axis_of_revolution_finds_a_printed_discs_angle() {
        let engine = Engine::cpu("test");
        let g = printed_disc();
        let r = nalgebra::Rotation3::from_euler_angles(0.6, 0.0, 0.4);
        let gt = kpose(r.matrix(), &Vector3::new(4.0, -6.0, 400.0));
        let mut seen = Observed::of(&g, &gt);
        // Another light: darker, with an offset.
        seen.rgb.iter_mut().for_each(|v| *v = 0.6 * *v + 0.05);
        let target = seen.target();
        let centre = Vector3::zeros();
        let start = Candidate {
            pose: gt,
            evidence: PnpEvidence::NONE,
            source: Source::Pnp,
        };
        let off = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), 100f64.to_radians());
        let start = candidates::turned(&centre, &start, &[*off.matrix()]).remove(0);
        let turns = axis_turns(&[Vector3::z()], 24);
        assert_eq!(turns.len(), 23);
        let mut cands = candidates::turned(&centre, &start, &turns);
        cands.push(start);
        let w = CoarseConfig::default().score_weights();
        let scores: Vec<(f64, f64)> = cands
            .iter()
            .map(|c| render_score(&engine, &Model::on_host(&g), &target, &c.pose, &w))
            .collect();
        let best = &cands[best_scored(&scores)].pose;
        let (rb, _) = to_na(best);
        let err = x0_core::geom::rotation_angle_between(&rb, r.matrix()).to_degrees();
        // 100° off, in 15° steps: the nearest turn is 5° from the truth.
        assert!(err < 6.0, "{err}");
    }

    /// [`printed_disc`] with rings on its bottom face (`bottom_rings`) or its bottom left
    /// plain, and with rings on its top instead of the print where `top_rings`.
    fn disc_faces(bottom_rings: bool, top_rings: bool) -> Gaussians {
        let mut g = printed_disc();
        let rings = ringed_disc();
        for (i, m) in g.means.iter().enumerate() {
            let ringed = (m[2] < -4.0 && bottom_rings) || (m[2] > 4.0 && top_rings);
            if ringed {
                // The ringed disc's top colour at the mirrored point.
                let mirrored = rings
                    .means
                    .iter()
                    .position(|q| q[0] == m[0] && q[1] == m[1] && q[2] > 4.0);
                let j = mirrored.expect("the ringed disc has the same points");
                g.sh[3 * i..3 * i + 3].copy_from_slice(&rings.sh[3 * j..3 * j + 3]);
            }
        }
        g
    }

    #[test]
    fn a_disc_printed_on_one_face_has_a_near_axis_whose_turns_count_towards_the_spread() {
        use std::f64::consts::PI;
        let engine = Engine::cpu("test");
        let cfg = CoarseConfig::default();
        let centre = Vector3::zeros();
        // Three views of the ringed bottom face, one of the printed top.
        let view = |a: f64, b: f64, c: f64| {
            let r = *nalgebra::Rotation3::from_euler_angles(a, b, c).matrix();
            (r, Vector3::new(0.0, 0.0, 400.0))
        };
        let views = [
            view(0.5, 0.3, 0.0),
            view(-0.4, 0.2, 1.0),
            view(0.2, -0.5, 2.0),
            view(PI - 0.4, 0.3, 0.5),
        ];
        let symmetry_of = |g: &Gaussians| {
            let turns = symmetry_turns(g, &centre);
            let fs: Vec<Matrix3<f64>> = turns.iter().map(|(_, f)| *f).collect();
            let cam = crate::testutil::camera();
            let model = Model::on_host(g);
            let cmp =
                crate::symmetry::turn_comparisons(&engine, &model, &centre, &cam, &views, &fs);
            (Symmetry::from_comparisons(&turns, &cmp, &cfg, centre), cmp)
        };
        // Printed on top, ringed below: taken for a solid of revolution (three views of four
        // cannot tell its turns apart), but a near one (the fourth can).
        let one_sided = disc_faces(true, false);
        let (near, cmp) = symmetry_of(&one_sided);
        assert_eq!(near.axes.len(), 1, "{cmp:?}");
        assert!(near.axes[0].z.abs() > 0.999);
        assert_eq!(near.near_axes, near.axes, "{cmp:?}");
        // Ringed on both faces: a sure one.
        let (sure, cmp) = symmetry_of(&disc_faces(true, true));
        assert_eq!(sure.axes.len(), 1, "{cmp:?}");
        assert!(sure.near_axes.is_empty(), "{cmp:?}");
        // Seen from below, the disc and its turn by 120° about its axis verify as well: a
        // near axis's turn counts towards U, a sure axis's does not.
        let (gt, _) = views[0];
        let gt = kpose(&gt, &views[0].1);
        let seen = Observed::of(&one_sided, &gt);
        let target = seen.target();
        let bank = crate::testutil::bare_bank(128, 1, None);
        let index = engine.index(&bank.desc, bank.dim).unwrap();
        let start = Candidate {
            pose: gt,
            evidence: PnpEvidence::NONE,
            source: Source::Pnp,
        };
        let third = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), 2.0 * PI / 3.0);
        let poses = [
            gt,
            candidates::turned(&centre, &start, &[*third.matrix()])[0].pose,
        ];
        let scored = [(1.0, 0.9), (1.01, 0.9)];
        let model = Model::on_host(&one_sided);
        for (symmetry, rad) in [(&near, 2.0 * PI / 3.0), (&sure, 0.0)] {
            let object = CoarseObject {
                model: &model,
                bank: &bank,
                index: &index,
                symmetry,
            };
            let spread = verify::spread_around(&engine, &object, &target, &poses, &scored, 0, &cfg);
            assert!((spread.rad - rad).abs() < 1e-6, "{} {rad}", spread.rad);
        }
    }

    #[test]
    fn a_box_slid_along_its_long_axis_is_shifted_back_onto_its_silhouette() {
        let scene = BoxAtGt::new();
        let (engine, gt, centre) = (&scene.engine, scene.gt, scene.centre);
        let target = scene.seen.target();
        let cfg = CoarseConfig::default();
        let plain = Asymmetric::new(engine, &scene.model, centre);
        let object = plain.object();
        let verifier = test_verifier(engine, &object, &target, &cfg, centre);
        // The right rotation, 14 mm along the box's 60 mm axis: depth alignment keeps it
        // there (its faces slide along themselves).
        let (r, t) = to_na(&gt);
        let slid = kpose(&r, &(t + r * Vector3::new(14.0, 0.0, 0.0)));
        let mut cands = vec![pnp_candidate(slid)];
        verifier.align_all(&mut cands);
        let mut scored = verifier.score_all(&cands);
        let before = scored[0];
        verifier.recentre(&mut cands, &mut scored);
        let off = |p: &Pose| (to_na(p).1 - t).norm();
        assert!(off(&slid) > 13.0);
        assert!(
            off(&cands[0].pose) < 3.0,
            "{} mm off after the shift",
            off(&cands[0].pose)
        );
        assert!(
            scored[0].0 < before.0 && scored[0].1 > before.1 + 0.1,
            "{before:?} → {:?}",
            scored[0]
        );
        // Where the silhouette already lies on the mask, nothing moves.
        let mut at_gt = vec![pnp_candidate(gt)];
        let mut s = verifier.score_all(&at_gt);
        verifier.recentre(&mut at_gt, &mut s);
        assert_eq!(at_gt[0].pose.t, gt.t);
        // Off: no shift.
        let off_cfg = CoarseConfig {
            recentre_range: 0.0,
            ..CoarseConfig::default()
        };
        let verifier = Verifier {
            cfg: &off_cfg,
            ..verifier
        };
        let mut c = vec![pnp_candidate(slid)];
        let mut s = verifier.score_all(&c);
        verifier.recentre(&mut c, &mut s);
        assert_eq!(c[0].pose.t, slid.t);
    }

    #[test]
    fn the_best_distinct_turned_candidates_are_each_polished() {
        let scene = BoxAtGt::new();
        let (engine, gt, centre) = (&scene.engine, scene.gt, scene.centre);
        let target = scene.seen.target();
        let plain = Asymmetric::new(engine, &scene.model, centre);
        let object = plain.object();
        // The right rotation 6° off, and its half-turn about the box's z axis 6° off: two
        // distinct turns of one seed, neither fitted.
        let (r, t) = to_na(&gt);
        let tilt = *nalgebra::Rotation3::from_euler_angles(6f64.to_radians(), 0.0, 0.0).matrix();
        let half = *nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI)
            .matrix();
        let turns = [tilt * r, tilt * r * half];
        let polished = |seeds: usize| {
            let cfg = CoarseConfig {
                polish_seeds: seeds,
                ..CoarseConfig::default()
            };
            let verifier = test_verifier(engine, &object, &target, &cfg, centre);
            let mut cands: Vec<Candidate> =
                turns.iter().map(|r| pnp_candidate(kpose(r, &t))).collect();
            let mut scored = verifier.score_all(&cands);
            let before = scored.clone();
            verifier
                .polish_best_since(0, &mut cands, &mut scored)
                .unwrap();
            let improved: Vec<bool> = (0..2).map(|i| scored[i].0 < before[i].0).collect();
            (improved, before)
        };
        // Both polished (the default two seeds), each kept because it verifies better.
        let (improved, before) = polished(2);
        assert_eq!(improved, [true, true], "{before:?}");
        // One seed: only the better of the two.
        let best = usize::from(before[1].0 < before[0].0);
        let (improved, _) = polished(1);
        assert_eq!(improved.iter().filter(|&&b| b).count(), 1);
        assert!(improved[best]);
    }

    #[test]
    fn a_turn_that_wins_has_its_own_turns_tried() {
        use std::f64::consts::PI;
        let scene = BoxAtGt::new();
        let (engine, gt, centre) = (&scene.engine, scene.gt, scene.centre);
        let target = scene.seen.target();
        let mut plain = Asymmetric::new(engine, &scene.model, centre);
        let (r, t) = to_na(&gt);
        let half = |a: Vector3<f64>| {
            *nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(a), PI).matrix()
        };
        let halves = [half(Vector3::x()), half(Vector3::y()), half(Vector3::z())];
        let wrong = |h: &Matrix3<f64>| pnp_candidate(kpose(&(r * h), &t));
        // The box's three half-turns keep its outline; the worst-verifying one is the seed,
        // and the shape's turns are the other two, so that none of the seed's own turns is
        // right (each is another wrong half-turn, which verifies better) and a turn of the
        // better of those is.
        let cfg = CoarseConfig::default();
        let worst = {
            let object = plain.object();
            let verifier = test_verifier(engine, &object, &target, &cfg, centre);
            let cands: Vec<Candidate> = halves.iter().map(wrong).collect();
            let scored = verifier.score_all(&cands);
            (0..3)
                .max_by(|&a, &b| scored[a].0.total_cmp(&scored[b].0))
                .unwrap()
        };
        plain.symmetry.shape_turns = (0..3).filter(|&i| i != worst).map(|i| halves[i]).collect();
        let chosen_error = |rounds: usize| {
            let cfg = CoarseConfig {
                turn_rounds: rounds,
                ..CoarseConfig::default()
            };
            let object = plain.object();
            let verifier = test_verifier(engine, &object, &target, &cfg, centre);
            let mut cands = vec![wrong(&halves[worst])];
            let mut scored = verifier.score_all(&cands);
            verifier.turn_best(&mut cands, &mut scored).unwrap();
            let chosen = to_na(&cands[best_scored(&scored)].pose).0;
            x0_core::geom::rotation_angle_between(&chosen, &r).to_degrees()
        };
        // One round: the seed's turns only, a wrong half-turn wins.
        let once = chosen_error(1);
        assert!(once > 170.0, "{once}° off after one round");
        // The default rounds: the winner's own turns are tried, the right pose among them.
        let rounds = chosen_error(CoarseConfig::default().turn_rounds);
        assert!(rounds < 3.0, "{rounds}° off after the default rounds");
    }

    /// A model with no symmetry declared and a bare bank: what a [`CoarseObject`] of it
    /// borrows, owned in one place.
    struct Asymmetric<'g> {
        model: Model<'g>,
        bank: FeatureBank,
        index: SearchIndex,
        symmetry: Symmetry,
    }

    impl<'g> Asymmetric<'g> {
        fn new(engine: &Engine, gaussians: &'g Gaussians, centre: Vector3<f64>) -> Self {
            let bank = crate::testutil::bare_bank(128, 1, None);
            let index = engine.index(&bank.desc, bank.dim).unwrap();
            let symmetry = Symmetry {
                turns: Vec::new(),
                axes: Vec::new(),
                near_axes: Vec::new(),
                centre,
                shape_turns: Vec::new(),
            };
            Asymmetric {
                model: Model::on_host(gaussians),
                bank,
                index,
                symmetry,
            }
        }

        fn object(&self) -> CoarseObject<'_> {
            CoarseObject {
                model: &self.model,
                bank: &self.bank,
                index: &self.index,
                symmetry: &self.symmetry,
            }
        }
    }

    /// The textured box observed at its test pose: the scene of the verifier's tests.
    struct BoxAtGt {
        engine: Engine,
        model: Gaussians,
        gt: Pose,
        seen: Observed,
        /// The model's centre.
        centre: Vector3<f64>,
    }

    impl BoxAtGt {
        fn new() -> Self {
            let model = crate::testutil::textured_box();
            let gt = crate::testutil::gt_pose();
            BoxAtGt {
                engine: Engine::cpu("test"),
                seen: Observed::of(&model, &gt),
                centre: crate::refine::model_centre(&model),
                model,
                gt,
            }
        }
    }

    /// A verifier of `object` against `target` under `cfg`, for a test model 80 mm across.
    fn test_verifier<'a>(
        engine: &'a Engine,
        object: &'a CoarseObject<'a>,
        target: &'a Target<'a>,
        cfg: &'a CoarseConfig,
        centre: Vector3<f64>,
    ) -> Verifier<'a> {
        Verifier {
            engine,
            object,
            target,
            cfg,
            diameter: 80.0,
            centre,
        }
    }

    /// A candidate at `pose` with no PnP evidence.
    fn pnp_candidate(pose: Pose) -> Candidate {
        Candidate {
            pose,
            evidence: PnpEvidence::NONE,
            source: Source::Pnp,
        }
    }
}
