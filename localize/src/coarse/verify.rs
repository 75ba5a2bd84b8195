//! Choosing among verified candidates: the best distinct ones (seeds of the turn search and the
//! polish), and the spread U around the best, where symmetric twins and candidates that render
//! the same do not count.

use super::{CoarseConfig, CoarseObject};
use crate::refine::Target;
use crate::symmetry::render_difference;
use nalgebra::Matrix3;
use x0_kernels::engine::Engine;
use x0_kernels::splat::Pose;

/// Two poses at least this far apart in rotation (rad, 20°) are distinct candidates: seeds
/// of their own, rivals of each other; nearer ones are copies.
const DISTINCT_RAD: f64 = 0.35;

/// The indices of the `k` best-scoring poses (lowest score first) that are at least 20° of
/// rotation apart from each other; unscored (infinite) ones are skipped.
pub(super) fn distinct_best(poses: &[Pose], scored: &[(f64, f64)], k: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..poses.len()).collect();
    order.sort_by(|&a, &b| scored[a].0.total_cmp(&scored[b].0));
    let mut seeds: Vec<usize> = Vec::new();
    for i in order {
        if seeds.len() < k
            && scored[i].0.is_finite()
            && seeds
                .iter()
                .all(|&j| rot_angle(&poses[i], &poses[j]) > DISTINCT_RAD)
        {
            seeds.push(i);
        }
    }
    seeds
}

pub(super) fn rot_angle(a: &Pose, b: &Pose) -> f64 {
    let mut tr = 0.0;
    for i in 0..3 {
        for j in 0..3 {
            tr += a.r[i][j] * b.r[i][j];
        }
    }
    ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos()
}

/// What the candidates that verify about as well as the best say about it.
#[derive(Clone, Copy, Debug)]
pub(super) struct Spread {
    /// U: the largest rotation (rad) from the best to such a candidate.
    pub rad: f64,
    /// The best's colour NCC against the target.
    pub ncc: f64,
    /// The best-verifying such candidate at least 20° from the best: the rival that the
    /// refinement is also run on.
    pub rival: Option<usize>,
}

/// The spread of the candidates around `best`: the largest rotation (rad) to a candidate whose
/// verification score is within `spread_margin` of the best's, a candidate that renders the
/// same as the best (a symmetry of the object: no metric or refinement tells the two apart)
/// excepted; with the best's colour NCC against the target and the rival. A candidate turned
/// from the best about one of the model's near axes
/// ([`crate::symmetry::Symmetry::near_axes`]) counts however it renders: it verifies as well
/// only where this view cannot tell the angle.
pub(super) fn spread_around(
    engine: &Engine,
    object: &CoarseObject,
    target: &Target,
    poses: &[Pose],
    scored: &[(f64, f64)],
    best: usize,
    cfg: &CoarseConfig,
) -> Spread {
    let (model, symmetry) = (object.model, object.symmetry);
    let close = scored[best].0 + cfg.spread_margin * scored[best].0.abs();
    let rot = |p: &Pose| Matrix3::from_fn(|a, b| p.r[a][b]);
    let twin = |i: usize| symmetry.is_twin(&rot(&poses[best]), &rot(&poses[i]), 0.35);
    let sure_twin = |i: usize| symmetry.is_sure_twin(&rot(&poses[best]), &rot(&poses[i]), 0.35);
    let near: Vec<(usize, f64)> = (0..poses.len())
        .filter(|&i| i != best && scored[i].0 <= close)
        .map(|i| (i, rot_angle(&poses[i], &poses[best])))
        .collect();
    // The distinct ones that are not declared twins are rendered, with the best, as one batch.
    let compared: Vec<usize> = near
        .iter()
        .filter(|&&(i, angle)| angle >= DISTINCT_RAD && !twin(i))
        .map(|&(i, _)| i)
        .collect();
    let views: Vec<Pose> = std::iter::once(best)
        .chain(compared.iter().copied())
        .map(|i| poses[i])
        .collect();
    let renders = engine
        .render_views(model, &target.cam, &views, [0.0; 3])
        .ok();
    let ncc = renders
        .as_ref()
        .map_or(-1.0, |r| crate::refine::colour_ncc(&r[0], target));
    // Whether candidate `i` renders differently from the best (a failed render counts).
    let differs = |i: usize| match (&renders, compared.iter().position(|&c| c == i)) {
        (Some(r), Some(k)) => render_difference(&r[0], &r[k + 1]) > cfg.twin_difference,
        _ => true,
    };
    let counted: Vec<(usize, f64)> = near
        .into_iter()
        // A twin only by a turn about a near axis counts however it renders.
        .filter(|&(i, angle)| angle < DISTINCT_RAD || (!sure_twin(i) && (twin(i) || differs(i))))
        .collect();
    let rival = counted
        .iter()
        .filter(|&&(_, angle)| angle >= DISTINCT_RAD)
        .min_by(|a, b| scored[a.0].0.total_cmp(&scored[b.0].0))
        .map(|&(i, _)| i);
    Spread {
        rad: counted.iter().map(|&(_, angle)| angle).fold(0.0, f64::max),
        ncc,
        rival,
    }
}
