use anyhow::Context;
use std::path::PathBuf;
use x0_metrics::{ErrorKind, EvalOptions, Task, evaluate_with_progress, write_report};

/// `x0 eval`: BOP scores of a results file.
#[derive(clap::Args)]
pub struct Args {
    /// The results file (METHOD_DATASET-SPLIT[-TYPE].csv). It is validated first.
    results: PathBuf,
    /// Dataset root.
    #[arg(long)]
    dataset: PathBuf,
    /// Split folder (default: from the file name).
    #[arg(long)]
    split: Option<String>,
    /// Targets file (default: the dataset's test_targets_bop19.json or _bop24.json).
    #[arg(long)]
    targets: Option<PathBuf>,
    /// bop19: 6D localization (recall, AR); bop24: 6D detection (AP).
    #[arg(long, value_enum, default_value_t = Task::Bop19)]
    task: Task,
    /// Error types, comma-separated (default: vsd,mssd,mspd for bop19; mssd,mspd for bop24).
    #[arg(long, value_delimiter = ',', value_enum)]
    errors: Option<Vec<ErrorArg>>,
    /// VSD δ in mm (default 15; 5 for itodd).
    #[arg(long)]
    vsd_delta: Option<f64>,
    /// Output folder for scores_bop19.json / scores_bop24.json and x0_eval.json
    /// (default: scores/RESULT_NAME/ beside the results file).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print per-object and per-scene scores.
    #[arg(long)]
    per_object: bool,
    /// Print the full report as JSON on stdout.
    #[arg(long)]
    json: bool,
    /// Also measure jitter over consecutive frames (video scenes): the mean frame-to-frame
    /// acceleration of the estimated pose against the GT's, translation (mm) and rotation
    /// (deg); written to jitter.json beside the scores.
    #[arg(long)]
    jitter: bool,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum ErrorArg {
    Vsd,
    Mssd,
    Mspd,
}

pub fn run(args: Args) -> anyhow::Result<u8> {
    let opts = EvalOptions {
        results: args.results.clone(),
        dataset: args.dataset.clone(),
        split: args.split.clone(),
        targets: args.targets.clone(),
        task: args.task,
        errors: args.errors.as_ref().map(|v| {
            v.iter()
                .map(|e| match e {
                    ErrorArg::Vsd => ErrorKind::Vsd,
                    ErrorArg::Mssd => ErrorKind::Mssd,
                    ErrorArg::Mspd => ErrorKind::Mspd,
                })
                .collect()
        }),
        vsd_delta: args.vsd_delta,
    };
    let bar = super::progress_bar("eval");
    bar.set_message("images");
    let report = evaluate_with_progress(&opts, &|done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    });
    bar.finish_and_clear();
    let report = match report {
        Ok(r) => r,
        Err(x0_metrics::EvalError::Invalid(m)) => {
            eprintln!("error: {m}");
            return Ok(super::exit::INVALID);
        }
        Err(e) => return Err(e).context("x0 eval"),
    };
    let out = args.out.clone().unwrap_or_else(|| {
        args.results
            .parent()
            .unwrap_or(std::path::Path::new("."))
            .join("scores")
            .join(&report.result_name)
    });
    let written = write_report(&out, &report)?;
    let jitter = if args.jitter {
        let j = x0_metrics::jitter::jitter(&args.results, &args.dataset, &report.split)?;
        let text = serde_json::to_string_pretty(&j)? + "\n";
        x0_core::fsutil::atomic_write(&out.join("jitter.json"), text.as_bytes())?;
        Some(j)
    } else {
        None
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(super::exit::OK);
    }
    for n in &report.notes {
        eprintln!("note: {n}");
    }
    println!(
        "{} ({:?}, dataset {}, split {}): {} of {} estimates evaluated over {} target images in {:.2} s",
        report.result_name,
        report.task,
        report.dataset,
        report.split,
        report.estimates_evaluated,
        report.estimates_loaded,
        report.target_images,
        report.seconds
    );
    let metric = if report.task == Task::Bop19 {
        "AR"
    } else {
        "mAP"
    };
    println!("  {:<8} {:>7}   per threshold", "error", metric);
    for e in &report.errors {
        let per: Vec<String> = if e.error == "vsd" {
            // 10 τ x 10 θ: show the mean over τ per θ.
            (0..e.thresholds.len())
                .map(|j| {
                    let v: f64 = (0..e.vsd_taus.len())
                        .map(|i| e.per_threshold[i * e.thresholds.len() + j])
                        .sum::<f64>()
                        / e.vsd_taus.len() as f64;
                    format!("{v:.3}")
                })
                .collect()
        } else {
            e.per_threshold.iter().map(|v| format!("{v:.3}")).collect()
        };
        println!("  {:<8} {:>7.4}   {}", e.error, e.average, per.join(" "));
    }
    for (k, v) in &report.scores {
        println!("  {k} = {v}");
    }
    if let Some(j) = &jitter {
        println!(
            "  jitter over {} frame triples: translation {:.3} mm/frame², rotation {:.3} deg/frame² (the GT's own acceleration: {:.3} mm, {:.3} deg)",
            j.triples, j.translation_mm, j.rotation_deg, j.gt_translation_mm, j.gt_rotation_deg
        );
    }
    if args.per_object {
        for e in &report.errors {
            println!("  {} per object:", e.error);
            for (o, v) in &e.per_object {
                println!(
                    "    obj {o:>3}: {v:.4} ({} targets)",
                    e.targets_per_object.get(o).copied().unwrap_or(0)
                );
            }
            if !e.per_scene.is_empty() {
                println!("  {} per scene:", e.error);
                for (s, v) in &e.per_scene {
                    println!("    scene {s:>4}: {v:.4}");
                }
            }
        }
    }
    for p in written {
        println!("wrote {}", p.display());
    }
    Ok(super::exit::OK)
}
