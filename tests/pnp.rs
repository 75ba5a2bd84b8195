//! The PnP solver: the minimal and non-minimal solvers on exact data, RANSAC on the issue's
//! synthetic problems, and refusals of degenerate input.

use nalgebra::{Matrix3, Vector3};
use x0_core::geom::{random_rotation, rotation_angle_between};
use x0_core::rng::Rng;
use x0_localize::pnp::{
    RansacConfig, SyntheticProblem, epnp, p3p, solve_ransac, success, synthetic_problem,
};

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

mod common;

/// The problem-file interface: one result line per problem line; a bad line is named.
#[test]
fn bench_pnp_solves_a_problem_file_line_by_line() {
    let mut rng = Rng::new(11);
    let problems: Vec<SyntheticProblem> = (0..3)
        .map(|_| synthetic_problem(&mut rng, 100, 0.5))
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("problems.jsonl");
    let text: String = problems
        .iter()
        .map(|p| {
            // Only the documented fields.
            serde_json::json!({"K": p.k, "points3d": p.points3d, "points2d": p.points2d})
                .to_string()
                + "\n"
        })
        .collect();
    std::fs::write(&path, text).unwrap();
    let o = common::run(&["bench", "pnp", "--problems", path.to_str().unwrap()]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let lines: Vec<serde_json::Value> = common::stdout(&o)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 3);
    for (p, l) in problems.iter().zip(&lines) {
        let r: Vec<f64> = serde_json::from_value(l["R"].clone()).unwrap();
        let t: Vec<f64> = serde_json::from_value(l["t"].clone()).unwrap();
        assert!(success(
            p,
            &Matrix3::from_row_slice(&r),
            &Vector3::from_row_slice(&t)
        ));
        assert!(l["inliers"].as_u64().unwrap() >= 40 && l["ms"].as_f64().unwrap() > 0.0);
    }
    std::fs::write(&path, "{\"K\": [1, 2]}\n").unwrap();
    let o = common::run(&["bench", "pnp", "--problems", path.to_str().unwrap()]);
    assert!(!o.status.success());
    let e = common::stderr(&o);
    assert!(
        e.contains("problems.jsonl: line 1") && e.contains("points3d"),
        "{e}"
    );
}

/// The table against poselib in the same run (`--baseline-python`, bench/pnp_poselib.py built
/// into x0): both solvers see the same problems and both solve them; a Python without poselib
/// is a clear error, exit code 2.
#[test]
fn bench_pnp_runs_poselib_on_the_same_problems() {
    let Some(python) = std::env::var_os("X0_PYTHON") else {
        common::missing_dependency(
            "X0_PYTHON (a Python with poselib and numpy)",
            "pip install poselib numpy into a venv and set X0_PYTHON to its python",
        );
        return;
    };
    let python = python.to_str().unwrap();
    let args = |py: &str| {
        let a = [
            "bench",
            "pnp",
            "--n",
            "200",
            "--outliers",
            "0.3,0.6",
            "--count",
            "20",
        ];
        let mut v: Vec<String> = a.iter().map(|s| s.to_string()).collect();
        v.extend(["--baseline-python".into(), py.into(), "--json".into()]);
        v
    };
    let a = args(python);
    let o = common::run(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", common::stderr(&o));
    let rows: Vec<serde_json::Value> = serde_json::from_str(&common::stdout(&o)).unwrap();
    assert_eq!(rows.len(), 2);
    for r in &rows {
        assert_eq!(r["problems"], 20, "{r}");
        // 1.0 for both at 0.3 outliers and 0.95–1.0 at 0.6 when this was written.
        for k in ["success", "baseline_success"] {
            assert!(r[k].as_f64().unwrap() >= 0.85, "{k}: {r}");
        }
        assert!(r["baseline_ms_per_problem"].as_f64().unwrap() > 0.0, "{r}");
    }
    // A Python that cannot import the baseline's modules: exit 2, and the reason.
    let dir = tempfile::tempdir().unwrap();
    let fake = dir.path().join("python-without-poselib");
    std::fs::write(
        &fake,
        "#!/bin/sh\necho \"No module named 'poselib'\" >&2\nexit 1\n",
    )
    .unwrap();
    std::fs::set_permissions(&fake, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let a = args(fake.to_str().unwrap());
    let o = common::run(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(o.status.code(), Some(2), "{}", common::stderr(&o));
    assert!(
        common::stderr(&o).contains("poselib"),
        "{}",
        common::stderr(&o)
    );
}
