//! The frame of a model's shape: three orthogonal axes whose half-turns map the model's
//! Gaussian centres closest onto themselves, and the turns of the cube's rotation group about
//! that frame that nearly do. The principal axes of the centres are that frame for a shape
//! whose three extents differ, but where two variances are nearly equal (a square carton, a
//! near-cube loaf) the two axes across them are arbitrary in their plane: half-turns about
//! them miss the shape's own turns by tens of degrees, and a pose turned by one is no candidate
//! worth verifying. The frame here is searched from the principal axes by how well the turned
//! centres land on the unturned ones (the misfit: their mean distance to the nearest centre).

use nalgebra::{Matrix3, Rotation3, Unit, Vector3};
use x0_kernels::splat::Gaussians;

/// Centres used as probes of a turn's misfit (every k-th of the model's).
const PROBES: usize = 400;
/// Cells of the nearest-neighbour grid across the model's largest extent.
const CELLS: f64 = 24.0;
/// A turn of the cube group counts as self-similar when its misfit is at most this many
/// times the smallest misfit of any of its turns (or half the centres' spacing, where one lays
/// them exactly on themselves). A shape's own turns miss by the fit's noise (the
/// spacing of the centres, a little asymmetry); a turn that moves the outline misses by
/// several times that (on the foreign set's onboardings, 6–10× for a box's quarter-turns).
const SELF_SIMILAR: f64 = 3.0;
/// The reach (cells) of the misfits that decide which turns are self-similar: wide enough
/// that a turn that moves the outline is not capped below [`SELF_SIMILAR`] times the least.
const CLASSIFY_REACH: i64 = 3;

/// The model's Gaussian centres about its centre, bucketed on a grid for nearest-neighbour
/// queries within a few cells.
pub struct Cloud {
    points: Vec<Vector3<f64>>,
    /// Every k-th point: what a turn moves.
    probes: Vec<Vector3<f64>>,
    /// The grid's lower corner, cell size (mm) and cells per axis.
    origin: Vector3<f64>,
    cell: f64,
    dims: [usize; 3],
    /// Per cell (x fastest), the range of `order` holding its points.
    starts: Vec<usize>,
    order: Vec<usize>,
    /// The probes' mean distance to their nearest other centre (mm).
    spacing: f64,
}

impl Cloud {
    /// The centres of `model` about `centre`; `None` for fewer than 16 Gaussians.
    pub fn of(model: &Gaussians, centre: &Vector3<f64>) -> Option<Cloud> {
        let points: Vec<Vector3<f64>> = model
            .means
            .iter()
            .map(|m| Vector3::new(m[0] as f64, m[1] as f64, m[2] as f64) - centre)
            .collect();
        if points.len() < 16 {
            return None;
        }
        let (mut lo, mut hi) = (points[0], points[0]);
        for p in &points {
            lo = lo.inf(p);
            hi = hi.sup(p);
        }
        let cell = ((hi - lo).max() / CELLS).max(1e-6);
        // One spare cell on every side: a turned probe lands outside the box by a little.
        let origin = lo - Vector3::repeat(cell);
        let dims = std::array::from_fn(|k| ((hi[k] - lo[k]) / cell) as usize + 3);
        let mut cloud = Cloud {
            probes: points
                .iter()
                .step_by(points.len().div_ceil(PROBES))
                .copied()
                .collect(),
            points,
            origin,
            cell,
            dims,
            starts: Vec::new(),
            order: Vec::new(),
            spacing: 0.0,
        };
        cloud.bucket();
        cloud.spacing = cloud
            .probes
            .iter()
            .map(|p| cloud.nearest_other(p))
            .sum::<f64>()
            / cloud.probes.len() as f64;
        Some(cloud)
    }

    /// The distance from the centre at `p` to the nearest other one, capped at a cell.
    fn nearest_other(&self, p: &Vector3<f64>) -> f64 {
        self.closest(p, 1, |d| d > 0.0)
            .map_or(self.cell, |(d, _)| d.sqrt().min(self.cell))
    }

