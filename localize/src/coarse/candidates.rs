//! Pose candidates for one detection: PnP + RANSAC per retrieved template and over all of
//! them, each retrieved template's own rotation with a box-derived translation, and the best
//! candidates turned by the shape's self-similar turns.

use super::correspond::Correspondence;
use super::retrieve::Retrieval;
use super::{Detection, bbox_of, kpose, template_pose};
use nalgebra::{Matrix3, Vector3};
use x0_kernels::splat::{Gaussians, Pose};
use x0_onboard::bank::FeatureBank;
use x0_pnp::{RansacConfig, solve_ransac};

/// Where a candidate came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Source {
    /// PnP + RANSAC on the correspondences.
    Pnp,
    /// A template's rotation with a box-based translation.
    Template,
    /// A better candidate turned by one of the shape's self-similar turns.
    Turn,
}

impl Source {
    pub fn as_str(self) -> &'static str {
        match self {
            Source::Pnp => "pnp",
            Source::Template => "template",
            Source::Turn => "turn",
        }
    }
}

/// What PnP said of a candidate (zeros and NaN for the ones PnP did not make).
#[derive(Clone, Copy, Debug)]
pub struct PnpEvidence {
    pub inlier_ratio: f64,
    pub inliers: usize,
    pub correspondences: usize,
    pub rms_px: f64,
}

impl PnpEvidence {
    pub(super) const NONE: PnpEvidence = PnpEvidence {
        inlier_ratio: 0.0,
        inliers: 0,
        correspondences: 0,
        rms_px: f64::NAN,
    };
}

/// One pose hypothesis of the coarse stage.
#[derive(Clone, Copy, Debug)]
pub struct Candidate {
    pub pose: Pose,
    pub evidence: PnpEvidence,
    pub source: Source,
}

/// The PnP settings of one detection's candidates.
pub(super) struct PnpSetup {
    /// The inlier threshold (image pixels).
    pub threshold_px: f64,
    /// RANSAC iterations per template.
    pub per_template: usize,
    /// RANSAC iterations over all correspondences.
    pub all: usize,
    pub seed: u64,
}

/// PnP per template (seeded by the template's index), then over all correspondences.
pub(super) fn pnp_candidates(
    det: &Detection,
    per_template: &[Vec<Correspondence>],
    setup: &PnpSetup,
) -> Vec<Candidate> {
    let solve = |corr: &[Correspondence], iters: usize, s: u64| {
        if corr.len() < 6 {
            return None;
        }
        let x: Vec<Vector3<f64>> = corr.iter().map(|c| c.0).collect();
        let p2: Vec<[f64; 2]> = corr.iter().map(|c| c.1).collect();
        let rc = RansacConfig {
            threshold_px: setup.threshold_px,
            max_iterations: iters,
            min_iterations: iters.min(20),
            seed: s,
            ..Default::default()
        };
        solve_ransac(&det.k, &x, &p2, &rc)
            .filter(|r| r.num_inliers >= 6 && r.t.z > 0.0)
            .map(|r| Candidate {
                pose: kpose(&r.r, &r.t),
                evidence: PnpEvidence {
                    inlier_ratio: r.num_inliers as f64 / corr.len() as f64,
                    inliers: r.num_inliers,
                    correspondences: corr.len(),
                    rms_px: r.rms_px,
                },
                source: Source::Pnp,
            })
    };
    let mut cands = Vec::new();
    for (i, corr) in per_template.iter().enumerate() {
        cands.extend(solve(corr, setup.per_template, setup.seed ^ i as u64));
    }
    let all: Vec<Correspondence> = per_template.concat();
    cands.extend(solve(&all, setup.all, setup.seed ^ 0xa11));
    cands
}

/// Template candidates (and the fallback where PnP finds nothing): each retrieved template's
/// rotation turned by its in-plane angle; depth from the ratio of the template's silhouette box
/// to the detection's, and the model centre placed where the template's silhouette box puts it
/// relative to the detection's box.
pub(super) fn template_candidates(
    bank: &FeatureBank,
    det: &Detection,
    retrieval: &Retrieval,
    centre: &Vector3<f64>,
) -> Vec<Candidate> {
    let steps = retrieval.crops.len();
    let q_side = det.bbox[2].max(det.bbox[3]).max(1.0);
    let q_centre = [
        det.bbox[0] + det.bbox[2] / 2.0,
        det.bbox[1] + det.bbox[3] / 2.0,
    ];
    let mut cands = Vec::new();
    for vote in &retrieval.votes {
        let tpl = &bank.templates[vote.template];
        let (rt, tt) = template_pose(&tpl.pose);
        let mask: Vec<bool> = tpl.mask.iter().map(|&m| m == 1).collect();
        let Some([bx, by, bw, bh]) = bbox_of(&mask, bank.template_size) else {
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
        let th = std::f64::consts::TAU * vote.angle as f64 / steps as f64;
        let (c, s) = (th.cos(), th.sin());
        let rz = Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0);
        let r = rz * rt;
        // The crop at angle θ maps crop offsets to image offsets turned by θ.
        let (du, dv) = (ou * q_side, ov * q_side);
        let (u, v) = (q_centre[0] + c * du - s * dv, q_centre[1] + s * du + c * dv);
        let dir = Vector3::new((u - det.k[2]) / det.k[0], (v - det.k[5]) / det.k[4], 1.0);
        let t = dir * z - r * centre;
        cands.push(Candidate {
            pose: kpose(&r, &t),
            evidence: PnpEvidence::NONE,
            source: Source::Template,
        });
    }
    cands
}

/// `seed` turned by each of `turns` (object frame, about `centre`): the same evidence, source
/// [`Source::Turn`].
pub(super) fn turned(
    model_centre: &Vector3<f64>,
    seed: &Candidate,
    turns: &[Matrix3<f64>],
) -> Vec<Candidate> {
    let r = Matrix3::from_fn(|a, b| seed.pose.r[a][b]);
    let t = Vector3::new(seed.pose.t[0], seed.pose.t[1], seed.pose.t[2]);
    turns
        .iter()
        .map(|f| Candidate {
            pose: kpose(&(r * f), &(t + r * (model_centre - f * model_centre))),
            evidence: seed.evidence,
            source: Source::Turn,
        })
        .collect()
}

/// The largest distance (mm) of a Gaussian centre from `centre`, doubled.
pub(super) fn diameter(model: &Gaussians, centre: &Vector3<f64>) -> f64 {
    2.0 * model
        .means
        .iter()
        .map(|m| (Vector3::new(m[0] as f64, m[1] as f64, m[2] as f64) - centre).norm())
        .fold(0.0, f64::max)
}
