//! `x0 merge` and `x0 report`: a run's outputs, from its records.

use std::path::PathBuf;
use x0_results::merge::{MergeError, MergeOptions, MergeStep};

#[derive(clap::Args)]
pub struct MergeArgs {
    /// The run folder.
    pub run: PathBuf,
    /// Method name in the file name (`METHOD_DATASET-SPLIT.csv`; no `_`).
    #[arg(long, default_value = "x0")]
    pub method: String,
    /// Dataset name in the file name (default: the dataset folder's name).
    #[arg(long)]
    pub dataset_name: Option<String>,
    /// Merge even when fewer than 95% of the target images have an estimate; the coverage is
    /// recorded in the sidecar JSON (`"partial": true`).
    #[arg(long)]
    pub allow_partial: bool,
    /// Print the sidecar JSON instead of a summary.
    #[arg(long)]
    pub json: bool,
}

/// Exit 0 merged, 1 refused (coverage below 95% without --allow-partial, or the merged rows
/// do not validate), 2 other errors (no run, a damaged artifact, I/O).
pub fn run_merge(a: MergeArgs) -> anyhow::Result<u8> {
    let opts = MergeOptions {
        method: a.method,
        dataset_name: a.dataset_name,
        allow_partial: a.allow_partial,
        ..MergeOptions::default()
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let bar = super::progress_bar("merge");
    bar.set_message("scenes");
    let merged = rt.block_on(x0_results::merge::merge_with_progress(
        &a.run,
        &opts,
        &|step| match step {
            MergeStep::Scenes { done, total } => {
                bar.set_length(total as u64);
                bar.set_position(done as u64);
            }
            MergeStep::Validating => bar.set_message("validate"),
        },
    ));
    bar.finish_and_clear();
    match merged {
        Ok(m) => {
            if a.json {
                println!("{}", serde_json::to_string_pretty(&m)?);
            } else {
                println!(
                    "{}: {} rows ({} duplicates dropped), coverage {:.1}% ({}/{} target images){}; VALID (strict)",
                    m.csv_path.display(),
                    m.rows,
                    m.duplicates_dropped,
                    100.0 * m.coverage,
                    m.covered_images,
                    m.target_images,
                    if m.partial { ", PARTIAL" } else { "" }
                );
                println!("sidecar {}", m.sidecar_path.display());
            }
            Ok(super::exit::OK)
        }
        Err(e @ (MergeError::Coverage { .. } | MergeError::NotValid(_))) => {
            eprintln!("error: {e}");
            Ok(super::exit::INVALID)
        }
        Err(e) => Err(e.into()),
    }
}

#[derive(clap::Args)]
pub struct ReportArgs {
    /// The run folder.
    pub run: PathBuf,
    /// Output folder (default RUN/report).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// `x0 bench scaling --out` results to plot (default: RUN/scaling.json when present).
    #[arg(long)]
    pub scaling: Option<PathBuf>,
}

pub fn run_report(a: ReportArgs) -> anyhow::Result<u8> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let w = rt.block_on(x0_results::report::write(
        &a.run,
        a.out.as_deref(),
        a.scaling.as_deref(),
    ))?;
    let s = &w.report.summary;
    println!(
        "{} jobs, {} attempts ({} retries, {} preempted), {} workers, makespan {:.1} s, efficiency {:.3}, {} images ({:.2}/s)",
        s.jobs,
        s.attempts,
        s.retries,
        s.preemptions,
        s.workers,
        s.makespan_s,
        s.efficiency,
        s.images,
        s.images_per_s
    );
    println!("report {}", w.html.display());
    println!("numbers {} and {}", w.json.display(), w.csv.display());
    Ok(super::exit::OK)
}