    /// The cells up to `reach` cells around cell `c`.
    fn neighbours(&self, c: [usize; 3], reach: i64) -> impl Iterator<Item = usize> + '_ {
        let span = -reach..=reach;
        span.clone()
            .flat_map(move |dz| {
                span.clone()
                    .flat_map(move |dy| (-reach..=reach).map(move |dx| [dx, dy, dz]))
            })
            .filter_map(move |d| {
                let n: [i64; 3] = std::array::from_fn(|k| c[k] as i64 + d[k]);
                let inside = (0..3).all(|k| n[k] >= 0 && n[k] < self.dims[k] as i64);
                inside.then(|| self.index(n.map(|v| v as usize)))
            })
    }

    fn cell_of(&self, p: &Vector3<f64>) -> Option<[usize; 3]> {
        let mut c = [0usize; 3];
        for k in 0..3 {
            let f = ((p[k] - self.origin[k]) / self.cell).floor();
            if f < 0.0 || f >= self.dims[k] as f64 {
                return None;
            }
            c[k] = f as usize;
        }
        Some(c)
    }

    fn index(&self, c: [usize; 3]) -> usize {
        (c[2] * self.dims[1] + c[1]) * self.dims[0] + c[0]
    }

    /// Counting sort of the points by cell.
    fn bucket(&mut self) {
        let n_cells = self.dims.iter().product::<usize>();
        let cells: Vec<usize> = self
            .points
            .iter()
            .map(|p| self.cell_of(p).map_or(0, |c| self.index(c)))
            .collect();
        let mut starts = vec![0usize; n_cells + 1];
        for &c in &cells {
            starts[c + 1] += 1;
        }
        for i in 0..n_cells {
            starts[i + 1] += starts[i];
        }
        let mut fill = starts.clone();
        let mut order = vec![0usize; cells.len()];
        for (i, &c) in cells.iter().enumerate() {
            order[fill[c]] = i;
            fill[c] += 1;
        }
        self.starts = starts;
        self.order = order;
    }

    /// The nearest point to `q` among the cells up to `reach` cells around it (exact within
    /// `reach` cells).
    fn nearest(&self, q: &Vector3<f64>, reach: i64) -> Option<Vector3<f64>> {
        self.closest(q, reach, |_| true).map(|(_, p)| p)
    }

    /// The point nearest to `q` within `reach` cells among those whose squared distance
    /// `keep` accepts, with that squared distance.
    fn closest(
        &self,
        q: &Vector3<f64>,
        reach: i64,
        keep: impl Fn(f64) -> bool,
    ) -> Option<(f64, Vector3<f64>)> {
        let c = self.cell_of(q)?;
        let mut best: Option<(f64, Vector3<f64>)> = None;
        for i in self.neighbours(c, reach) {
            for &j in &self.order[self.starts[i]..self.starts[i + 1]] {
                let d = (self.points[j] - q).norm_squared();
                if keep(d) && best.is_none_or(|(b, _)| d < b) {
                    best = Some((d, self.points[j]));
                }
            }
        }
        best
    }

    /// The middle of the probes' extent (2nd to 98th percentile) along each axis of `frame`
    /// (orthonormal columns), from the cloud's centre: where a box's turns are about, found
    /// however unevenly its faces are sampled.
    fn box_offset(&self, frame: &Matrix3<f64>) -> Vector3<f64> {
        (0..3)
            .map(|k| {
                let a = frame.column(k).into_owned();
                let mut d: Vec<f64> = self.probes.iter().map(|p| p.dot(&a)).collect();
                d.sort_by(f64::total_cmp);
                let q = |f: f64| d[((d.len() - 1) as f64 * f).round() as usize];
                a * (q(0.02) + q(0.98)) / 2.0
            })
            .sum()
    }

    /// How far `turn` (about the centre) is from mapping the centres onto themselves: the
    /// probes' mean distance to the nearest centre, each capped at `reach` cells, after the
    /// shift that best lays the turned probes on the cloud (a shape's own turn need not be
    /// about the mean of its centres), with that shift. The probes are laid on the cloud by
    /// three passes of the mean pull to their nearest centres from `shift`, which reach about
    /// `reach` cells, so the start must be within that.
    fn fit(&self, turn: &Matrix3<f64>, shift: &Vector3<f64>, reach: i64) -> Fit {
        let turned: Vec<Vector3<f64>> = self.probes.iter().map(|p| turn * p).collect();
        let cap = reach as f64 * self.cell;
        let mut shift = *shift;
        for pass in 0..3 {
            let (mut sum, mut pull, mut found) = (0.0, Vector3::zeros(), 0usize);
            for p in &turned {
                let q = p + shift;
                match self.nearest(&q, reach) {
                    Some(n) if (n - q).norm() < cap => {
                        sum += (n - q).norm();
                        pull += n - q;
                        found += 1;
                    }
                    _ => sum += cap,
                }
            }
            if pass == 2 || found == 0 {
                let misfit = sum / turned.len() as f64;
                return Fit { misfit, shift };
            }
            shift += pull / found as f64;
        }
        unreachable!("the last pass returns")
    }
}

