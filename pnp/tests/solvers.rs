//! The PnP solver: the minimal and non-minimal solvers on exact data, RANSAC on the issue's
//! synthetic problems, and refusals of degenerate input.

use nalgebra::{Matrix3, Vector3};
use x0_core::geom::{random_rotation, rotation_angle_between};
use x0_core::rng::Rng;
use x0_pnp::{RansacConfig, SyntheticProblem, epnp, p3p, solve_ransac, success, synthetic_problem};

/// Pose, object points and their unit bearings.
type Exact = (
    Matrix3<f64>,
    Vector3<f64>,
    Vec<Vector3<f64>>,
    Vec<Vector3<f64>>,
);

fn exact(rng: &mut Rng, n: usize) -> Exact {
    let r = random_rotation(rng);
    let t = Vector3::new(
        rng.range(-0.2, 0.2),
        rng.range(-0.2, 0.2),
        rng.range(0.6, 1.5),
    );
    let x: Vec<Vector3<f64>> = (0..n)
        .map(|_| {
            Vector3::new(
                rng.range(-0.1, 0.1),
                rng.range(-0.1, 0.1),
                rng.range(-0.1, 0.1),
            )
        })
        .collect();
    let y = x.iter().map(|p| (r * p + t).normalize()).collect();
    (r, t, x, y)
}

#[test]
fn p3p_recovers_the_pose_among_its_solutions() {
    let mut rng = Rng::new(1);
    let mut worst = 0f64;
    for _ in 0..500 {
        let (r, t, x, y) = exact(&mut rng, 3);
        let sols = p3p(&[y[0], y[1], y[2]], &[x[0], x[1], x[2]]);
        assert!(!sols.is_empty() && sols.len() <= 4);
        let best = sols
            .iter()
            .map(|(rs, ts)| rotation_angle_between(rs, &r) + (ts - t).norm())
            .fold(f64::MAX, f64::min);
        worst = worst.max(best);
        for (rs, ts) in &sols {
            assert!((rs.determinant() - 1.0).abs() < 1e-9);
            // Every solution explains the three bearings.
            for i in 0..3 {
                let c = (rs * x[i] + ts).normalize();
                assert!((c - y[i]).norm() < 1e-6, "a solution does not reproject");
            }
        }
    }
    assert!(worst < 1e-6, "worst error {worst}");
}

#[test]
fn epnp_is_exact_on_noise_free_data() {
    let mut rng = Rng::new(2);
    for n in [4, 6, 20, 100] {
        let (r, t, x, y) = exact(&mut rng, n);
        let (re, te) = epnp(&y, &x).unwrap();
        assert!(rotation_angle_between(&re, &r) < 1e-6, "n={n}");
        assert!((te - t).norm() < 1e-6, "n={n}");
    }
}

/// A synthetic problem's object points as vectors.
fn object_points(p: &SyntheticProblem) -> Vec<Vector3<f64>> {
    p.points3d
        .iter()
        .map(|q| Vector3::from_row_slice(q))
        .collect()
}

fn run(p: &SyntheticProblem) -> Option<(Matrix3<f64>, Vector3<f64>, usize)> {
    let x = object_points(p);
    solve_ransac(&p.k, &x, &p.points2d, &RansacConfig::default()).map(|s| (s.r, s.t, s.num_inliers))
}

#[test]
fn ransac_solves_the_synthetic_problems_with_outliers() {
    let mut rng = Rng::new(3);
    for (n, ratio, need) in [
        (200, 0.3, 19),
        (200, 0.6, 18),
        (200, 0.8, 15),
        (1000, 0.8, 19),
    ] {
        let mut ok = 0;
        for _ in 0..20 {
            let p = synthetic_problem(&mut rng, n, ratio);
            if let Some((r, t, inl)) = run(&p) {
                assert!(inl >= 4);
                ok += success(&p, &r, &t) as usize;
            }
        }
        assert!(ok >= need, "N={n} outliers {ratio}: {ok}/20 solved");
    }
}

