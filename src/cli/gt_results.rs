use anyhow::Context;
use std::path::PathBuf;
use x0_bop::gt_results::{Perturbation, results_from_gt};
use x0_bop::layout::DatasetLayout;
use x0_bop::results::{ResultFileName, write_results};

/// `x0 gt-results`: a results CSV from the ground truth.
#[derive(clap::Args)]
pub struct Args {
    /// Dataset root.
    #[arg(long)]
    dataset: PathBuf,
    /// Split folder.
    #[arg(long, default_value = "test")]
    split: String,
    /// Targets file (default: the dataset's test_targets_bop19.json).
    #[arg(long)]
    targets: Option<PathBuf>,
    /// Method name in the output file name (no `_`).
    #[arg(long, default_value = "x0gt")]
    method: String,
    /// Output file (default: METHOD_DATASET-SPLIT.csv in the current folder).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Rotation noise, degrees (standard deviation about a random axis).
    #[arg(long, default_value_t = 0.0)]
    rot_noise_deg: f64,
    /// Translation noise, mm (standard deviation per axis).
    #[arg(long, default_value_t = 0.0)]
    t_noise_mm: f64,
    /// Seed of the noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Time per image written on every row (seconds; -1 = unknown).
    #[arg(long, default_value_t = -1.0, allow_negative_numbers = true)]
    time: f64,
}

pub fn run(args: Args) -> anyhow::Result<u8> {
    let layout = DatasetLayout::new(&args.dataset);
    let targets = args
        .targets
        .clone()
        .unwrap_or_else(|| layout.targets_bop19_path());
    let noise = Perturbation {
        rot_deg: args.rot_noise_deg,
        trans_mm: args.t_noise_mm,
        seed: args.seed,
    };
    let rows = results_from_gt(&args.dataset, &args.split, &targets, &noise, args.time)?;
    let out = args.out.clone().unwrap_or_else(|| {
        PathBuf::from(ResultFileName::format(
            &args.method,
            &layout.name(),
            &args.split,
            None,
        ))
    });
    write_results(&out, &rows).with_context(|| format!("writing {}", out.display()))?;
    println!("wrote {} ({} estimates)", out.display(), rows.len());
    Ok(super::exit::OK)
}