/// How a turn about the cloud's centre lays the cloud on itself.
struct Fit {
    misfit: f64,
    /// The shift (mm) after the turn that lays it best.
    shift: Vector3<f64>,
}

/// The half-turn about axis `a`.
fn half_turn(a: &Vector3<f64>) -> Matrix3<f64> {
    *Rotation3::from_axis_angle(&Unit::new_normalize(*a), std::f64::consts::PI).matrix()
}

/// `turn` fitted to the cloud (within `reach` cells) from the shift a turn about the
/// centre + `offset` needs.
fn fit_about(cloud: &Cloud, turn: &Matrix3<f64>, offset: &Vector3<f64>, reach: i64) -> Fit {
    cloud.fit(turn, &(offset - turn * offset), reach)
}

/// The sum of the misfits of the half-turns about the frame's three axes (columns), each
/// about the frame's box centre ([`Cloud::box_offset`]).
fn frame_misfit(cloud: &Cloud, frame: &Matrix3<f64>) -> f64 {
    let offset = cloud.box_offset(frame);
    (0..3)
        .map(|k| {
            let half = half_turn(&frame.column(k).into_owned());
            fit_about(cloud, &half, &offset, 1).misfit
        })
        .sum()
}

/// `start` turned by the rotation vector `w` (radians).
fn turned_frame(start: &Matrix3<f64>, w: &Vector3<f64>) -> Matrix3<f64> {
    Rotation3::new(*w).matrix() * start
}

/// Grid turns the pattern search starts from (the best of the grid).
const SEEDS: usize = 4;

/// The frame near `start` (orthonormal columns) whose half-turns map the cloud closest onto
/// itself: a grid of turns of `start` up to 45° in 15° steps, then a pattern search down to
/// half a degree from the best few of them (a near-cube's frame turned 45°, about its
/// diagonals, is a local minimum too). 45° covers every frame in a plane where the principal
/// axes are arbitrary.
pub fn box_frame(cloud: &Cloud, start: &Matrix3<f64>) -> Matrix3<f64> {
    let step = 15f64.to_radians();
    let mut grid = vec![(frame_misfit(cloud, start), Vector3::zeros())];
    for i in -3i32..=3 {
        for j in -3i32..=3 {
            for k in -3i32..=3 {
                let w = Vector3::new(i as f64, j as f64, k as f64) * step;
                if w != Vector3::zeros() && w.norm() <= 46f64.to_radians() {
                    grid.push((frame_misfit(cloud, &turned_frame(start, &w)), w));
                }
            }
        }
    }
    grid.sort_by(|a, b| a.0.total_cmp(&b.0));
    let best = grid
        .iter()
        .take(SEEDS)
        .map(|&seed| descend(cloud, start, seed, step / 2.0))
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .map_or(Vector3::zeros(), |(_, w)| w);
    turned_frame(start, &best)
}

/// A pattern search over the turn `w` of `start` from `best` (misfit, turn), the step
/// halved down to half a degree.
fn descend(
    cloud: &Cloud,
    start: &Matrix3<f64>,
    mut best: (f64, Vector3<f64>),
    mut step: f64,
) -> (f64, Vector3<f64>) {
    while step > 0.5f64.to_radians() {
        let around = best.1;
        let moved = (0..6).any(|d| {
            let mut w = around;
            w[d / 2] += if d % 2 == 0 { step } else { -step };
            let m = frame_misfit(cloud, &turned_frame(start, &w));
            let better = m < best.0;
            if better {
                best = (m, w);
            }
            better
        });
        if !moved {
            step /= 2.0;
        }
    }
    best
}