#[test]
fn degenerate_input_gives_no_pose_rather_than_a_wrong_one() {
    // Collinear points have no unique pose.
    let y = [
        Vector3::new(0.0, 0.0, 1.0),
        Vector3::new(0.1, 0.0, 1.0).normalize(),
        Vector3::new(0.2, 0.0, 1.0).normalize(),
    ];
    let x = [
        Vector3::new(0.0, 0.0, 0.0),
        Vector3::new(0.1, 0.0, 0.0),
        Vector3::new(0.2, 0.0, 0.0),
    ];
    assert!(p3p(&y, &x).is_empty());
    let k = [600.0, 0.0, 320.0, 0.0, 600.0, 240.0, 0.0, 0.0, 1.0];
    let cfg = RansacConfig::default();
    // Too few points; non-finite coordinates; pure noise.
    assert!(solve_ransac(&k, &[Vector3::zeros(); 3], &[[0.0; 2]; 3], &cfg).is_none());
    let mut rng = Rng::new(9);
    let mut p = synthetic_problem(&mut rng, 50, 0.0);
    p.points2d[0] = [f64::NAN, 1.0];
    // One non-finite pixel among 50 clean correspondences: that one is an outlier, the rest
    // still give the pose.
    let (r, t, inliers) = run(&p).expect("49 clean correspondences give a pose");
    assert!(r.iter().chain(t.iter()).all(|v| v.is_finite()));
    assert!(success(&p, &r, &t) && inliers == 49, "{inliers} inliers");
    // Pure noise: 3D points and pixels drawn independently. A pose through three of them always
    // exists, so RANSAC may return one, but never with the support of a real pose: the coarse
    // stage keeps only PnP poses with at least 6 inliers (`coarse::candidates`), and noise must
    // not reach that, at 40 points or at 200.
    for (trial, n) in [40usize, 200]
        .into_iter()
        .flat_map(|n| (0..10).map(move |i| (i, n)))
    {
        let noise: Vec<Vector3<f64>> = (0..n)
            .map(|_| {
                Vector3::new(
                    rng.range(-1.0, 1.0),
                    rng.range(-1.0, 1.0),
                    rng.range(2.0, 4.0),
                )
            })
            .collect();
        let n2: Vec<[f64; 2]> = (0..n)
            .map(|_| [rng.range(0.0, 640.0), rng.range(0.0, 480.0)])
            .collect();
        // 4 or 5 inliers on these seeds when this was written.
        let got = solve_ransac(&k, &noise, &n2, &cfg);
        if let Some(s) = &got {
            assert!(s.rms_px <= cfg.threshold_px, "n={n} trial {trial}: {s:?}");
        }
        let inliers = got.map(|s| s.num_inliers);
        assert!(
            inliers.is_none_or(|ni| ni < 6),
            "n={n} trial {trial}: pure noise gave {inliers:?} inliers"
        );
    }
}

/// Pixels of exact correspondences through a camera whose matrix has a skew term.
fn pixels(k: &[f64; 9], r: &Matrix3<f64>, t: &Vector3<f64>, x: &[Vector3<f64>]) -> Vec<[f64; 2]> {
    x.iter()
        .map(|p| {
            let c = r * p + t;
            let (u, v) = (c.x / c.z, c.y / c.z);
            [k[0] * u + k[1] * v + k[2], k[4] * v + k[5]]
        })
        .collect()
}

#[test]
fn ransac_reads_every_entry_of_the_camera_matrix_and_refuses_a_bad_one() {
    let mut rng = Rng::new(4);
    let (r, t, x, _) = exact(&mut rng, 30);
    // Different focal lengths, an off-centre principal point and a skew.
    let k = [640.0, 7.0, 300.0, 0.0, 590.0, 250.0, 0.0, 0.0, 1.0];
    let p2 = pixels(&k, &r, &t, &x);
    let cfg = RansacConfig::default();
    let s = solve_ransac(&k, &x, &p2, &cfg).expect("a pose");
    assert!(rotation_angle_between(&s.r, &r) < 1e-6);
    assert!((s.t - t).norm() < 1e-6);
    assert_eq!(s.num_inliers, 30);
    assert!(s.rms_px < 1e-6, "rms {}", s.rms_px);
    for bad in [
        [0.0, 0.0, 320.0, 0.0, 600.0, 240.0, 0.0, 0.0, 1.0],
        [600.0, 0.0, 320.0, 0.0, -600.0, 240.0, 0.0, 0.0, 1.0],
    ] {
        assert!(solve_ransac(&bad, &x, &p2, &cfg).is_none(), "{bad:?}");
    }
    // One pixel fewer than points.
    assert!(solve_ransac(&k, &x, &p2[..29], &cfg).is_none());
}

