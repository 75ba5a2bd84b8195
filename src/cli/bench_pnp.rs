//! `x0 bench pnp`: the RANSAC PnP solver alone. With `--problems FILE.jsonl` it solves each
//! line `{"K": [9], "points3d": [[x,y,z]…], "points2d": [[u,v]…]}` and prints one line
//! `{"R": [9], "t": [3], "inliers": n, "ms": t}` per problem (`R`/`t` null where no pose was
//! found). Without it, it generates the synthetic problems (640x480, f ≈ 600, objects
//! 0.1–0.3 m at 0.5–1.5 m, 1 px noise, uniform outliers) for N × outlier-ratio cells and prints
//! success rate (rotation < 2°, translation < 1% of depth) and ms per problem; with
//! `--baseline-python PY` the same problems also go through `bench/pnp_poselib.py` (poselib,
//! from PyPI) in the same run.

use std::io::{BufRead, Write};
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use x0_pnp::{RansacConfig, SyntheticProblem, solve_ransac, success, synthetic_problem};

#[derive(clap::Args)]
pub struct Args {
    /// Solve the problems in this JSONL file and print one result line each.
    #[arg(long)]
    pub problems: Option<PathBuf>,
    /// Correspondence counts of the generated table.
    #[arg(long, value_delimiter = ',', default_value = "200,1000")]
    pub n: Vec<usize>,
    /// Outlier ratios of the generated table.
    #[arg(long, value_delimiter = ',', default_value = "0.3,0.6,0.8")]
    pub outliers: Vec<f64>,
    /// Problems per cell.
    #[arg(long, default_value_t = 200)]
    pub count: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// RANSAC inlier threshold, pixels.
    #[arg(long, default_value_t = RansacConfig::default().threshold_px)]
    pub threshold: f64,
    /// Write the generated problems (with their ground truth) to this JSONL file.
    #[arg(long)]
    pub write_problems: Option<PathBuf>,
    /// A Python with poselib (and numpy) installed: run bench/pnp_poselib.py (built into x0) on
    /// the same problems, in the same run.
    #[arg(long)]
    pub baseline_python: Option<PathBuf>,
    /// Print the table as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Deserialize)]
struct ProblemLine {
    #[serde(rename = "K")]
    k: [f64; 9],
    points3d: Vec<[f64; 3]>,
    points2d: Vec<[f64; 2]>,
}

#[derive(Serialize, Deserialize)]
struct ResultLine {
    #[serde(rename = "R")]
    r: Option<[f64; 9]>,
    t: Option<[f64; 3]>,
    inliers: usize,
    ms: f64,
}

fn solve_line(k: &[f64; 9], p3: &[[f64; 3]], p2: &[[f64; 2]], cfg: &RansacConfig) -> ResultLine {
    let x: Vec<Vector3<f64>> = p3.iter().map(|q| Vector3::from_row_slice(q)).collect();
    let t0 = Instant::now();
    let s = solve_ransac(k, &x, p2, cfg);
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    match s {
        Some(s) => ResultLine {
            r: Some(std::array::from_fn(|i| s.r[(i / 3, i % 3)])),
            t: Some([s.t.x, s.t.y, s.t.z]),
            inliers: s.num_inliers,
            ms,
        },
        None => ResultLine {
            r: None,
            t: None,
            inliers: 0,
            ms,
        },
    }
}

#[derive(Serialize)]
struct Cell {
    n: usize,
    outlier_ratio: f64,
    problems: usize,
    success: f64,
    ms_per_problem: f64,
    baseline_success: Option<f64>,
    baseline_ms_per_problem: Option<f64>,
}

fn score(problems: &[SyntheticProblem], results: &[ResultLine]) -> (f64, f64) {
    let mut ok = 0;
    let mut ms = 0.0;
    for (p, r) in problems.iter().zip(results) {
        ms += r.ms;
        if let (Some(rr), Some(tt)) = (r.r, r.t)
            && success(
                p,
                &Matrix3::from_row_slice(&rr),
                &Vector3::from_row_slice(&tt),
            )
        {
            ok += 1;
        }
    }
    let n = problems.len().max(1) as f64;
    (ok as f64 / n, ms / n)
}

pub fn run(a: Args) -> anyhow::Result<u8> {
    let cfg = RansacConfig {
        threshold_px: a.threshold,
        seed: a.seed,
        ..Default::default()
    };
    if let Some(path) = &a.problems {
        let f = std::fs::File::open(path).with_context(|| format!("{}", path.display()))?;
        let mut out = std::io::stdout().lock();
        for (i, line) in std::io::BufReader::new(f).lines().enumerate() {
            let line = line.with_context(|| format!("{}: line {}", path.display(), i + 1))?;
            if line.trim().is_empty() {
                continue;
            }
            let p: ProblemLine = serde_json::from_str(&line).with_context(|| {
                format!(
                    "{}: line {}: expected {{\"K\": [9 numbers], \"points3d\": [[x,y,z],…], \"points2d\": [[u,v],…]}}",
                    path.display(),
                    i + 1
                )
            })?;
            anyhow::ensure!(
                p.points3d.len() == p.points2d.len(),
                "{}: line {}: {} 3D points but {} 2D points",
                path.display(),
                i + 1,
                p.points3d.len(),
                p.points2d.len()
            );
            let r = solve_line(&p.k, &p.points3d, &p.points2d, &cfg);
            writeln!(out, "{}", serde_json::to_string(&r)?)?;
        }
        return Ok(0);
    }
    let mut rng = x0_core::rng::Rng::new(a.seed ^ 0x9e9);
    let mut cells = Vec::new();
    let mut all_problems = Vec::new();
    let pb = super::progress_bar("pnp");
    pb.set_length((a.n.len() * a.outliers.len()) as u64);
    for &n in &a.n {
        for &ratio in &a.outliers {
            let problems: Vec<SyntheticProblem> = (0..a.count)
                .map(|_| synthetic_problem(&mut rng, n, ratio))
                .collect();
            let results: Vec<ResultLine> = problems
                .iter()
                .map(|p| solve_line(&p.k, &p.points3d, &p.points2d, &cfg))
                .collect();
            let (success, ms) = score(&problems, &results);
            cells.push(Cell {
                n,
                outlier_ratio: ratio,
                problems: problems.len(),
                success,
                ms_per_problem: ms,
                baseline_success: None,
                baseline_ms_per_problem: None,
            });
            all_problems.push(problems);
            pb.inc(1);
        }
    }
    pb.finish_and_clear();
    let tmp = tempfile::tempdir()?;
    let write = |path: &PathBuf| -> anyhow::Result<()> {
        let mut text = String::new();
        for p in all_problems.iter().flatten() {
            text.push_str(&serde_json::to_string(p)?);
            text.push('\n');
        }
        std::fs::write(path, text).with_context(|| format!("{}", path.display()))
    };
    if let Some(p) = &a.write_problems {
        write(p)?;
    }
    if let Some(py) = &a.baseline_python {
        let file = tmp.path().join("problems.jsonl");
        write(&file)?;
        let script = tmp.path().join("pnp_poselib.py");
        std::fs::write(&script, include_str!("../../bench/pnp_poselib.py"))?;
        let out = std::process::Command::new(py)
            .arg(&script)
            .arg(&file)
            .arg(a.threshold.to_string())
            .output()
            .with_context(|| format!("running {} {}", py.display(), script.display()))?;
        anyhow::ensure!(
            out.status.success(),
            "{} failed: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr)
        );
        let lines: Vec<ResultLine> = String::from_utf8_lossy(&out.stdout)
            .lines()
            .map(serde_json::from_str)
            .collect::<Result<_, _>>()
            .context("parsing the baseline's output")?;
        let mut at = 0;
        for (cell, problems) in cells.iter_mut().zip(&all_problems) {
            let (s, ms) = score(problems, &lines[at..at + problems.len()]);
            at += problems.len();
            cell.baseline_success = Some(s);
            cell.baseline_ms_per_problem = Some(ms);
        }
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&cells)?);
        return Ok(0);
    }
    println!(
        "PnP + RANSAC on synthetic problems ({} per cell; success = rotation < 2° and translation < 1% of depth; threshold {} px)",
        a.count, a.threshold
    );
    println!(
        "{:>6} {:>9} {:>10} {:>10} {:>16} {:>16}",
        "N", "outliers", "x0 succ", "x0 ms", "poselib succ", "poselib ms"
    );
    for c in &cells {
        let opt = |v: Option<f64>, pct: bool| match v {
            Some(v) if pct => format!("{:.1}%", 100.0 * v),
            Some(v) => format!("{v:.2}"),
            None => "-".into(),
        };
        println!(
            "{:>6} {:>8.0}% {:>9.1}% {:>10.2} {:>16} {:>16}",
            c.n,
            100.0 * c.outlier_ratio,
            100.0 * c.success,
            c.ms_per_problem,
            opt(c.baseline_success, true),
            opt(c.baseline_ms_per_problem, false)
        );
    }
    Ok(0)
}