/// The 23 turns of the cube's rotation group about `frame` (orthonormal columns) other than
/// the identity, and for each the frame axis it is a half- or quarter-turn about (`None` for
/// the turns about a diagonal: 120° about a corner, 180° about an edge's midpoint).
pub fn cube_turns(frame: &Matrix3<f64>) -> Vec<(Option<usize>, Matrix3<f64>)> {
    let mut out = Vec::new();
    for perm in [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ] {
        for signs in 0..8u32 {
            let mut p = Matrix3::zeros();
            for (row, &col) in perm.iter().enumerate() {
                p[(row, col)] = if signs >> row & 1 == 1 { -1.0 } else { 1.0 };
            }
            if p.determinant() < 0.0 || p == Matrix3::identity() {
                continue;
            }
            // A turn about a frame axis keeps that axis: its diagonal entry is 1.
            let axis = (0..3).find(|&k| p[(k, k)] == 1.0);
            out.push((axis, frame * p * frame.transpose()));
        }
    }
    out
}

/// A turn of the cube group about a box frame, and whether it keeps the shape's outline.
pub struct CubeTurn {
    /// The frame axis it is a half- or quarter-turn about (`None`: about a diagonal).
    pub axis: Option<usize>,
    pub r: Matrix3<f64>,
    /// Its misfit is at most [`SELF_SIMILAR`] times the smallest of the group's.
    pub self_similar: bool,
}

/// The cube group's turns about a box frame, fitted to the cloud.
pub struct CubeTurns {
    pub turns: Vec<CubeTurn>,
    /// Where the shape's half-turns are about, from the cloud's centre (object frame, mm),
    /// when all three are self-similar: the mean of the centres lies off it where the fit
    /// put more Gaussians on one side (a textured face), and a pose turned about the mean
    /// lands that much off twice over.
    pub centre_offset: Option<Vector3<f64>>,
}