#[test]
fn the_result_reports_its_inliers_rms_and_iterations_as_the_rules_say() {
    let mut rng = Rng::new(5);
    let p = synthetic_problem(&mut rng, 200, 0.5);
    let x = object_points(&p);
    let cfg = RansacConfig::default();
    let s = solve_ransac(&p.k, &x, &p.points2d, &cfg).expect("a pose");
    assert!(success(&p, &s.r, &s.t));
    // The inlier mask and the RMS recomputed from the returned pose.
    let k = &p.k;
    let err2: Vec<f64> = x
        .iter()
        .zip(&p.points2d)
        .map(|(q, px)| {
            let c = s.r * q + s.t;
            let (u, v) = (k[0] * c.x / c.z + k[2], k[4] * c.y / c.z + k[5]);
            (u - px[0]).powi(2) + (v - px[1]).powi(2)
        })
        .collect();
    let thr2 = cfg.threshold_px * cfg.threshold_px;
    let mask: Vec<bool> = err2.iter().map(|&e| e < thr2).collect();
    assert_eq!(s.inliers, mask);
    assert_eq!(s.num_inliers, mask.iter().filter(|&&b| b).count());
    assert!(
        (90..=100).contains(&s.num_inliers),
        "{} inliers",
        s.num_inliers
    );
    let rms = (err2.iter().filter(|&&e| e < thr2).sum::<f64>() / s.num_inliers as f64).sqrt();
    assert!(
        (s.rms_px - rms).abs() < 1e-9 * rms.max(1.0),
        "{} against {rms}",
        s.rms_px
    );
    // Adaptive termination: about ln(1 − confidence) / ln(1 − w³) samples at inlier ratio w.
    let w = s.num_inliers as f64 / 200.0;
    let want = ((1.0 - cfg.confidence).ln() / (1.0 - w * w * w).ln()).ceil();
    let it = s.iterations as f64;
    assert!(
        it >= 0.7 * want && it <= 1.5 * want,
        "{it} iterations, the rule says {want}"
    );
    // All inliers: no more than the minimum; a lower maximum caps it.
    let clean = synthetic_problem(&mut rng, 50, 0.0);
    let xc = object_points(&clean);
    let run = |cfg: &RansacConfig| solve_ransac(&clean.k, &xc, &clean.points2d, cfg).unwrap();
    let min = RansacConfig {
        min_iterations: 37,
        ..RansacConfig::default()
    };
    assert_eq!(run(&min).iterations, 37);
    let capped = RansacConfig {
        max_iterations: 7,
        ..RansacConfig::default()
    };
    assert_eq!(run(&capped).iterations, 7);
    let few = run(&RansacConfig {
        max_iterations: 3,
        ..RansacConfig::default()
    });
    assert!(few.iterations == 3 && success(&clean, &few.r, &few.t));
}

#[test]
fn the_threshold_decides_which_correspondences_are_inliers() {
    let mut rng = Rng::new(6);
    let (r, t, x, _) = exact(&mut rng, 40);
    let k = [600.0, 0.0, 320.0, 0.0, 600.0, 240.0, 0.0, 0.0, 1.0];
    let mut p2 = pixels(&k, &r, &t, &x);
    // Five correspondences 3 px off.
    for px in p2.iter_mut().take(5) {
        px[0] += 3.0;
    }
    let count = |thr: f64| {
        let cfg = RansacConfig {
            threshold_px: thr,
            ..RansacConfig::default()
        };
        solve_ransac(&k, &x, &p2, &cfg).map(|s| s.num_inliers)
    };
    assert_eq!(count(4.0), Some(40));
    assert_eq!(count(1.5), Some(35));
}

#[test]
fn epnp_takes_unnormalised_bearings_and_planar_points() {
    let mut rng = Rng::new(7);
    let (r, t, x, y) = exact(&mut rng, 12);
    // Any positive scale of a bearing, as K⁻¹ [u v 1] gives.
    let scaled: Vec<Vector3<f64>> = y.iter().map(|b| b / b.z).collect();
    let (re, te) = epnp(&scaled, &x).unwrap();
    assert!(rotation_angle_between(&re, &r) < 1e-6 && (te - t).norm() < 1e-6);
    // Points on a plane (one principal axis of no extent).
    let planar: Vec<Vector3<f64>> = x.iter().map(|p| Vector3::new(p.x, p.y, 0.0)).collect();
    let yp: Vec<Vector3<f64>> = planar.iter().map(|p| (r * p + t).normalize()).collect();
    let (rp, tp) = epnp(&yp, &planar).unwrap();
    assert!(
        rotation_angle_between(&rp, &r) < 1e-5,
        "planar: {}° {}",
        rotation_angle_between(&rp, &r).to_degrees(),
        (tp - t).norm()
    );
    assert!((tp - t).norm() < 1e-5, "planar");
    // Fewer than four, unequal lengths, or collinear points.
    assert!(epnp(&y[..3], &x[..3]).is_none());
    let line: Vec<Vector3<f64>> = x.iter().map(|p| Vector3::new(p.x, 0.0, 0.0)).collect();
    let yl: Vec<Vector3<f64>> = line.iter().map(|p| (r * p + t).normalize()).collect();
    assert!(epnp(&yl, &line).is_none());
    assert!(epnp(&y[..5], &x[..6]).is_none());
}

