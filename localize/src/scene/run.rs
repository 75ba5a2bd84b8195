//! One scene's pass over its target images, detection by detection: the coarse pose (with the
//! fast path, retracted where the track contradicts it), the route, the refinement, the
//! temporal block, and the estimate with its route record.

use super::detections::{Det, read_depth};
use super::route::{Route, RouteRecord, calibrated_eps};
use super::{EvalConfig, EvalError, EvalParams, ObjectModel, RoutePolicy};
use crate::coarse::to_na;
use crate::coarse::{
    Coarse, CoarseConfig, CoarseObject, DescribedCrops, Detection, coarse_pose, describe_crops,
};
use crate::refine::{refine, render_score};
use crate::temporal::{Temporal, TrackFrame};
use nalgebra::{Matrix3, Vector3};
use std::collections::BTreeMap;
use std::time::Instant;
use x0_bop::Task;
use x0_bop::image::RgbImage;
use x0_bop::layout::SceneLayout;
use x0_bop::results::Estimate;
use x0_bop::scene::{SceneCamera, camera_k};
use x0_core::counts::DeviceCounts;
use x0_kernels::engine::Engine;
use x0_kernels::splat::Pose;
use x0_onboard::features::Extractor;
use x0_protocol::artifacts::SceneStats;

/// A tracked estimate, for the closing pass: its frame, its index in the scene's estimates,
/// the coarse result (the crop it is checked against) and its object.
pub(super) struct Tracked<'m> {
    pub frame: TrackFrame<'m>,
    pub index: usize,
    pub coarse: Coarse,
    pub obj_id: u32,
}

/// The scene's state while its images are localised.
pub(super) struct SceneRun<'a> {
    pub engine: &'a Engine,
    pub p: &'a EvalParams,
    pub cfg: &'a EvalConfig,
    pub models: &'a BTreeMap<u32, ObjectModel>,
    /// The descriptor of crops, opened once for the scene (the banks were checked against it).
    pub extractor: &'a Extractor<'a>,
    /// The temporal block runs (video scenes, or forced on).
    pub temporal_on: bool,
    pub temporal: Temporal,
    /// The scene's estimates so far, in image order.
    pub estimates: Vec<Estimate>,
    pub routes: Vec<RouteRecord>,
    pub stats: SceneStats,
    pub tracked: Vec<Tracked<'a>>,
    /// Per object: the C of its detections that went the whole coarse path (ε's calibration).
    pub full_path_c: BTreeMap<u32, Vec<f64>>,
}

/// One image being localised.
struct Frame<'i> {
    im_id: u32,
    img: &'i RgbImage,
    k: [f64; 9],
    depth: Option<&'i [f32]>,
    /// The image's detections, in the order they are localised.
    dets: &'i [Det],
    /// In-plane crops described ahead, by detection index (a batching extractor describes
    /// the next detections' with the current one's; dropped once a detection is done).
    crops: BTreeMap<usize, DescribedCrops>,
    /// Tracks already given a detection in this image.
    taken: Vec<usize>,
    /// This image's estimates (their time is set when the image is done).
    estimates: Vec<Estimate>,
}

impl Frame<'_> {
    /// Detection `d` of this image, as the coarse stage takes it.
    fn detection<'d>(&'d self, d: &'d Det) -> Detection<'d> {
        Detection {
            rgb: &self.img.data,
            width: self.img.width,
            height: self.img.height,
            k: self.k,
            mask: &d.mask,
            bbox: d.bbox,
            depth: self.depth,
        }
    }
}

/// What the refinement route made of a coarse pose.
struct Refined {
    pose: Pose,
    /// Silhouette IoU of `pose` against the detection.
    iou: f64,
    /// Refinement iterations run (the rival's included).
    iterations: usize,
    /// Whether the coarse stage's rival won the refinement (`None`: no rival refined).
    rival_won: Option<bool>,
}

impl Refined {
    /// The coarse pose as it is (the fast route).
    fn unrefined(c: &Coarse) -> Refined {
        Refined {
            pose: c.pose,
            iou: c.iou,
            iterations: 0,
            rival_won: None,
        }
    }
}

