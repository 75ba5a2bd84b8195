//! The image-plane shift of a candidate pose that lays its rendered silhouette best onto the
//! crop's mask. Depth alignment moves a pose along its ray and depth ICP fits surfaces, but
//! neither pins a long box's slide along its own axis: its side faces are planes that slide
//! along themselves, only the silhouette's ends say where it is. A pose turned end over end
//! about its shape's centre keeps the offset its seed had along that axis (the milk carton of
//! the foreign data: right rotations 15–37 mm off along the axis verified worse than a wrong
//! half-turn fitted exactly).

use x0_kernels::splat::{Pose, RenderOutput};

use crate::refine::Target;

/// A render's alpha from which a pixel counts as covered.
const COVERED: f32 = 0.5;

/// The best shift found (pixels; the render moved by +dx, +dy) and its score: the silhouette
/// IoU for [`best_shift`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Shift {
    pub dx: i32,
    pub dy: i32,
    pub iou: f64,
}

/// The shift within ±`range` pixels of the covered pixels of `alpha` (`side`×`side`) that
/// maximises their IoU with `mask`: every `step` pixels first, then every pixel around the
/// best. `None` where the render covers nothing.
pub fn best_shift(alpha: &[f32], mask: &[bool], side: usize, range: i32) -> Option<Shift> {
    let covered: Vec<(i32, i32)> = (0..side * side)
        .filter(|&i| alpha[i] >= COVERED)
        .map(|i| ((i % side) as i32, (i / side) as i32))
        .collect();
    if covered.is_empty() {
        return None;
    }
    let in_mask = mask.iter().filter(|&&m| m).count();
    let iou = |dx: i32, dy: i32| {
        let (mut inside, mut hits) = (0usize, 0usize);
        for &(x, y) in &covered {
            let (u, v) = (x + dx, y + dy);
            if u >= 0 && v >= 0 && (u as usize) < side && (v as usize) < side {
                inside += 1;
                hits += mask[v as usize * side + u as usize] as usize;
            }
        }
        hits as f64 / (inside + in_mask - hits).max(1) as f64
    };
    let step = (range / 8).max(1);
    let grid = (-range..=range).step_by(step as usize).flat_map(|dy| {
        (-range..=range)
            .step_by(step as usize)
            .map(move |dx| (dx, dy))
    });
    search(
        std::iter::once((0, 0)).chain(grid),
        step,
        i32::MAX,
        |dx, dy| Some(iou(dx, dy)),
    )
}

/// The best of `score` over the shifts of `grid`, then over every shift within `step − 1`
/// pixels of that best in x and y and within `limit` of no shift: a grid every `step` pixels,
/// then every pixel around its best. The first of equal scores wins; `None` where nothing
/// scores.
pub(crate) fn search(
    grid: impl IntoIterator<Item = (i32, i32)>,
    step: i32,
    limit: i32,
    mut score: impl FnMut(i32, i32) -> Option<f64>,
) -> Option<Shift> {
    let mut best: Option<Shift> = None;
    let mut consider = |dx: i32, dy: i32, best: &mut Option<Shift>| {
        if let Some(s) = score(dx, dy)
            && best.is_none_or(|b| s > b.iou)
        {
            *best = Some(Shift { dx, dy, iou: s });
        }
    };
    for (dx, dy) in grid {
        consider(dx, dy, &mut best);
    }
    let (cx, cy) = best.map(|b| (b.dx, b.dy))?;
    for dy in cy - step + 1..cy + step {
        for dx in cx - step + 1..cx + step {
            if (dx, dy) != (cx, cy) && dx.abs() <= limit && dy.abs() <= limit {
                consider(dx, dy, &mut best);
            }
        }
    }
    best
}

/// `pose` moved so that its render `out` (at `cam`) is shifted by `shift`: the point
/// `centre` (object frame) keeps its depth and moves by the shift in the image. With depth,
/// the shifted pose is then moved along its ray so that the render's depth meets the
/// observed one under the shifted silhouette (the median difference, as
/// [`crate::refine::align_depth`] does, [`crate::refine::moved_to_depth`]).
pub fn shifted(
    out: &RenderOutput,
    t: &Target,
    pose: &Pose,
    centre: &nalgebra::Vector3<f64>,
    shift: Shift,
) -> Option<Pose> {
    let cam = &t.cam;
    let (r, tr) = crate::coarse::to_na(pose);
    let z = (r * centre + tr).z;
    if z <= 0.0 {
        return None;
    }
    let mut p = *pose;
    p.t[0] += shift.dx as f64 * z / cam.fx;
    p.t[1] += shift.dy as f64 * z / cam.fy;
    let Some(td) = t.depth.as_ref() else {
        return Some(p);
    };
    let side = cam.width as i32;
    let diff: Vec<f32> = (0..side * side)
        .filter_map(|i| {
            let (x, y) = (i % side + shift.dx, i / side + shift.dy);
            let j = (y >= 0 && x >= 0 && x < side && y < side).then(|| (y * side + x) as usize)?;
            let al = out.alpha[i as usize];
            (t.mask[j] && td.mm[j] > 0.0 && al >= COVERED)
                .then(|| td.mm[j] - out.depth[i as usize] / al)
        })
        .collect();
    Some(crate::refine::moved_to_depth(&p, diff).unwrap_or(p))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `side`×`side` square of `w` pixels at (x0, y0).
    fn square(side: usize, x0: usize, y0: usize, w: usize) -> Vec<bool> {
        (0..side * side)
            .map(|i| {
                let (x, y) = (i % side, i / side);
                x >= x0 && x < x0 + w && y >= y0 && y < y0 + w
            })
            .collect()
    }

    #[test]
    fn the_shift_lays_a_displaced_silhouette_onto_the_mask() {
        let side = 64;
        let mask = square(side, 30, 20, 16);
        let alpha: Vec<f32> = square(side, 19, 27, 16)
            .iter()
            .map(|&c| if c { 1.0 } else { 0.0 })
            .collect();
        let s = best_shift(&alpha, &mask, side, 16).unwrap();
        assert_eq!((s.dx, s.dy), (11, -7), "{s:?}");
        assert!((s.iou - 1.0).abs() < 1e-12);
        // Out of range: the best within it.
        let s = best_shift(&alpha, &mask, side, 4).unwrap();
        assert!(s.dx == 4 && s.dy == -4 && s.iou < 1.0, "{s:?}");
        // Nothing rendered: no shift.
        assert!(best_shift(&vec![0.0; side * side], &mask, side, 8).is_none());
    }
}
