use anyhow::Context;
use std::path::PathBuf;
use x0_jobs::bop::gt_results::{Perturbation, results_from_gt};
use x0_jobs::bop::layout::DatasetLayout;
use x0_jobs::bop::results::{ResultFileName, write_results};
use x0_jobs::bop::validate::{ValidateOptions, validate_file};
use x0_jobs::synth::{SynthConfig, generate_dataset};

/// `x0 demo`: the embedded default run.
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
        "1/3 synthetic dataset {}: {} objects [{}], {} test images, {} onboarding images ({:.1} s)",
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
        "2/3 results from the ground truth with noise (2 deg, 3 mm): {} ({} estimates)",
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
        "3/3 x0 validate --dataset {} --targets {}: {} ({} rows, {} problems, max SO(3) distance {:.1e})",
        dataset.display(),
        layout.targets_bop19_path().display(),
        if report.valid { "VALID" } else { "INVALID" },
        report.rows_parsed,
        report.problems.len(),
        worst
    );
    Ok(if report.valid {
        super::exit::OK
    } else {
        super::exit::INVALID
    })
}