/// The coarse stage's answer for one detection.
struct CoarseAnswer {
    coarse: Option<Coarse>,
    /// It stopped early, but the track's prediction contradicted it, so it ran again whole.
    retracted: bool,
}

impl<'a> SceneRun<'a> {
    /// Localise every kept detection of one target image.
    pub fn image(
        &mut self,
        im_id: u32,
        list: Vec<Det>,
        sl: &SceneLayout,
        camera: &SceneCamera,
    ) -> Result<(), EvalError> {
        let t_img = Instant::now();
        self.stats.images += 1;
        if list.is_empty() {
            return Ok(());
        }
        let img = RgbImage::read(&sl.find_colour_image(im_id)?)?;
        let k = camera_k(&sl.scene_camera(), camera, im_id)?;
        let depth = if self.cfg.use_depth {
            read_depth(sl, camera, im_id, img.width, img.height)?
        } else {
            None
        };
        // Every mask checked first: detections are described ahead of their turn.
        if let Some(d) = list
            .iter()
            .find(|d| d.mask.len() != (img.width * img.height) as usize)
        {
            return Err(EvalError::BadInput(format!(
                "scene {} image {im_id}: a detection mask of {} pixels for a {}x{} image",
                self.p.scene_id,
                d.mask.len(),
                img.width,
                img.height
            )));
        }
        let mut frame = Frame {
            im_id,
            img: &img,
            k,
            depth: depth.as_deref(),
            dets: &list,
            crops: BTreeMap::new(),
            taken: Vec::new(),
            estimates: Vec::new(),
        };
        for (di, d) in list.iter().enumerate() {
            self.detection(&mut frame, di, d)?;
            frame.crops.remove(&di);
        }
        let secs = t_img.elapsed().as_secs_f64();
        for e in &mut frame.estimates {
            e.time = secs;
        }
        self.estimates.extend(frame.estimates);
        Ok(())
    }

    /// The in-plane crops of detection `from` described, with those of the next detections
    /// where the extractor batches (enough of them to fill one batch).
    fn describe_ahead(&self, frame: &mut Frame, from: usize) -> Result<(), EvalError> {
        let steps = self.cfg.coarse.in_plane_steps.max(1);
        let upto = (from + self.extractor.batch().div_ceil(steps).max(1)).min(frame.dets.len());
        let items: Vec<_> = frame.dets[from..upto]
            .iter()
            .map(|d| (frame.detection(d), &self.models[&d.obj_id].bank))
            .collect();
        let described =
            describe_crops(self.extractor, &items, &self.cfg.coarse).map_err(EvalError::Compute)?;
        drop(items);
        frame.crops.extend((from..upto).zip(described));
        Ok(())
    }

    /// The coarse pose of detection `di`, under the fast path where routing allows it.
    fn coarse(
        &mut self,
        frame: &mut Frame,
        di: usize,
        d: &Det,
        eps: f64,
    ) -> Result<CoarseAnswer, EvalError> {
        if !frame.crops.contains_key(&di) {
            self.describe_ahead(frame, di)?;
        }
        let frame: &Frame = frame;
        let (cfg, model) = (self.cfg, &self.models[&d.obj_id]);
        let run_coarse = |exit: Option<(f64, f64)>| {
            coarse_pose(
                self.engine,
                &CoarseObject {
                    model: &model.model,
                    bank: &model.bank,
                    index: &model.index,
                    symmetry: &model.symmetry,
                },
                &frame.crops[&di],
                &frame.detection(d),
                &CoarseConfig {
                    early_exit: exit,
                    ..cfg.coarse.clone()
                },
                (self.p.scene_id as u64) << 32 | (frame.im_id as u64) << 8 | di as u64,
            )
            .map_err(EvalError::Compute)
        };
        let early_exit = cfg.route == RoutePolicy::Adaptive && cfg.early_exit;
        let mut coarse = run_coarse(early_exit.then_some((eps, cfg.eta_u)))?;
        // A fast answer that the track's prediction contradicts goes the whole coarse path
        // after all: the early exit never saw the turned candidates.
        let retracted = coarse.as_ref().is_some_and(|c| {
            c.early_exit && self.follow(frame, d, c).1.is_some_and(|a| a > cfg.eta_u)
        });
        if retracted {
            coarse = run_coarse(None)?;
        }
        if let Some(c) = coarse.as_ref().filter(|c| !c.early_exit) {
            self.full_path_c
                .entry(d.obj_id)
                .or_default()
                .push(c.confidence());
        }
        Ok(CoarseAnswer { coarse, retracted })
    }

