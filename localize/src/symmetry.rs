//! An object's symmetries, found by rendering, never read from `models_info.json`: the shape's
//! self-similar turns about its box frame ([`shape_turns`]: half- and quarter-turns about its
//! axes, the turns about its diagonals that keep the outline; and about an axis across which
//! the model is round, its 3-, 5- and 6-fold turns), and of those
//! the ones that render the model the same ([`Symmetry`]). The turn search, the spread U and
//! the temporal block treat a pose and its symmetric twin as the same pose.

use crate::coarse::{CoarseConfig, kpose, template_pose};
use nalgebra::{Matrix3, Vector3};
use x0_kernels::engine::{Engine, Model};
use x0_kernels::splat::{Camera, Gaussians};
use x0_onboard::bank::FeatureBank;

/// The covariance of the model's Gaussian centres about `centre`.
fn covariance(model: &Gaussians, centre: &Vector3<f64>) -> Matrix3<f64> {
    let n = model.len().max(1) as f64;
    let mut cov = Matrix3::zeros();
    for m in &model.means {
        let d = Vector3::new(m[0] as f64, m[1] as f64, m[2] as f64) - centre;
        cov += d * d.transpose() / n;
    }
    cov
}

/// The turns a model is tried by, in the object frame about `centre`.
struct TrialTurns {
    /// The point the turns are about: `centre`, or, where the frame's three half-turns all
    /// keep the shape's outline, the point they turn it about ([`crate::shape::CubeTurns`]).
    centre: Vector3<f64>,
    /// The half-turn and the two quarter-turns about each axis of the shape's box frame
    /// ([`crate::shape::box_frame`], searched from the principal axes of its centres), each
    /// with the index of its axis.
    frame: Vec<(usize, Matrix3<f64>)>,
    /// The other turns of the cube group about that frame (about its diagonals) that keep the
    /// shape's outline ([`crate::shape::CubeTurn`]): a near-cube's, a square prism's.
    diagonal: Vec<Matrix3<f64>>,
    /// About each frame axis across which the shape is round, the 3-, 5- and 6-fold turns.
    nfold: Vec<(usize, Matrix3<f64>)>,
}

/// The axis index [`symmetry_turns`] gives a turn about none of the frame's axes.
pub const NO_AXIS: usize = 3;

fn trial_turns(model: &Gaussians, centre: &Vector3<f64>) -> TrialTurns {
    use std::f64::consts::{FRAC_PI_2, PI};
    let cov = covariance(model, centre);
    let eig = nalgebra::SymmetricEigen::new(cov);
    let cloud = crate::shape::Cloud::of(model, centre);
    let axes = cloud.as_ref().map_or(eig.eigenvectors, |c| {
        crate::shape::box_frame(c, &eig.eigenvectors)
    });
    let axis = |i: usize| nalgebra::Unit::new_normalize(axes.column(i).into_owned());
    let turn =
        |i: usize, angle: f64| *nalgebra::Rotation3::from_axis_angle(&axis(i), angle).matrix();
    let frame = (0..3)
        .flat_map(|i| [PI, FRAC_PI_2, -FRAC_PI_2].map(|a| (i, turn(i, a))))
        .collect();
    let cube = cloud.map(|c| crate::shape::fit_cube_turns(&c, &axes));
    let diagonal = cube.as_ref().map_or_else(Vec::new, |c| {
        let about_diagonal = c.turns.iter().filter(|t| t.axis.is_none());
        about_diagonal
            .filter(|t| t.self_similar)
            .map(|t| t.r)
            .collect()
    });
    let offset = cube.and_then(|c| c.centre_offset).unwrap_or_default();
    let var = Vector3::from_fn(|i, _| (axes.column(i).transpose() * cov * axes.column(i))[0]);
    tracing::debug!(frame = ?axes.transpose(), ?offset, diagonal = diagonal.len(), "box frame");
    TrialTurns {
        centre: centre + offset,
        frame,
        diagonal,
        nfold: nfold_turns(&var, &turn),
    }
}

