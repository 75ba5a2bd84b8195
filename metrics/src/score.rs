//! Matching estimates to GT and turning matches into scores, as `pose_matching.match_poses`
//! and `score.calc_localization_scores` / `calc_pose_detection_scores` do.

/// One estimate's errors against the GTs of its object in its image.
#[derive(Clone, Debug)]
pub struct EstErrors {
    pub scene_id: u32,
    pub im_id: u32,
    pub obj_id: u32,
    /// Index within its (scene, image, object) group, in load order.
    pub est_id: usize,
    pub score: f64,
    /// (gt_id, error) in GT order; the error already normalised for thresholding.
    pub errors: Vec<(usize, f64)>,
}

/// Greedy matching of one (image, object) group: estimates by decreasing score (stable), each
/// takes the valid, unmatched GT with the smallest error strictly below the threshold (ties: the
/// earlier gt_id). Returns (est index in `errs`, gt_id) pairs.
pub fn match_poses(errs: &[&EstErrors], threshold: f64, gt_valid: &[bool]) -> Vec<(usize, usize)> {
    let mut order: Vec<usize> = (0..errs.len()).collect();
    order.sort_by(|&a, &b| errs[b].score.total_cmp(&errs[a].score));
    let mut matched_gt: Vec<usize> = Vec::new();
    let mut out = Vec::new();
    for i in order {
        let mut best_gt = None;
        let mut best = threshold;
        for &(gt_id, e) in &errs[i].errors {
            let valid = gt_valid.is_empty() || gt_valid[gt_id];
            if valid && !matched_gt.contains(&gt_id) && e < best {
                best_gt = Some(gt_id);
                best = e;
            }
        }
        if let Some(g) = best_gt {
            matched_gt.push(g);
            out.push((i, g));
        }
    }
    out
}

/// The 101-point interpolated AP of `score.calc_ap` over cumulative recall and precision.
pub fn calc_ap(rec: &[f64], pre: &[f64]) -> f64 {
    let mut pairs: Vec<(f64, f64)> = rec.iter().copied().zip(pre.iter().copied()).collect();
    // Recall is cumulative, so already sorted; keep the sentinels as the toolkit adds them.
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut mrec = vec![0.0];
    let mut mpre = vec![0.0];
    for (r, p) in pairs {
        mrec.push(r);
        mpre.push(p);
    }
    mrec.push(1.0);
    mpre.push(0.0);
    let mut sum = 0.0;
    for k in 0..=100 {
        let rt = if k == 100 { 1.0 } else { k as f64 * 0.01 };
        let p = mrec
            .iter()
            .zip(&mpre)
            .filter(|(r, _)| **r >= rt)
            .map(|(_, p)| *p)
            .fold(f64::NEG_INFINITY, f64::max);
        sum += if p.is_finite() { p } else { 0.0 };
    }
    sum / 101.0
}

/// AP from a score-sorted TP/FP sequence and the number of GTs.
pub fn ap_from_tp(tp: &[bool], n_gt: usize) -> f64 {
    let mut rec = Vec::with_capacity(tp.len());
    let mut pre = Vec::with_capacity(tp.len());
    let (mut ctp, mut cfp) = (0usize, 0usize);
    for &t in tp {
        if t {
            ctp += 1;
        } else {
            cfp += 1;
        }
        rec.push(ctp as f64 / n_gt as f64);
        let p = ctp as f64 / (ctp + cfp) as f64;
        pre.push(if p.is_finite() { p } else { 0.0 });
    }
    calc_ap(&rec, &pre)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ap_hand_checkable_vectors() {
        // Worked by hand: the toolkit's interpolated precision at 101 recall points.
        let a = ap_from_tp(&[false, true, true, false, true, false], 6);
        assert!((a - 0.3254125412541257).abs() < 1e-15, "{a}");
        let b = ap_from_tp(&[true, false, true], 2);
        assert!((b - 0.8349834983498359).abs() < 1e-15, "{b}");
        assert_eq!(ap_from_tp(&[], 3), 0.0);
        assert!((ap_from_tp(&[true, true], 2) - 1.0).abs() < 1e-15);
    }

    fn e(est_id: usize, score: f64, errors: &[(usize, f64)]) -> EstErrors {
        EstErrors {
            scene_id: 1,
            im_id: 0,
            obj_id: 1,
            est_id,
            score,
            errors: errors.to_vec(),
        }
    }

    #[test]
    fn greedy_matching_by_score_with_strict_threshold() {
        let a = e(0, 0.5, &[(0, 0.1), (1, 0.05)]);
        let b = e(1, 0.9, &[(0, 0.2), (1, 0.02)]);
        let c = e(2, 0.7, &[(0, 0.3), (1, 0.01)]);
        let errs = [&a, &b, &c];
        // b (highest score) takes gt 1; c then only has gt 0 at 0.3 (not < 0.25); a takes gt 0.
        let m = match_poses(&errs, 0.25, &[]);
        assert_eq!(m, vec![(1, 1), (0, 0)]);
        // Error equal to the threshold does not match.
        let d = e(0, 1.0, &[(0, 0.25)]);
        assert!(match_poses(&[&d], 0.25, &[]).is_empty());
        // Invalid GTs are never matched; ties go to the earlier gt_id.
        let f = e(0, 1.0, &[(0, 0.1), (1, 0.1)]);
        assert_eq!(match_poses(&[&f], 0.25, &[true, true]), vec![(0, 0)]);
        assert_eq!(match_poses(&[&f], 0.25, &[false, true]), vec![(0, 1)]);
    }
}