    /// The refined coarse pose, or, where the coarse stage left a rival and
    /// `cfg.refine_rivals` is on, whichever of the two refined poses verifies better: a right
    /// pose 10° off verifies worse than a wrong half-turn fitted exactly, and the refinement's
    /// wider basin (its blurred levels) brings it in where the coarse stage's polish did not.
    fn refine(&self, model: &ObjectModel, c: &Coarse) -> Result<Refined, EvalError> {
        let (g, target) = (&model.model, c.target());
        let run = |start: &Pose| {
            refine(self.engine, g, &target, start, &self.cfg.refine).map_err(EvalError::Compute)
        };
        let (pose, rep) = run(&c.pose)?;
        let chosen = Refined {
            pose,
            iou: if rep.improved { rep.iou } else { c.iou },
            iterations: rep.iterations,
            rival_won: None,
        };
        let Some(rival) = c.rival.filter(|_| self.cfg.refine_rivals) else {
            return Ok(chosen);
        };
        let (rival_pose, rival_rep) = run(&rival)?;
        let w = self.cfg.coarse.score_weights();
        let (s_chosen, _) = render_score(self.engine, g, &target, &chosen.pose, &w);
        let (s_rival, iou_rival) = render_score(self.engine, g, &target, &rival_pose, &w);
        let iterations = chosen.iterations + rival_rep.iterations;
        Ok(if s_rival < s_chosen {
            Refined {
                pose: rival_pose,
                iou: iou_rival,
                iterations,
                rival_won: Some(true),
            }
        } else {
            Refined {
                iterations,
                rival_won: Some(false),
                ..chosen
            }
        })
    }

    /// The temporal prediction for a coarse pose's instance (nearest track of the object),
    /// and its rotation from the pose up to symmetry (a symmetric twin of the prediction
    /// agrees with it).
    fn follow(&self, frame: &Frame, d: &Det, c: &Coarse) -> (Option<usize>, Option<f64>) {
        let (r, t) = to_na(&c.pose);
        let track = self
            .temporal_on
            .then(|| self.temporal.associate(d.obj_id, &t, &frame.taken))
            .flatten();
        let prediction = track.and_then(|i| self.temporal.predict(i, frame.im_id as f64));
        let symmetry = &self.models[&d.obj_id].symmetry;
        let disagreement = prediction
            .as_ref()
            .map(|pr| x0_core::geom::rotation_angle_between(&symmetry.nearest(&r, &pr.r), &pr.r));
        (track, disagreement)
    }

