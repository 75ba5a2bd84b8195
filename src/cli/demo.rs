use anyhow::Context;
use std::path::PathBuf;
use x0_jobs::bop::gt_results::{Perturbation, results_from_gt};
use x0_jobs::bop::layout::DatasetLayout;
use x0_jobs::bop::results::{ResultFileName, write_results};
use x0_jobs::bop::validate::{ValidateOptions, validate_file};
use x0_jobs::synth::{SynthConfig, generate_dataset};

/// `x0 demo`: the embedded default run (synth → results → validate → eval).
#[derive(clap::Args)]
pub struct Args {
    /// Working folder (created; a dataset from an earlier demo in it is regenerated).
    #[arg(long, default_value = "x0-demo")]
    out: PathBuf,
    /// Seed of the synthetic dataset.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

pub fn run(args: Args) -> anyhow::Result<u8> {
    let dataset = args.out.join("synth");
    if dataset.join("x0_synth.json").is_file() {
        std::fs::remove_dir_all(&dataset)
            .with_context(|| format!("removing the previous demo dataset {}", dataset.display()))?;
    } else if dataset.exists() {
        anyhow::bail!(
            "{} exists and was not made by x0 synth; choose another --out",
            dataset.display()
        );
    }
    let cfg = SynthConfig {
        out: dataset.clone(),
        seed: args.seed,
        ..SynthConfig::default()
    };
    let pb = super::progress_bar("synth");
    let s = generate_dataset(&cfg, &pb)?;
    println!(
        "1/4 synthetic dataset {}: {} objects [{}], {} test images, {} onboarding images ({:.1} s)",
        dataset.display(),
        s.obj_ids.len(),
        s.object_kinds.join(", "),
        s.test_images,
        s.onboarding_images,
        s.seconds
    );
    let layout = DatasetLayout::new(&dataset);
    let rows = results_from_gt(
        &dataset,
        "test",
        &layout.targets_bop19_path(),
        &Perturbation {
            rot_deg: 2.0,
            trans_mm: 3.0,
            seed: args.seed,
        },
        0.1,
    )?;
    let results = args
        .out
        .join(ResultFileName::format("x0gt", &s.name, "test", None));
    write_results(&results, &rows)?;
    println!(
        "2/4 results from the ground truth with noise (2 deg, 3 mm): {} ({} estimates)",
        results.display(),
        rows.len()
    );
    let report = validate_file(
        &results,
        &ValidateOptions {
            dataset: Some(dataset.clone()),
            targets: Some(layout.targets_bop19_path()),
            ..ValidateOptions::default()
        },
    )?;
    let worst = report
        .worst_rotation()
        .map(|w| w.so3_distance)
        .unwrap_or(0.0);
    println!(
        "3/4 x0 validate --dataset {} --targets {}: {} ({} rows, {} errors, {} warnings, max SO(3) distance {:.1e})",
        dataset.display(),
        layout.targets_bop19_path().display(),
        if report.valid { "VALID" } else { "INVALID" },
        report.rows_parsed,
        report.errors().count(),
        report.problems.len() - report.errors().count(),
        worst
    );
    if !report.valid {
        return Ok(super::exit::INVALID);
    }
    let scores = x0_jobs::metrics::evaluate(&x0_jobs::metrics::EvalOptions {
        results: results.clone(),
        dataset: dataset.clone(),
        split: None,
        targets: None,
        task: x0_jobs::metrics::Task::Bop19,
        errors: None,
        vsd_delta: None,
    })?;
    let out = args.out.join("scores").join(&scores.result_name);
    x0_jobs::metrics::write_report(&out, &scores)?;
    let get = |k: &str| scores.scores.get(k).copied().unwrap_or(f64::NAN);
    println!(
        "4/4 x0 eval (bop19): AR {:.3} = mean(AR_VSD {:.3}, AR_MSSD {:.3}, AR_MSPD {:.3}); scores in {}",
        get("bop19_average_recall"),
        get("bop19_average_recall_vsd"),
        get("bop19_average_recall_mssd"),
        get("bop19_average_recall_mspd"),
        out.display()
    );
    Ok(super::exit::OK)
}