#[test]
fn epnp_degrades_gracefully_with_pixel_noise() {
    let mut rng = Rng::new(8);
    let mut worst = 0f64;
    for _ in 0..50 {
        let (r, t, x, y) = exact(&mut rng, 30);
        // 1 px of noise at f = 600 on normalised coordinates.
        let noisy: Vec<Vector3<f64>> = y
            .iter()
            .map(|b| {
                let m = b / b.z;
                Vector3::new(m.x + rng.normal() / 600.0, m.y + rng.normal() / 600.0, 1.0)
            })
            .collect();
        let (re, te) = epnp(&noisy, &x).unwrap();
        worst = worst.max(rotation_angle_between(&re, &r).to_degrees());
        assert!(
            (te - t).norm() < 0.03 * t.z,
            "translation {}",
            (te - t).norm()
        );
    }
    assert!(worst < 5.0, "worst rotation error {worst}°");
}

#[test]
fn synthetic_problems_are_as_the_benchmark_describes() {
    let mut rng = Rng::new(10);
    for ratio in [0.0, 0.3, 0.8] {
        let p = synthetic_problem(&mut rng, 300, ratio);
        let k = &p.k;
        assert!((570.0..630.0).contains(&k[0]) && k[0] == k[4]);
        assert_eq!((k[1], k[2], k[5], k[8]), (0.0, 320.0, 240.0, 1.0));
        assert_eq!(p.outlier_ratio, ratio);
        let r = Matrix3::from_row_slice(&p.r_gt);
        let t = Vector3::from_row_slice(&p.t_gt);
        assert!((0.5..1.5).contains(&t.z));
        // The object's centre projects inside the image.
        let (cu, cv) = (k[0] * t.x / t.z + k[2], k[4] * t.y / t.z + k[5]);
        assert!((0.0..640.0).contains(&cu) && (0.0..480.0).contains(&cv));
        let mut far = 0;
        let mut dev = Vec::new();
        for (q, px) in p.points3d.iter().zip(&p.points2d) {
            let q = Vector3::from_row_slice(q);
            assert!(q.amax() <= 0.15, "object point {q:?}");
            let c = r * q + t;
            let (u, v) = (k[0] * c.x / c.z + k[2], k[4] * c.y / c.z + k[5]);
            let d = ((u - px[0]).powi(2) + (v - px[1]).powi(2)).sqrt();
            if d > 10.0 {
                far += 1;
            } else {
                dev.push(d);
            }
        }
        // The outliers, shuffled in: some land within 10 px of their point by chance.
        let n_out = (ratio * 300.0_f64).round() as usize;
        assert!(
            far <= n_out && far + 3 >= n_out,
            "{far} far, {n_out} outliers"
        );
        if ratio == 0.0 {
            // 1 px Gaussian noise per axis: the mean distance is √(π/2) ≈ 1.25 px.
            let mean = dev.iter().sum::<f64>() / dev.len() as f64;
            assert!((1.05..1.45).contains(&mean), "mean deviation {mean}");
        }
        if ratio > 0.0 {
            let first_far = (0..30).any(|i| {
                let q = Vector3::from_row_slice(&p.points3d[i]);
                let c = r * q + t;
                (k[0] * c.x / c.z + k[2] - p.points2d[i][0]).abs() > 10.0
            });
            assert!(first_far || ratio < 0.5, "outliers not shuffled in");
        }
    }
}

#[test]
fn success_is_within_two_degrees_and_one_percent_of_the_depth() {
    let mut rng = Rng::new(11);
    let p = synthetic_problem(&mut rng, 10, 0.0);
    let r = Matrix3::from_row_slice(&p.r_gt);
    let t = Vector3::from_row_slice(&p.t_gt);
    let turn =
        |deg: f64| x0_core::geom::axis_angle(Vector3::new(0.3, 0.1, 1.0), deg.to_radians()) * r;
    assert!(success(&p, &r, &t));
    assert!(success(&p, &turn(1.9), &t));
    assert!(!success(&p, &turn(2.1), &t));
    let off = |frac: f64| t + Vector3::new(1.0, -1.0, 0.5).normalize() * frac * t.z;
    assert!(success(&p, &r, &off(0.009)));
    assert!(!success(&p, &r, &off(0.011)));
    assert!(!success(&p, &turn(2.1), &off(0.005)) && !success(&p, &turn(1.0), &off(0.02)));
}