    /// Localise one detection: coarse pose, route, refinement, temporal block, estimate.
    fn detection(&mut self, frame: &mut Frame, di: usize, d: &Det) -> Result<(), EvalError> {
        let (cfg, models) = (self.cfg, self.models);
        let model = &models[&d.obj_id];
        let ids = (self.p.scene_id, frame.im_id, d.obj_id);
        self.stats.detections += 1;
        let mut ms = BTreeMap::new();
        let t = Instant::now();
        let before = self.engine.counts();
        let eps = calibrated_eps(
            cfg,
            self.full_path_c.get(&d.obj_id).map_or(&[], Vec::as_slice),
        );
        let CoarseAnswer { coarse, retracted } = self.coarse(frame, di, d, eps)?;
        ms.insert("coarse".to_string(), t.elapsed().as_secs_f64() * 1e3);
        let Some(c) = coarse else {
            let record = RouteRecord::unlocalised(ids, d.score, ms, eps, retracted);
            self.record(record, &before);
            return Ok(());
        };
        let (cr, _) = to_na(&c.pose);
        let (track, disagreement) = self.follow(frame, d, &c);
        let confidence = c.confidence();
        // U: the spread of the hypotheses, and the disagreement with the prediction.
        let uncertainty = c.spread_rad.max(disagreement.unwrap_or(0.0));
        let novelty = c.novelty - model.bank.nll_quantiles[1] as f64;
        let route = Route::choose(cfg, eps, confidence, uncertainty, novelty);
        let mut refined = Refined::unrefined(&c);
        if route == Route::Refine {
            let t = Instant::now();
            refined = self.refine(model, &c)?;
            ms.insert("refine".to_string(), t.elapsed().as_secs_f64() * 1e3);
        }
        let (mut pose, iou_final) = (refined.pose, refined.iou);
        let mut temporal_action = None;
        let mut tracked = None;
        if self.temporal_on {
            let conf = confidence.max(iou_final);
            let (r, t) = to_na(&pose);
            let (idx, action, fused) = self.temporal_step(frame, d, &c, track, &pose, conf);
            tracked = Some((idx, r, t, conf));
            pose = fused;
            temporal_action = Some(action.to_string());
        }
        let score = estimate_score(self.p.task, d.score, iou_final, uncertainty);
        self.emit(frame, d, &c, pose, score, tracked);
        *self
            .stats
            .routes
            .entry(route.as_str().to_string())
            .or_default() += 1;
        let record = RouteRecord {
            confidence,
            uncertainty,
            novelty,
            route,
            source: c.source.into(),
            inliers: c.inliers,
            correspondences: c.correspondences,
            ncc_coarse: c.ncc,
            iou_coarse: c.iou,
            iou_final,
            refine_iterations: refined.iterations,
            rival_won: refined.rival_won,
            score,
            temporal: temporal_action,
            prediction_disagreement: disagreement,
            coarse_ms: c
                .stage_ms
                .iter()
                .map(|(k, v)| (k.to_string(), *v))
                .collect(),
            confidence_initial: c.initial_confidence,
            initial_change_deg: x0_core::geom::rotation_angle_between(
                &to_na(&c.initial_pose).0,
                &cr,
            )
            .to_degrees(),
            early_exit: c.early_exit,
            ..RouteRecord::unlocalised(ids, d.score, ms, eps, retracted)
        };
        self.record(record, &before);
        Ok(())
    }

    /// Keeps a detection's route record with what the engine did for it since `before`,
    /// and adds that to the scene's total.
    fn record(&mut self, mut record: RouteRecord, before: &DeviceCounts) {
        record.device = self.engine.counts().since(before);
        if let Some(m) = self.models.get(&record.obj_id) {
            record.features = m.bank.extractor.clone();
        }
        self.stats.device.add(&record.device);
        self.routes.push(record);
    }

    /// The temporal block's update with the detection's pose: its track, its action, and the
    /// pose to emit. An outlier is replaced by the prediction only when the prediction also
    /// explains this frame better (render-and-compare on the crop): the track may be the one
    /// that is wrong (a box's flip can win the window's majority).
    fn temporal_step(
        &mut self,
        frame: &mut Frame,
        d: &Det,
        c: &Coarse,
        track: Option<usize>,
        pose: &Pose,
        conf: f64,
    ) -> (usize, &'static str, Pose) {
        let model = &self.models[&d.obj_id];
        let (r, t) = to_na(pose);
        let (idx, f) = self.temporal.update(
            d.obj_id,
            track,
            frame.im_id as f64,
            (r, t),
            conf,
            &model.symmetry,
        );
        frame.taken.push(idx);
        let mut action = f.action;
        let predicted = Pose { r: f.r, t: f.t };
        if action == "replaced" {
            let target = c.target();
            let g = &model.model;
            let w = self.cfg.coarse.score_weights();
            let l_meas = render_score(self.engine, g, &target, pose, &w).0;
            let l_pred = render_score(self.engine, g, &target, &predicted, &w).0;
            if l_meas <= l_pred {
                action = "kept";
            }
        }
        let out = if action != "kept" { predicted } else { *pose };
        (idx, action, out)
    }

