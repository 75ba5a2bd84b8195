//! Pose error functions, as the BOP toolkit defines them (`bop_toolkit_lib/pose_error.py`, `misc.py`): the symmetry
//! set, MSSD, MSPD and VSD.

use nalgebra::{Matrix3, Vector3};
use x0_bop::models::ModelInfo;
use x0_render::{Camera, DrawItem, RenderOptions, render};

/// One symmetry transform `x ↦ R x + t` of the model.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sym {
    pub r: Matrix3<f64>,
    pub t: Vector3<f64>,
}

/// Rotation by `angle` about the unit `axis`, computed like `transform.rotation_matrix`:
/// cos·I + (1 − cos)·a aᵀ + sin·[a]×.
fn rotation_matrix(angle: f64, axis: [f64; 3]) -> Matrix3<f64> {
    let n = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
    let d = [axis[0] / n, axis[1] / n, axis[2] / n];
    let (s, c) = (angle.sin(), angle.cos());
    let mut r = Matrix3::from_diagonal_element(c);
    for i in 0..3 {
        for j in 0..3 {
            r[(i, j)] += d[i] * d[j] * (1.0 - c);
        }
    }
    let ds = [d[0] * s, d[1] * s, d[2] * s];
    r[(0, 1)] += -ds[2];
    r[(0, 2)] += ds[1];
    r[(1, 0)] += ds[2];
    r[(1, 2)] += -ds[0];
    r[(2, 0)] += -ds[1];
    r[(2, 1)] += ds[0];
    r
}

/// The symmetry set of `misc.get_symmetry_transformations`: identity plus the discrete
/// symmetries, each combined with every step of the continuous ones (n = ceil(π / step) steps of
/// 2π/n each; several continuous symmetries are concatenated, not composed).
pub fn symmetry_transformations(info: &ModelInfo, max_sym_disc_step: f64) -> Vec<Sym> {
    let mut disc = vec![Sym {
        r: Matrix3::identity(),
        t: Vector3::zeros(),
    }];
    for s in &info.symmetries_discrete {
        disc.push(Sym {
            r: Matrix3::new(s[0], s[1], s[2], s[4], s[5], s[6], s[8], s[9], s[10]),
            t: Vector3::new(s[3], s[7], s[11]),
        });
    }
    let mut cont = Vec::new();
    for s in &info.symmetries_continuous {
        let n = (std::f64::consts::PI / max_sym_disc_step).ceil() as usize;
        let step = 2.0 * std::f64::consts::PI / n as f64;
        let o = Vector3::new(s.offset[0], s.offset[1], s.offset[2]);
        for i in 0..n {
            let r = rotation_matrix(i as f64 * step, s.axis);
            cont.push(Sym { r, t: -(r * o) + o });
        }
    }
    if cont.is_empty() {
        return disc;
    }
    let mut out = Vec::with_capacity(disc.len() * cont.len());
    for d in &disc {
        for c in &cont {
            out.push(Sym {
                r: c.r * d.r,
                t: c.r * d.t + c.t,
            });
        }
    }
    out
}

/// A pose as the metrics use it.
#[derive(Clone, Copy, Debug)]
pub struct RT {
    pub r: Matrix3<f64>,
    pub t: Vector3<f64>,
}

impl RT {
    pub fn from_bop(r: &[f64; 9], t: &[f64; 3]) -> Self {
        RT {
            r: Matrix3::from_row_slice(r),
            t: Vector3::new(t[0], t[1], t[2]),
        }
    }
}

/// min over symmetries of max over points of `dist_sq(prepared, i)`. A symmetry is abandoned
/// as soon as one point reaches the best maximum found so far (same result, less work).
fn min_over_syms_of_max_sq<P>(
    syms: &[Sym],
    n_pts: usize,
    prepare: impl Fn(&Sym) -> P,
    dist_sq: impl Fn(&P, usize) -> f64,
) -> f64 {
    let mut best_sq = f64::INFINITY;
    'syms: for s in syms {
        let prepared = prepare(s);
        let mut max_sq = 0.0f64;
        for i in 0..n_pts {
            let d = dist_sq(&prepared, i);
            if d > max_sq {
                max_sq = d;
                if max_sq >= best_sq {
                    continue 'syms;
                }
            }
        }
        best_sq = max_sq;
    }
    best_sq
}

