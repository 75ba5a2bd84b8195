use anyhow::Context;
use std::path::PathBuf;
use x0_bop::results::write_results;
use x0_bop::validate::{Report, Severity, ValidateOptions, project_rows, validate_file};

/// `x0 validate`: check a BOP results CSV.
#[derive(clap::Args)]
pub struct Args {
    /// The results file (METHOD_DATASET-SPLIT[-TYPE].csv).
    file: PathBuf,
    /// Dataset root: check that scene, image and object ids exist.
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Split folder for the id check (default: from the file name).
    #[arg(long)]
    split: Option<String>,
    /// Targets file (test_targets_bop19.json or _bop24.json): flag rows of non-target images
    /// and report target images without estimates.
    #[arg(long)]
    targets: Option<PathBuf>,
    /// Reject only what the official toolkit rejects (field count, parse errors, empty file,
    /// one time per image).
    #[arg(long)]
    toolkit_compatible: bool,
    /// Tolerance on ‖RᵀR − I‖_F and |det R − 1|.
    #[arg(long, default_value_t = 1e-3)]
    rot_tol: f64,
    /// Write OUT.csv with every R replaced by its nearest rotation (SVD). Refused, and nothing
    /// written, if any row is unreadable or farther than --max-projection from SO(3).
    #[arg(long, value_name = "OUT.csv")]
    project: Option<PathBuf>,
    /// Largest Frobenius distance to SO(3) that --project will fix.
    #[arg(long, default_value_t = 0.05)]
    max_projection: f64,
    /// How many problems to list.
    #[arg(long, default_value_t = 10)]
    show: usize,
    /// Print the full report (every problem, per-row SO(3) distances) as JSON on stdout.
    #[arg(long)]
    json: bool,
}

fn print_report(r: &Report, show: usize) {
    println!(
        "{} ({}): {} rows parsed, {} data lines",
        r.file.display(),
        r.mode,
        r.rows_parsed,
        r.lines_with_data
    );
    if let Some(w) = r.worst_rotation() {
        let finite: Vec<f64> = r
            .rotations
            .iter()
            .map(|x| x.so3_distance)
            .filter(|d| d.is_finite())
            .collect();
        let mean = finite.iter().sum::<f64>() / finite.len().max(1) as f64;
        println!(
            "  SO(3) projection distance: max {:.3e} (line {}), mean {:.3e}",
            w.so3_distance, w.line, mean
        );
    }
    if !r.counts.is_empty() {
        println!("  problems by class:");
        for (class, n) in &r.counts {
            let sev = r
                .problems
                .iter()
                .find(|p| p.class == *class)
                .map(|p| p.severity)
                .unwrap_or(Severity::Error);
            let class = serde_json::to_value(class)
                .ok()
                .and_then(|v| v.as_str().map(String::from))
                .unwrap_or_default();
            println!(
                "    {:<8} {:<18} {n}",
                if sev == Severity::Error {
                    "error"
                } else {
                    "warning"
                },
                class
            );
        }
        let mut listed: Vec<_> = r.problems.iter().collect();
        listed.sort_by_key(|p| (std::cmp::Reverse(p.severity), p.line));
        println!("  first {} of {}:", show.min(listed.len()), listed.len());
        for p in listed.iter().take(show) {
            let at = p
                .line
                .map(|l| format!("line {l}"))
                .unwrap_or_else(|| "file".into());
            println!("    {at}: {}", p.message);
        }
    }
    println!("{}", if r.valid { "VALID" } else { "INVALID" });
}

pub fn run(args: Args) -> anyhow::Result<u8> {
    let opts = ValidateOptions {
        dataset: args.dataset.clone(),
        split: args.split.clone(),
        targets: args.targets.clone(),
        toolkit_compatible: args.toolkit_compatible,
        rotation_tolerance: args.rot_tol,
        ..ValidateOptions::default()
    };
    let report = validate_file(&args.file, &opts)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_report(&report, args.show);
    }
    let Some(out) = &args.project else {
        return Ok(if report.valid {
            super::exit::OK
        } else {
            super::exit::INVALID
        });
    };
    match project_rows(&report, args.max_projection) {
        Err(refused) => {
            eprintln!(
                "--project refused: {} rows cannot be projected; {} not written",
                refused.len(),
                out.display()
            );
            for r in refused.iter().take(args.show) {
                eprintln!("  {r}");
            }
            Ok(super::exit::INVALID)
        }
        Ok(rows) => {
            write_results(out, &rows).with_context(|| format!("writing {}", out.display()))?;
            let again = validate_file(
                out,
                &ValidateOptions {
                    dataset: opts.dataset.clone(),
                    ..opts.clone()
                },
            )?;
            eprintln!(
                "projected {} rows onto SO(3) into {}: {}",
                rows.len(),
                out.display(),
                if again.valid {
                    "valid"
                } else {
                    "still invalid"
                }
            );
            Ok(if again.valid {
                super::exit::OK
            } else {
                super::exit::INVALID
            })
        }
    }
}