    /// The estimate of a finite pose in front of the camera (rotation projected onto SO(3)),
    /// remembered for the closing pass where it was tracked.
    fn emit(
        &mut self,
        frame: &mut Frame,
        d: &Det,
        c: &Coarse,
        pose: Pose,
        score: f64,
        tracked: Option<(usize, Matrix3<f64>, Vector3<f64>, f64)>,
    ) {
        let finite = pose
            .r
            .iter()
            .flatten()
            .chain(&pose.t)
            .all(|v| v.is_finite());
        if !finite || pose.t[2] <= 0.0 {
            return;
        }
        let r = Matrix3::from_fn(|i, j| pose.r[i][j]);
        let (r, _) = x0_core::geom::nearest_rotation(&r);
        if let Some((track, mr, mt, confidence)) = tracked
            && self.cfg.temporal.smooth
        {
            let models: &'a BTreeMap<u32, ObjectModel> = self.models;
            self.tracked.push(Tracked {
                frame: TrackFrame {
                    track,
                    tau: frame.im_id as f64,
                    r: mr,
                    t: mt,
                    confidence,
                    anchor_r: r,
                    symmetry: &models[&d.obj_id].symmetry,
                },
                index: self.estimates.len() + frame.estimates.len(),
                coarse: c.clone(),
                obj_id: d.obj_id,
            });
        }
        frame.estimates.push(Estimate {
            scene_id: self.p.scene_id,
            im_id: frame.im_id,
            obj_id: d.obj_id,
            score,
            r: std::array::from_fn(|i| r[(i / 3, i % 3)]),
            t: pose.t,
            time: 0.0,
        });
    }
}

/// An estimate's score in the results file: the detection's score, lowered where the pose's
/// silhouette does not fill the mask, `det · (0.25 + 0.75 IoU)`; for bop24 also where other
/// hypotheses about as good as it are far from it (U, radians), `/ (1 + U)`. bop24's AP ranks
/// every estimate of an object by it, so a pose in doubt (an unresolved half-turn, an angle
/// about a near axis that the view cannot tell) should rank below a sure one of a weaker
/// detection; on the foreign development data the ranking's AUC for telling right poses from
/// wrong ones rose from 0.61–0.76 to 0.76–0.79 with the U factor (`docs/results.md`). bop19
/// keeps, per image and object, only the `inst_count` best-scored estimates: there the score
/// chooses which detection is the object, which U does not speak to (an estimate of the object
/// whose angle is in doubt is still a better choice than one of a false detection).
pub(crate) fn estimate_score(task: Task, det_score: f64, iou: f64, uncertainty: f64) -> f64 {
    let fill = det_score * (0.25 + 0.75 * iou.clamp(0.0, 1.0));
    match task {
        Task::Bop19 => fill,
        Task::Bop24 => fill / (1.0 + uncertainty.max(0.0)),
    }
}

#[cfg(test)]
mod tests {
    use super::estimate_score;
    use x0_bop::Task;

    #[test]
    fn for_bop24_a_pose_in_doubt_ranks_below_a_sure_one_of_a_weaker_detection() {
        let score = |det, iou, u| estimate_score(Task::Bop24, det, iou, u);
        let sure = score(0.7, 0.9, 0.0);
        let in_doubt = score(0.9, 0.9, std::f64::consts::PI);
        assert!(in_doubt < sure, "{in_doubt} {sure}");
        assert!((score(1.0, 1.0, 0.0) - 1.0).abs() < 1e-12);
        assert!((score(0.8, 0.0, 0.0) - 0.2).abs() < 1e-12);
        assert!((score(0.8, 1.0, 1.0) - 0.4).abs() < 1e-12);
    }

    #[test]
    fn for_bop19_the_detection_that_fits_its_mask_best_ranks_first_whatever_its_doubt() {
        let score = |det, iou, u| estimate_score(Task::Bop19, det, iou, u);
        // The object seen from where its angle is in doubt, and a false detection beside it.
        let object = score(0.75, 0.95, 2.9);
        let false_positive = score(0.72, 0.8, 1.5);
        assert!(object > false_positive, "{object} {false_positive}");
        assert!((score(0.8, 1.0, 1.0) - 0.8).abs() < 1e-12);
        assert!((score(0.8, 0.0, 0.0) - 0.2).abs() < 1e-12);
    }
}
