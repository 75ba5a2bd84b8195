//! 2D–3D correspondences between the crop and each retrieved template: mutual nearest
//! neighbours of the patch descriptors with a ratio test, each template patch carrying the
//! object-frame point under it.

use super::CoarseConfig;
use super::retrieve::Retrieval;
use nalgebra::Vector3;
use x0_onboard::bank::FeatureBank;

/// An object point (mm) and the image pixel it is seen at.
pub(super) type Correspondence = (Vector3<f64>, [f64; 2]);

/// The correspondences of each voted template (in vote order; templates or crops with fewer
/// than 4 patches are skipped).
pub(super) fn correspondences(
    bank: &FeatureBank,
    retrieval: &Retrieval,
    cfg: &CoarseConfig,
) -> Vec<Vec<Correspondence>> {
    let mut by_t: Vec<Vec<usize>> = vec![Vec::new(); bank.templates.len()];
    for (i, &t) in bank.template_of.iter().enumerate() {
        by_t[t as usize].push(i);
    }
    let mut per_template = Vec::new();
    for vote in &retrieval.votes {
        let crop = &retrieval.crops[vote.angle];
        let pats = &by_t[vote.template];
        if pats.len() < 4 || crop.q_px.len() < 4 {
            continue;
        }
        per_template.push(match_template(bank, &crop.queries, &crop.q_px, pats, cfg));
    }
    per_template
}

/// Mutual nearest neighbours between the queries and the template's patches `pats`, kept where
/// the best match is clearly better than the second (`cfg.ratio` on descriptor distances).
fn match_template(
    bank: &FeatureBank,
    queries: &[f32],
    q_px: &[[f64; 2]],
    pats: &[usize],
    cfg: &CoarseConfig,
) -> Vec<Correspondence> {
    let dim = bank.dim;
    let nq = q_px.len();
    let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>() as f64;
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
    corr
}
