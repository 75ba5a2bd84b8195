//! `x0 bench pnp`: the problem-file interface and the poselib baseline (the solver itself is
//! tested in its own crate, `pnp/tests/solvers.rs`).

use nalgebra::{Matrix3, Vector3};
use x0_core::rng::Rng;
use x0_pnp::{SyntheticProblem, success, synthetic_problem};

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