/// The 23 turns of [`cube_turns`] about `frame`, each fitted to the cloud.
pub fn fit_cube_turns(cloud: &Cloud, frame: &Matrix3<f64>) -> CubeTurns {
    let offset = cloud.box_offset(frame);
    let fits: Vec<(Option<usize>, Matrix3<f64>, Fit)> = cube_turns(frame)
        .into_iter()
        .map(|(axis, r)| (axis, r, fit_about(cloud, &r, &offset, CLASSIFY_REACH)))
        .collect();
    // The least misfit, or half the spacing of the centres where a turn lays them exactly on
    // themselves (a synthetic grid).
    let least = fits
        .iter()
        .map(|f| f.2.misfit)
        .fold(f64::INFINITY, f64::min);
    let least = least.max(cloud.spacing / 2.0);
    let similar = |f: &Fit| f.misfit <= SELF_SIMILAR * least;
    // A half-turn about axis a through the centre + δ, taken about the centre, needs the
    // shift 2 (δ − (δ·a) a); the three axes' shifts sum to 4 δ.
    let halves: Vec<&Fit> = fits
        .iter()
        .filter(|(axis, r, _)| axis.is_some() && (r.trace() + 1.0).abs() < 1e-6)
        .map(|(_, _, f)| f)
        .collect();
    let centre_offset = (halves.len() == 3 && halves.iter().all(|f| similar(f)))
        .then(|| halves.iter().map(|f| f.shift).sum::<Vector3<f64>>() / 4.0);
    CubeTurns {
        turns: fits
            .iter()
            .map(|(axis, r, f)| CubeTurn {
                axis: *axis,
                r: *r,
                self_similar: similar(f),
            })
            .collect(),
        centre_offset,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Centres on the surface of a box of half-extents `h` about the origin, turned by `turn`;
    /// its +x face sampled `dense` times as densely along each side where `dense` > 1.
    fn box_cloud(h: [f64; 3], turn: &Matrix3<f64>, dense: usize) -> Gaussians {
        let mut means = Vec::new();
        for face in 0..6 {
            let n = if face == 0 { 14 * dense.max(1) } else { 14 };
            let (k, s) = (face / 2, if face % 2 == 0 { 1.0 } else { -1.0 });
            for i in 0..=n {
                for j in 0..=n {
                    let (u, v) = (
                        i as f64 / n as f64 * 2.0 - 1.0,
                        j as f64 / n as f64 * 2.0 - 1.0,
                    );
                    let mut p = Vector3::zeros();
                    p[k] = s * h[k];
                    p[(k + 1) % 3] = u * h[(k + 1) % 3];
                    p[(k + 2) % 3] = v * h[(k + 2) % 3];
                    let p = turn * p;
                    means.push([p[0] as f32, p[1] as f32, p[2] as f32]);
                }
            }
        }
        let n = means.len();
        crate::testutil::dots(means, &vec![[0.5; 3]; n])
    }

    fn angle_to_axis(frame: &Matrix3<f64>, axis: &Vector3<f64>) -> f64 {
        (0..3)
            .map(|k| {
                frame
                    .column(k)
                    .dot(axis)
                    .abs()
                    .clamp(0.0, 1.0)
                    .acos()
                    .to_degrees()
            })
            .fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn the_box_frame_of_a_near_cube_is_its_faces_not_its_principal_axes() {
        // A near-cube (50 × 48 × 46 mm) turned 30° about z: its covariance is nearly
        // isotropic, so the principal axes say little; the half-turns find the faces.
        let turn = *Rotation3::from_axis_angle(&Vector3::z_axis(), 30f64.to_radians()).matrix();
        let g = box_cloud([25.0, 24.0, 23.0], &turn, 0);
        let cloud = Cloud::of(&g, &Vector3::zeros()).expect("a cloud");
        let start = *Rotation3::from_axis_angle(&Vector3::z_axis(), -5f64.to_radians()).matrix();
        let frame = box_frame(&cloud, &start);
        for k in 0..3 {
            let face = turn * Vector3::ith(k, 1.0);
            let off = angle_to_axis(&frame, &face);
            assert!(off < 2.0, "face normal {k} is {off:.1}° from the frame");
        }
        let start_misfit = frame_misfit(&cloud, &start);
        assert!(frame_misfit(&cloud, &frame) < 0.5 * start_misfit);
    }

    #[test]
    fn the_cube_group_has_23_turns_and_a_long_box_keeps_only_its_half_turns() {
        let frame = Matrix3::identity();
        let turns = cube_turns(&frame);
        assert_eq!(turns.len(), 23);
        assert_eq!(turns.iter().filter(|(a, _)| a.is_none()).count(), 14);
        for (axis, t) in &turns {
            assert!((t.determinant() - 1.0).abs() < 1e-12);
            if let Some(k) = axis {
                assert!((t * Vector3::ith(*k, 1.0) - Vector3::ith(*k, 1.0)).norm() < 1e-12);
            }
        }
        // A Jenga block (75 × 25 × 15 mm): only the half-turns about its axes keep its outline.
        let g = box_cloud([37.5, 12.5, 7.5], &Matrix3::identity(), 0);
        let cloud = Cloud::of(&g, &Vector3::zeros()).expect("a cloud");
        let fitted = fit_cube_turns(&cloud, &frame);
        let kept: Vec<&CubeTurn> = fitted.turns.iter().filter(|t| t.self_similar).collect();
        assert_eq!(kept.len(), 3, "the half-turns about x, y and z");
        for t in kept {
            assert!((t.r.trace() + 1.0).abs() < 1e-9, "a half-turn has trace −1");
        }
        let offset = fitted
            .centre_offset
            .expect("a box's half-turns are its own");
        assert!(offset.norm() < 0.5, "{offset:?}");
    }

    #[test]
    fn the_half_turns_are_about_the_box_centre_not_the_mean_of_its_centres() {
        // Its +x face sampled twice as densely along each side: the mean of the centres lies
        // 9 mm towards it.
        let g = box_cloud([30.0, 20.0, 15.0], &Matrix3::identity(), 2);
        let mean = crate::refine::model_centre(&g);
        assert!(mean.x > 3.0, "{mean:?}");
        let cloud = Cloud::of(&g, &mean).expect("a cloud");
        let offset = fit_cube_turns(&cloud, &Matrix3::identity())
            .centre_offset
            .expect("a box's half-turns are its own");
        let centre = mean + offset;
        assert!(centre.norm() < 0.6, "the box centre, found at {centre:?}");
    }
}
