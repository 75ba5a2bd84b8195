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

fn run(p: &SyntheticProblem) -> Option<(Matrix3<f64>, Vector3<f64>, usize)> {
    let x: Vec<Vector3<f64>> = p
        .points3d
        .iter()
        .map(|q| Vector3::from_row_slice(q))
        .collect();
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