/// MSSD: min over symmetries of the max vertex distance (mm). Per symmetry the distance is
/// ‖(R_e − R_g R_s) x + (t_e − R_g t_s − t_g)‖.
pub fn mssd(est: &RT, gt: &RT, pts: &[[f64; 3]], syms: &[Sym]) -> f64 {
    min_over_syms_of_max_sq(
        syms,
        pts.len(),
        |s| (est.r - gt.r * s.r, est.t - (gt.r * s.t + gt.t)),
        |(a, b), i| {
            let p = &pts[i];
            let dx = a[(0, 0)] * p[0] + a[(0, 1)] * p[1] + a[(0, 2)] * p[2] + b.x;
            let dy = a[(1, 0)] * p[0] + a[(1, 1)] * p[1] + a[(1, 2)] * p[2] + b.y;
            let dz = a[(2, 0)] * p[0] + a[(2, 1)] * p[1] + a[(2, 2)] * p[2] + b.z;
            dx * dx + dy * dy + dz * dz
        },
    )
    .sqrt()
}

/// Pinhole intrinsics (row-major K).
#[derive(Clone, Copy, Debug)]
pub struct Intrinsics {
    pub k: Matrix3<f64>,
}

/// P = K·[R|t], as `misc.project_pts` builds it.
fn projection(k: &Matrix3<f64>, r: &Matrix3<f64>, t: &Vector3<f64>) -> [[f64; 4]; 3] {
    let mut p = [[0.0; 4]; 3];
    for (i, row) in p.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3)
                .map(|m| k[(i, m)] * if j < 3 { r[(m, j)] } else { t[m] })
                .sum();
        }
    }
    p
}

fn project(p: &[[f64; 4]; 3], x: &[f64; 3]) -> (f64, f64) {
    let u = p[0][0] * x[0] + p[0][1] * x[1] + p[0][2] * x[2] + p[0][3];
    let v = p[1][0] * x[0] + p[1][1] * x[1] + p[1][2] * x[2] + p[1][3];
    let w = p[2][0] * x[0] + p[2][1] * x[1] + p[2][2] * x[2] + p[2][3];
    (u / w, v / w)
}

/// MSPD: min over symmetries of the max distance between vertex projections (px).
pub fn mspd(est: &RT, gt: &RT, k: &Intrinsics, pts: &[[f64; 3]], syms: &[Sym]) -> f64 {
    let pe = projection(&k.k, &est.r, &est.t);
    let proj_est: Vec<(f64, f64)> = pts.iter().map(|x| project(&pe, x)).collect();
    min_over_syms_of_max_sq(
        syms,
        pts.len(),
        |s| projection(&k.k, &(gt.r * s.r), &(gt.r * s.t + gt.t)),
        |pg, i| {
            let (e, g) = (proj_est[i], project(pg, &pts[i]));
            (e.0 - g.0).powi(2) + (e.1 - g.1).powi(2)
        },
    )
    .sqrt()
}

/// `misc.overlapping_sphere_projections`: VSD's shortcut test.
pub fn overlapping_sphere_projections(radius: f64, p1: &Vector3<f64>, p2: &Vector3<f64>) -> bool {
    if p1.z == 0.0 || p2.z == 0.0 {
        return false;
    }
    let d = ((p1.x / p1.z - p2.x / p2.z).powi(2) + (p1.y / p1.z - p2.y / p2.z).powi(2)).sqrt();
    d < radius * (1.0 / p1.z + 1.0 / p2.z)
}

/// Distance image from a depth image (`misc.depth_im_to_dist_im_fast`): integer pixel indices.
pub fn depth_to_dist(depth: &[f32], cam: &Camera) -> Vec<f64> {
    let w = cam.width as usize;
    depth
        .iter()
        .enumerate()
        .map(|(i, &z)| {
            let (x, y) = ((i % w) as f64, (i / w) as f64);
            let xs = (x - cam.cx) / cam.fx;
            let ys = (y - cam.cy) / cam.fy;
            let z = z as f64;
            ((xs * z).powi(2) + (ys * z).powi(2) + z * z).sqrt()
        })
        .collect()
}

/// Depth render of a model (z in mm, 0 where empty) with our CPU rasterizer.
pub fn render_depth(mesh: &x0_bop::models::Mesh, pose: &RT, cam: &Camera) -> Vec<f32> {
    let item = DrawItem {
        mesh,
        texture: None,
        cam_from_model: x0_core::geom::Pose::new(pose.r, pose.t),
        id: 0,
    };
    render(
        cam,
        &[item],
        &RenderOptions {
            color: false,
            near: 1.0,
            ..Default::default()
        },
    )
    .depth
}