/// The turns (object frame, about `centre`) that map a box-like shape of the model's
/// Gaussian centres onto itself or close to it: the half-turns and the two quarter-turns about
/// each axis of its box frame (9 rotations), and the turns about the frame's diagonals that
/// keep its outline. A silhouette and depth can hardly tell these apart; colour can, once the
/// pose is close.
pub fn shape_turns(model: &Gaussians, centre: &Vector3<f64>) -> Vec<Matrix3<f64>> {
    trial_turns(model, centre).shape()
}

impl TrialTurns {
    /// The shape's turns: the frame's and the diagonals'.
    fn shape(&self) -> Vec<Matrix3<f64>> {
        let frame = self.frame.iter().map(|(_, f)| *f);
        frame.chain(self.diagonal.iter().copied()).collect()
    }

    /// Every turn with its frame axis ([`symmetry_turns`]).
    fn indexed(&self) -> Vec<(usize, Matrix3<f64>)> {
        let diagonal = self.diagonal.iter().map(|f| (NO_AXIS, *f));
        let all = self.frame.iter().copied().chain(diagonal);
        all.chain(self.nfold.iter().copied()).collect()
    }
}

/// How close the two variances across a frame axis must be (relative) for the shape to
/// count as round about it.
const ROUND_REL: f64 = 0.2;

