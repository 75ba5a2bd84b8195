use anyhow::Context;
use std::path::{Path, PathBuf};
use std::time::Instant;
use x0_results::merge::MergeOptions;
use x0_synth::{SynthConfig, generate_dataset};

/// `x0 demo`: the whole pipeline on the embedded default (synth → plan → run with local
/// workers: onboarding and evaluation → merge → BOP scores → report).
#[derive(clap::Args)]
pub struct Args {
    /// Working folder (created; what an earlier demo left in it is replaced).
    #[arg(long, default_value = "x0-demo")]
    out: PathBuf,
    /// Seed of the synthetic dataset.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Test scenes of the synthetic dataset.
    #[arg(long, default_value_t = SynthConfig::default().scenes)]
    scenes: usize,
    /// Images per test scene.
    #[arg(long, default_value_t = SynthConfig::default().images)]
    images: usize,
    /// Local worker processes.
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// 3DGS training iterations per object (the demo's short fit; `x0 onboard` defaults to
    /// 3000 at full resolution).
    #[arg(long, default_value_t = 1000)]
    onboard_iterations: usize,
    /// Onboarding image downscale for the fit.
    #[arg(long, default_value_t = 2)]
    onboard_downscale: u32,
    /// Compute backend of the workers (auto: a GPU when one is usable, else the CPU reference).
    #[arg(long, default_value = "auto")]
    backend: String,
}

/// Remove what an earlier demo wrote at `path`, refusing anything the demo did not make.
fn clear(path: &Path, marker: &str) -> anyhow::Result<()> {
    if path.join(marker).is_file() {
        std::fs::remove_dir_all(path)
            .with_context(|| format!("removing the previous demo's {}", path.display()))?;
    } else if path.exists() {
        anyhow::bail!(
            "{} exists and was not made by x0 demo; choose another --out",
            path.display()
        );
    }
    Ok(())
}

pub fn run(args: Args) -> anyhow::Result<u8> {
    let t_all = Instant::now();
    let dataset = args.out.join("synth");
    let run = args.out.join("run");
    clear(&dataset, "x0_synth.json")?;
    if let Ok(cfg) = x0_protocol::rundir::RunDir::new(&run).read_config() {
        // The old run's queue database, on this machine's local disk.
        if let Some(dir) = cfg.db_path.parent() {
            let _ = std::fs::remove_dir_all(dir);
        }
    }
    clear(&run, "run.toml")?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;

    let cfg = SynthConfig {
        out: dataset.clone(),
        seed: args.seed,
        scenes: args.scenes,
        images: args.images,
        ..SynthConfig::default()
    };
    let pb = super::progress_bar("synth");
    let s = generate_dataset(&cfg, &pb)?;
    println!(
        "1/5 x0 synth: {} ({} objects [{}], {} test images, {} onboarding images) in {:.1} s",
        dataset.display(),
        s.obj_ids.len(),
        s.object_kinds.join(", "),
        s.test_images,
        s.onboarding_images,
        s.seconds
    );

    // Plan and run with local worker processes: the same binary, as a user would call it.
    let t = Instant::now();
    let db = args.out.join("queue").join("queue.db");
    let status = std::process::Command::new(std::env::current_exe()?)
        .args(["run", "--run"])
        .arg(&run)
        .arg("--dataset")
        .arg(&dataset)
        .arg("--db")
        .arg(&db)
        .args([
            "--onboard-iterations",
            &args.onboard_iterations.to_string(),
            "--onboard-downscale",
            &args.onboard_downscale.to_string(),
            "--workers",
            &args.workers.to_string(),
        ])
        .env("X0_BACKEND", &args.backend)
        .status()
        .context("starting `x0 run`")?;
    println!(
        "2/5 x0 run --workers {}: {} onboard jobs and {} eval jobs in {:.1} s (exit {})",
        args.workers,
        s.obj_ids.len(),
        s.scene_ids.len(),
        t.elapsed().as_secs_f64(),
        status.code().unwrap_or(-1)
    );

    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let merged = rt
        .block_on(x0_results::merge::merge(&run, &MergeOptions::default()))
        .context("x0 merge")?;
    println!(
        "3/5 x0 merge: {} ({} rows, coverage {:.1}%, strictly valid)",
        merged.csv_path.display(),
        merged.rows,
        100.0 * merged.coverage
    );

    let scores = x0_metrics::evaluate(&x0_metrics::EvalOptions::new(
        &merged.csv_path,
        &dataset,
        x0_metrics::Task::Bop19,
    ))?;
    let scores_dir = run.join("scores").join(&scores.result_name);
    x0_metrics::write_report(&scores_dir, &scores)?;
    let get = |k: &str| scores.scores.get(k).copied().unwrap_or(f64::NAN);
    println!(
        "4/5 x0 eval (bop19): AR {:.3} = mean(AR_VSD {:.3}, AR_MSSD {:.3}, AR_MSPD {:.3}); scores in {}",
        get("bop19_average_recall"),
        get("bop19_average_recall_vsd"),
        get("bop19_average_recall_mssd"),
        get("bop19_average_recall_mspd"),
        scores_dir.display()
    );

    let w = rt.block_on(x0_results::report::write(&run, None, None))?;
    println!(
        "5/5 x0 report: {} ({} jobs on {} workers, makespan {:.1} s, {:.2} s per test image)",
        w.html.display(),
        w.report.summary.jobs,
        w.report.summary.workers,
        w.report.summary.makespan_s,
        w.report
            .per_scene
            .iter()
            .map(|s| s.seconds_per_image * s.images as f64)
            .sum::<f64>()
            / w.report.summary.images.max(1) as f64
    );
    println!(
        "demo done in {:.1} s: open {}",
        t_all.elapsed().as_secs_f64(),
        w.html.display()
    );
    Ok(if status.success() {
        super::exit::OK
    } else {
        super::exit::INVALID
    })
}
