//! The scene's closing pass on video: each tracked frame's pose fitted again from its track's
//! past and future measurements ([`crate::temporal::smooth`]), kept where it explains the
//! frame's crop about as well (2% worse at most, 10% where the window's majority overruled the
//! frame's rotation). Its time is added to each image's time.

use super::run::Tracked;
use super::{EvalConfig, ObjectModel};
use std::collections::BTreeMap;
use std::time::Instant;
use x0_bop::results::Estimate;
use x0_kernels::engine::Engine;
use x0_kernels::splat::Pose;
use x0_protocol::artifacts::SceneStats;

/// Apply the closing pass to `estimates`; counts what it kept in `stats`.
pub(super) fn close(
    engine: &Engine,
    cfg: &EvalConfig,
    models: &BTreeMap<u32, ObjectModel>,
    tracked: &[Tracked],
    estimates: &mut [Estimate],
    stats: &mut SceneStats,
) {
    let frames: Vec<_> = tracked.iter().map(|f| f.frame.clone()).collect();
    let smoothed = crate::temporal::smooth(&frames, &cfg.temporal);
    let mut extra_s: BTreeMap<u32, f64> = BTreeMap::new();
    let (mut kept, mut total) = (0usize, 0usize);
    let (mut overruled, mut overrules) = (0usize, 0usize);
    for (tf, sm) in tracked.iter().zip(smoothed) {
        let (r, t) = (sm.r, sm.t);
        let t0 = Instant::now();
        let g = &models[&tf.obj_id].model;
        let e = &mut estimates[tf.index];
        let current = Pose {
            r: std::array::from_fn(|i| std::array::from_fn(|j| e.r[i * 3 + j])),
            t: e.t,
        };
        let candidate = Pose {
            r: std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)])),
            t: [t[0], t[1], t[2]],
        };
        let target = tf.coarse.target();
        let w = cfg.coarse.score_weights();
        let l_cur = crate::refine::render_score(engine, g, &target, &current, &w).0;
        let l_new = crate::refine::render_score(engine, g, &target, &candidate, &w).0;
        total += 1;
        overrules += usize::from(sm.overruled);
        let margin = if sm.overruled {
            cfg.temporal.smooth_overrule_margin
        } else {
            cfg.temporal.smooth_margin
        };
        tracing::debug!(
            im_id = tf.frame.tau,
            obj_id = tf.obj_id,
            overruled = sm.overruled,
            l_cur,
            l_new,
            "closing pass"
        );
        if l_new.is_finite() && l_new <= l_cur + margin * l_cur.abs() {
            overruled += usize::from(sm.overruled);
            let (r, _) = x0_core::geom::nearest_rotation(&r);
            e.r = std::array::from_fn(|i| r[(i / 3, i % 3)]);
            e.t = candidate.t;
            kept += 1;
        }
        *extra_s.entry(tf.frame.tau as u32).or_default() += t0.elapsed().as_secs_f64();
    }
    for e in estimates.iter_mut() {
        e.time += extra_s.get(&e.im_id).copied().unwrap_or(0.0);
    }
    stats.smoothed = Some((kept, total));
    stats.overruled = Some((overruled, overrules));
}