/// About each axis across which the shape is round (its two other variances `var` within
/// [`ROUND_REL`]), the turns of 3-, 5- and 6-fold symmetry (`turn(axis, angle)`). An n-fold
/// symmetry with n ≥ 3 makes the covariance across its axis isotropic, so no other axis can
/// have one: a regular n-gon prism's twins, which half- and quarter-turns miss for n = 3, 5, 6.
fn nfold_turns(
    var: &Vector3<f64>,
    turn: &dyn Fn(usize, f64) -> Matrix3<f64>,
) -> Vec<(usize, Matrix3<f64>)> {
    use std::f64::consts::{FRAC_PI_2, PI, TAU};
    let mut turns = Vec::new();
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

/// The turns tried as symmetries, each with the index of its frame axis: the 9 frame turns of
/// [`shape_turns`] first (three per axis), then its turns about the diagonals (index
/// [`NO_AXIS`]), then the n-fold turns about the axes across which the shape is round.
pub fn symmetry_turns(model: &Gaussians, centre: &Vector3<f64>) -> Vec<(usize, Matrix3<f64>)> {
    trial_turns(model, centre).indexed()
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
    /// Of `axes`, those whose turns lose the print's structure from some template view (a
    /// disc printed on one face: from its bare side every turn looks the same, from the
    /// printed face none does). The turn search and the sweep treat them as `axes`; the spread
    /// U counts a candidate turned about one ([`Self::is_sure_twin`]), since from a view that
    /// cannot tell the turns apart the angle about it is in doubt, and BOP's metrics, which
    /// declare no symmetry for such an object, count it.
    pub near_axes: Vec<Vector3<f64>>,
    /// The model centre the turns are about (object frame, mm).
    pub centre: Vector3<f64>,
    /// The shape's self-similar turns ([`shape_turns`]), symmetries or not: what the coarse
    /// stage turns a candidate by (those that are no symmetry). Found once per model: the
    /// box frame's search costs a tenth of a second.
    pub shape_turns: Vec<Matrix3<f64>>,
}

impl Symmetry {
    /// The model's symmetries, tried on its shape's turns ([`symmetry_turns`]) from up to 8 of
    /// the bank's template views ([`Self::from_comparisons`]).
    pub fn of_model(
        engine: &Engine,
        model: &Model,
        bank: &FeatureBank,
        cfg: &CoarseConfig,
    ) -> Symmetry {
        let trial = trial_turns(model, &crate::refine::model_centre(model));
        let (turns, centre) = (trial.indexed(), trial.centre);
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
        let comparisons = turn_comparisons(engine, model, &centre, &cam, &views, &fs);
        tracing::debug!(?comparisons, "turn comparisons");
        Symmetry {
            shape_turns: trial.shape(),
            ..Symmetry::from_comparisons(&turns, &comparisons, cfg, centre)
        }
    }

    /// The symmetries among `turns` (each with its axis index) from their renders'
    /// comparisons: a turn whose texture does not correlate with itself unturned, or whose
    /// outline changes from some view, is no symmetry, however small its mean colour
    /// difference ([`Self::from_differences`]). Of the axes of revolution, those one of whose
    /// turns loses the print's structure from some view are near axes.
    pub fn from_comparisons(
        turns: &[(usize, Matrix3<f64>)],
        comparisons: &[TurnComparison],
        cfg: &CoarseConfig,
        centre: Vector3<f64>,
    ) -> Symmetry {
        let diffs: Vec<f64> = comparisons
            .iter()
            .map(|c| match c.structure {
                Some(s) if s < cfg.symmetry_structure => c.colour.max(1.0),
                _ if c.outline > cfg.symmetry_outline => c.colour.max(1.0),
                _ => c.colour,
            })
            .collect();
        let found = Symmetry::from_differences(turns, &diffs, cfg.symmetry_difference, centre);
        let loses_print = |ax: &Vector3<f64>| {
            turns.iter().zip(comparisons).any(|((_, f), c)| {
                fixes(f, ax) && c.structure_min.is_some_and(|m| m < cfg.symmetry_structure)
            })
        };
        Symmetry {
            near_axes: found
                .axes
                .iter()
                .filter(|ax| loses_print(ax))
                .copied()
                .collect(),
            ..found
        }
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
            near_axes: Vec::new(),
            centre,
            shape_turns: Vec::new(),
        }
    }

    /// Whether rotation `b` is rotation `a` followed by one of the symmetries (within `tol`
    /// rad): the two poses render the same.
    pub fn is_twin(&self, a: &Matrix3<f64>, b: &Matrix3<f64>, tol: f64) -> bool {
        self.twin_by(&(a.transpose() * b), tol, true)
    }

    /// [`Self::is_twin`] by a symmetry that every template view keeps: the turns about
    /// [`Self::near_axes`] left out.
    pub fn is_sure_twin(&self, a: &Matrix3<f64>, b: &Matrix3<f64>, tol: f64) -> bool {
        self.twin_by(&(a.transpose() * b), tol, false)
    }

    /// Whether the object-frame turn `rel` is one of the symmetries (within `tol` rad), those
    /// about the near axes only `with_near`.
    fn twin_by(&self, rel: &Matrix3<f64>, tol: f64, with_near: bool) -> bool {
        let near = |ax: &Vector3<f64>| self.near_axes.iter().any(|n| n.cross(ax).norm() < 1e-6);
        let counted = |ax: &Vector3<f64>| with_near || !near(ax);
        let turn_counted =
            |f: &Matrix3<f64>| with_near || !self.near_axes.iter().any(|n| fixes(f, n));
        self.turns
            .iter()
            .filter(|f| turn_counted(f))
            .any(|f| x0_core::geom::rotation_angle_between(rel, f) < tol)
            || self
                .axes
                .iter()
                .filter(|ax| counted(ax))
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

/// Whether the turn `f` keeps the direction `axis` (a turn about it, or the identity).
fn fixes(f: &Matrix3<f64>, axis: &Vector3<f64>) -> bool {
    (f * axis - axis).norm() < 1e-6 * axis.norm().max(1.0)
}

/// How far each of `turns` (object frame, about `centre`) is from being a symmetry of
/// the model itself: the mean [`render_difference`] between the model seen from `views` and
/// seen turned, from the same views ([`Symmetry::of_model`] takes up to 8 of the bank's
/// template views). A symmetry's turn renders the same (differences of the fit's own
/// asymmetry, a few hundredths); any other turn shows the texture or the outline moved.
pub fn turn_differences(
    engine: &Engine,
    model: &Model,
    centre: &Vector3<f64>,
    cam: &Camera,
    views: &[(Matrix3<f64>, Vector3<f64>)],
    turns: &[Matrix3<f64>],
) -> Vec<f64> {
    turn_comparisons(engine, model, centre, cam, views, turns)
        .into_iter()
        .map(|c| c.colour)
        .collect()
}

/// A model seen from the same views with and without a turn.
#[derive(Clone, Copy, Debug)]
pub struct TurnComparison {
    /// The mean [`render_difference`] (colour and outline).
    pub colour: f64,
    /// The mean local structure of the two renders' grey levels
    /// ([`crate::compare::renders_structure`]) over the views that have texture; `None` where
    /// none has (an untextured model).
    pub structure: Option<f64>,
    /// The lowest local structure of one view with texture: a print that the turn keeps from
    /// most views (a printed disc's bare side) but not from all (its printed face).
    pub structure_min: Option<f64>,
    /// The most pixels by which the outline moved in one view ([`outline_moved`]).
    pub outline: usize,
}

/// [`turn_differences`] with the texture's structure: a small print, or wood grain, turned
/// changes the mean colour little but does not correlate with itself unturned.
pub fn turn_comparisons(
    engine: &Engine,
    model: &Model,
    centre: &Vector3<f64>,
    cam: &Camera,
    views: &[(Matrix3<f64>, Vector3<f64>)],
    turns: &[Matrix3<f64>],
) -> Vec<TurnComparison> {
    let renders: Vec<_> = views
        .iter()
        .map(|(r, t)| engine.render(model, cam, &kpose(r, t), [0.0; 3]).ok())
        .collect();
    let side = cam.width as usize;
    turns
        .iter()
        .map(|f| {
            let (mut sum, mut k) = (0.0, 0usize);
            let (mut s_sum, mut s_k) = (0.0, 0usize);
            let mut s_min: Option<f64> = None;
            let mut outline = 0usize;
            for ((r, t), base) in views.iter().zip(&renders) {
                let turned = kpose(&(r * f), &(t + r * (centre - f * centre)));
                if let (Some(a), Ok(b)) = (base, engine.render(model, cam, &turned, [0.0; 3])) {
                    sum += render_difference(a, &b);
                    outline = outline.max(outline_moved(a, &b, side));
                    k += 1;
                    if let Some(st) =
                        crate::compare::renders_structure(a, &b, side, STRUCTURE_RADIUS)
                    {
                        s_sum += st;
                        s_k += 1;
                        s_min = Some(s_min.map_or(st, |m| m.min(st)));
                    }
                }
            }
            TurnComparison {
                colour: if k == 0 { 1.0 } else { sum / k as f64 },
                structure: (s_k > 0).then(|| s_sum / s_k as f64),
                structure_min: s_min,
                outline,
            }
        })
        .collect()
}

/// Half-width (template pixels) of the symmetry test's structure windows.
const STRUCTURE_RADIUS: usize = 4;

/// How far two renders' outlines are apart: the pixels covered by one render and not the
/// other (alpha > 0.5) whose whole (2·[`OUTLINE_RADIUS`] + 1)² window is such a pixel too. A
/// fitted model's fuzzy edge moves an outline by a pixel or two, which leaves none; a corner or
/// a gable moved by a few pixels leaves a patch of them.
fn outline_moved(
    a: &x0_kernels::splat::RenderOutput,
    b: &x0_kernels::splat::RenderOutput,
    side: usize,
) -> usize {
    let xor: Vec<bool> = a
        .alpha
        .iter()
        .zip(&b.alpha)
        .map(|(&x, &y)| (x > 0.5) != (y > 0.5))
        .collect();
    let r = OUTLINE_RADIUS;
    let mut moved = 0;
    for y in r..side.saturating_sub(r) {
        for x in r..side.saturating_sub(r) {
            let full = (y - r..=y + r).all(|v| (x - r..=x + r).all(|u| xor[v * side + u]));
            moved += full as usize;
        }
    }
    moved
}

/// Half-width (template pixels) of [`outline_moved`]'s window.
const OUTLINE_RADIUS: usize = 2;

/// Mean absolute colour difference (premultiplied, per channel) of two renders over the
/// pixels either covers (alpha > 0.5); 1 where neither covers any.
pub(crate) fn render_difference(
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