/// VSD with the step cost for each τ, in the "bop19" visibility mode: missing test depth counts
/// as visible. `dist_test` from the test depth image (mm). Distances normalised by `diameter`.
pub fn vsd(
    dist_test: &[f64],
    dist_est: &[f64],
    dist_gt: &[f64],
    delta: f64,
    taus: &[f64],
    diameter: f64,
) -> Vec<f64> {
    let visible = |dm: f64, dt: f64| -> bool {
        // The toolkit compares in float32.
        let diff = dm as f32 - dt as f32;
        (diff <= delta as f32 || dt == 0.0) && dm > 0.0
    };
    let mut union = 0usize;
    let mut inter_dists = Vec::new();
    for i in 0..dist_test.len() {
        let vg = visible(dist_gt[i], dist_test[i]);
        let ve = visible(dist_est[i], dist_test[i]) || (vg && dist_est[i] > 0.0);
        if vg || ve {
            union += 1;
        }
        if vg && ve {
            inter_dists.push((dist_gt[i] - dist_est[i]).abs() / diameter);
        }
    }
    if union == 0 {
        return vec![1.0; taus.len()];
    }
    let comp = union - inter_dists.len();
    taus.iter()
        .map(|&tau| {
            let costs = inter_dists.iter().filter(|&&d| d >= tau).count();
            (costs + comp) as f64 / union as f64
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use x0_bop::models::ContinuousSymmetry;

    fn info(disc: Vec<[f64; 16]>, cont: Vec<ContinuousSymmetry>) -> ModelInfo {
        ModelInfo {
            diameter: 100.0,
            min_x: 0.0,
            min_y: 0.0,
            min_z: 0.0,
            size_x: 0.0,
            size_y: 0.0,
            size_z: 0.0,
            symmetries_discrete: disc,
            symmetries_continuous: cont,
        }
    }

    fn id() -> RT {
        RT {
            r: Matrix3::identity(),
            t: Vector3::new(0.0, 0.0, 1000.0),
        }
    }

    #[test]
    fn symmetry_set_sizes_follow_the_toolkit() {
        let z = ContinuousSymmetry {
            axis: [0.0, 0.0, 1.0],
            offset: [0.0; 3],
        };
        assert_eq!(
            symmetry_transformations(&info(vec![], vec![]), 0.01).len(),
            1
        );
        assert_eq!(
            symmetry_transformations(&info(vec![], vec![z.clone()]), 0.01).len(),
            315
        );
        let flip = x0_core::geom::Pose::new(
            x0_core::geom::axis_angle(Vector3::x(), std::f64::consts::PI),
            Vector3::zeros(),
        )
        .to_row_major_4x4();
        assert_eq!(
            symmetry_transformations(&info(vec![flip], vec![z.clone()]), 0.01).len(),
            630
        );
        // Two continuous symmetries are concatenated: 2·315.
        let x = ContinuousSymmetry {
            axis: [1.0, 0.0, 0.0],
            offset: [0.0; 3],
        };
        assert_eq!(
            symmetry_transformations(&info(vec![], vec![z, x]), 0.01).len(),
            630
        );
    }

    #[test]
    fn hand_checkable_vectors() {
        // By hand: V = {(100,0,0), (0,0,0)}, t_e = t_g + (3,4,0): MSSD 5 mm, MSPD 2.5 px.
        let pts = [[100.0, 0.0, 0.0], [0.0, 0.0, 0.0]];
        let syms = symmetry_transformations(&info(vec![], vec![]), 0.01);
        let gt = id();
        let est = RT {
            r: Matrix3::identity(),
            t: Vector3::new(3.0, 4.0, 1000.0),
        };
        assert!((mssd(&est, &gt, &pts, &syms) - 5.0).abs() < 1e-12);
        let k = Intrinsics {
            k: Matrix3::new(500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0),
        };
        assert!((mspd(&est, &gt, &k, &pts, &syms) - 2.5).abs() < 1e-9);
        // Continuous z-symmetry, 90° about the axis, radius 50: nearest step 90.2857°.
        let z = ContinuousSymmetry {
            axis: [0.0, 0.0, 1.0],
            offset: [0.0; 3],
        };
        let syms = symmetry_transformations(&info(vec![], vec![z]), 0.01);
        let ring: Vec<[f64; 3]> = (0..360)
            .map(|d| {
                let a = (d as f64).to_radians();
                [50.0 * a.cos(), 50.0 * a.sin(), 0.0]
            })
            .collect();
        let est = RT {
            r: x0_core::geom::axis_angle(Vector3::z(), std::f64::consts::FRAC_PI_2),
            t: gt.t,
        };
        let e = mssd(&est, &gt, &ring, &syms);
        let expect = 2.0
            * 50.0
            * ((2.0 * std::f64::consts::PI / 315.0 * 79.0 - std::f64::consts::FRAC_PI_2).abs()
                / 2.0)
                .sin();
        assert!((e - expect).abs() < 1e-9, "{e} vs {expect}");
        assert!((e - 0.249332).abs() < 1e-5, "{e}");
    }

    #[test]
    fn known_perturbations() {
        // A box's vertices, a half-turn symmetry about z declared.
        let pts: Vec<[f64; 3]> = [-1.0, 1.0]
            .iter()
            .flat_map(|&x| {
                [-1.0, 1.0].iter().flat_map(move |&y| {
                    [-1.0, 1.0]
                        .iter()
                        .map(move |&z| [40.0 * x, 25.0 * y, 15.0 * z])
                })
            })
            .collect();
        let half = x0_core::geom::Pose::new(
            x0_core::geom::axis_angle(Vector3::z(), std::f64::consts::PI),
            Vector3::zeros(),
        )
        .to_row_major_4x4();
        let syms = symmetry_transformations(&info(vec![half], vec![]), 0.01);
        let gt = RT {
            r: x0_core::geom::axis_angle(Vector3::new(1.0, 2.0, 3.0), 0.7),
            t: Vector3::new(20.0, -10.0, 700.0),
        };
        // Rotating by the symmetry (in the model frame) costs nothing.
        let est = RT {
            r: gt.r * x0_core::geom::axis_angle(Vector3::z(), std::f64::consts::PI),
            t: gt.t,
        };
        assert!(mssd(&est, &gt, &pts, &syms) < 1e-9);
        // A translation of d mm gives MSSD = d.
        let est = RT {
            r: gt.r,
            t: gt.t + Vector3::new(3.0, -4.0, 12.0),
        };
        assert!((mssd(&est, &gt, &pts, &syms) - 13.0).abs() < 1e-9);
        // Without the symmetry the half turn is an error of the full box diagonal in xy.
        let none = symmetry_transformations(&info(vec![], vec![]), 0.01);
        let est = RT {
            r: gt.r * x0_core::geom::axis_angle(Vector3::z(), std::f64::consts::PI),
            t: gt.t,
        };
        assert!(
            (mssd(&est, &gt, &pts, &none) - 2.0 * (40f64.powi(2) + 25f64.powi(2)).sqrt()).abs()
                < 1e-9
        );
    }

    #[test]
    fn pruned_mssd_equals_the_exhaustive_definition() {
        let mut rng = x0_core::rng::Rng::new(1);
        let pts: Vec<[f64; 3]> = (0..300)
            .map(|_| {
                [
                    rng.range(-50.0, 50.0),
                    rng.range(-30.0, 30.0),
                    rng.range(-20.0, 20.0),
                ]
            })
            .collect();
        let z = ContinuousSymmetry {
            axis: [0.0, 0.3, 1.0],
            offset: [1.0, 2.0, 0.0],
        };
        let syms = symmetry_transformations(&info(vec![], vec![z]), 0.05);
        for _ in 0..20 {
            let gt = RT {
                r: x0_core::geom::random_rotation(&mut rng),
                t: Vector3::new(10.0, -5.0, 800.0),
            };
            let est = RT {
                r: x0_core::geom::random_rotation(&mut rng),
                t: Vector3::new(12.0, -4.0, 790.0),
            };
            let exhaustive = syms
                .iter()
                .map(|s| {
                    pts.iter()
                        .map(|p| {
                            let x = Vector3::new(p[0], p[1], p[2]);
                            ((est.r * x + est.t) - (gt.r * (s.r * x + s.t) + gt.t)).norm()
                        })
                        .fold(0.0, f64::max)
                })
                .fold(f64::INFINITY, f64::min);
            assert!((mssd(&est, &gt, &pts, &syms) - exhaustive).abs() < 1e-9);
        }
    }

    #[test]
    fn vsd_step_cost() {
        // 4 pixels: both visible at 2, est only at 1, none at 1.
        let test = [1000.0, 1000.0, 1000.0, 0.0];
        let gt = [1000.0, 1000.0, 0.0, 0.0];
        let est = [1000.0, 1010.0, 1000.0, 0.0];
        let e = vsd(&test, &est, &gt, 15.0, &[0.05, 0.2], 100.0);
        // Union 3, intersection 2 with distances 0 and 0.1: τ=0.05 → (1 + 1)/3, τ=0.2 → (0 + 1)/3.
        assert!(
            (e[0] - 2.0 / 3.0).abs() < 1e-12 && (e[1] - 1.0 / 3.0).abs() < 1e-12,
            "{e:?}"
        );
        assert_eq!(
            vsd(&[0.0; 2], &[0.0; 2], &[0.0; 2], 15.0, &[0.1], 100.0),
            vec![1.0]
        );
    }

    /// Rodrigues against hand values: a quarter turn about each axis, and a general axis whose
    /// matrix is a rotation that leaves the axis fixed and turns a normal by the angle.
    #[test]
    fn rotation_matrix_is_rodrigues() {
        let close = |a: &Matrix3<f64>, b: &Matrix3<f64>| (a - b).norm() < 1e-12;
        let q = std::f64::consts::FRAC_PI_2;
        let rz = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
        let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0);
        let ry = Matrix3::new(0.0, 0.0, 1.0, 0.0, 1.0, 0.0, -1.0, 0.0, 0.0);
        // The axis need not be unit length.
        assert!(close(&rotation_matrix(q, [0.0, 0.0, 2.0]), &rz));
        assert!(close(&rotation_matrix(q, [3.0, 0.0, 0.0]), &rx));
        assert!(close(&rotation_matrix(q, [0.0, 0.5, 0.0]), &ry));
        let axis = [1.0, 2.0, -2.0];
        let a = Vector3::new(1.0, 2.0, -2.0) / 3.0;
        let r = rotation_matrix(0.7, axis);
        assert!((r.transpose() * r - Matrix3::identity()).norm() < 1e-12);
        assert!((r.determinant() - 1.0).abs() < 1e-12);
        assert!((r * a - a).norm() < 1e-12);
        let n = Vector3::new(2.0, -1.0, 0.0).normalize();
        let turned = r * n;
        assert!((n.dot(&turned).acos() - 0.7).abs() < 1e-12);
        // Right-handed: a × n points the way n turns.
        assert!(a.cross(&n).dot(&turned) > 0.0);
    }

    /// A continuous symmetry about an axis through an offset point: every transform keeps the
    /// offset point and the points of the axis fixed; discrete transforms come first in the
    /// composition, continuous ones applied after them.
    #[test]
    fn continuous_symmetries_turn_about_their_offset_axis() {
        let o = [10.0, -5.0, 3.0];
        let cont = ContinuousSymmetry {
            axis: [0.0, 1.0, 0.0],
            offset: o,
        };
        let syms = symmetry_transformations(&info(vec![], vec![cont.clone()]), 0.5);
        // n = ceil(π / 0.5) = 7 steps of 2π/7.
        assert_eq!(syms.len(), 7);
        let ov = Vector3::new(o[0], o[1], o[2]);
        let on_axis = ov + Vector3::new(0.0, 40.0, 0.0);
        let off_axis = ov + Vector3::new(20.0, 0.0, 0.0);
        for (i, s) in syms.iter().enumerate() {
            assert!((s.r * ov + s.t - ov).norm() < 1e-9, "step {i}");
            assert!((s.r * on_axis + s.t - on_axis).norm() < 1e-9, "step {i}");
            let moved = s.r * off_axis + s.t;
            // Distance to the axis kept; the angle turned is step i of 2π/7.
            assert!(((moved - ov).norm() - 20.0).abs() < 1e-9);
            let ang = (off_axis - ov)
                .normalize()
                .dot(&(moved - ov).normalize())
                .clamp(-1.0, 1.0)
                .acos();
            let want = (i as f64 * 2.0 * std::f64::consts::PI / 7.0)
                .rem_euclid(2.0 * std::f64::consts::PI);
            let want = want.min(2.0 * std::f64::consts::PI - want);
            assert!((ang - want).abs() < 1e-9, "step {i}: {ang} vs {want}");
        }
        // A discrete flip (x ↦ −x about the origin, with a shift) then the turns.
        let flip = [
            -1.0, 0.0, 0.0, 4.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        ];
        let both = symmetry_transformations(&info(vec![flip], vec![cont]), 0.5);
        assert_eq!(both.len(), 14);
        let p = Vector3::new(1.0, 2.0, 3.0);
        let flipped = Vector3::new(-1.0 + 4.0, -2.0, 3.0);
        // Index 7 + k: the flip, then turn k (the same as turn k applied to the flipped point).
        for k in 0..7 {
            let want = syms[k].r * flipped + syms[k].t;
            let got = both[7 + k].r * p + both[7 + k].t;
            assert!((got - want).norm() < 1e-9, "turn {k}");
        }
    }
}
