//! `x0 bench onboard`: static onboarding of one object on the GPU backend and on the CPU
//! reference in the same run: time per object, iterations/s, Gaussians and held-out PSNR.

use std::path::PathBuf;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use x0_bop::layout::DatasetLayout;
use x0_kernels::engine::Engine;
use x0_onboard::OnboardConfig;
use x0_onboard::fit::FitConfig;

use super::devices::DeviceArgs;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub select: DeviceArgs,
    /// Dataset with static onboarding (default: a fresh `x0 synth` dataset, seed 0, in a
    /// temporary folder).
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    #[arg(long, default_value_t = 1)]
    pub obj: u32,
    /// Training iterations (default: the onboarding default).
    #[arg(long, default_value_t = FitConfig::default().iterations)]
    pub iterations: usize,
    #[arg(long, default_value_t = 1)]
    pub downscale: u32,
    /// Skip the CPU reference (for long GPU-only runs).
    #[arg(long)]
    pub no_cpu: bool,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct Row {
    backend: String,
    device: String,
    seconds: f64,
    train_seconds: f64,
    iterations_per_s: f64,
    gaussians: usize,
    heldout_psnr: f64,
    bank_seconds: f64,
}

#[derive(Serialize)]
struct Report {
    dataset: PathBuf,
    obj: u32,
    iterations: usize,
    downscale: u32,
    rows: Vec<Row>,
    /// CPU reference seconds / GPU seconds, when both ran.
    speedup: Option<f64>,
}

fn one(engine: &Engine, layout: &DatasetLayout, a: &Args) -> anyhow::Result<Row> {
    let cfg = OnboardConfig {
        fit: FitConfig {
            iterations: a.iterations,
            downscale: a.downscale,
            ..Default::default()
        },
        ..Default::default()
    };
    let out = tempfile::tempdir()?;
    let pb = ProgressBar::new(a.iterations as u64).with_style(
        ProgressStyle::with_template("{msg} {bar:30} {pos}/{len} {per_sec} eta {eta}")
            .expect("valid template"),
    );
    pb.set_message(engine.info().backend.to_string());
    let t = Instant::now();
    let r = x0_onboard::onboard_static(
        engine,
        layout,
        a.obj,
        &cfg,
        out.path(),
        x0_onboard::Hooks::progress(&mut |i| {
            pb.set_position(i as u64);
            true
        }),
    )?;
    pb.finish_and_clear();
    Ok(Row {
        backend: engine.info().backend.to_string(),
        device: engine.info().device.clone(),
        seconds: t.elapsed().as_secs_f64(),
        train_seconds: r.fit.stage_ms.get("train").copied().unwrap_or(0.0) / 1e3,
        iterations_per_s: r.fit.iterations_per_s,
        gaussians: r.fit.gaussians_final,
        heldout_psnr: r.fit.heldout_psnr,
        bank_seconds: r.bank.ms / 1e3,
    })
}

pub fn run(a: Args) -> anyhow::Result<u8> {
    let engine = Engine::open(&a.select.options())?;
    let tmp = tempfile::tempdir()?;
    let dataset = match &a.dataset {
        Some(d) => d.clone(),
        None => {
            let root = tmp.path().join("benchonboard");
            let cfg = x0_synth::SynthConfig {
                out: root.clone(),
                objects: Some(a.obj.max(1) as usize),
                ..Default::default()
            };
            x0_synth::generate_dataset(&cfg, &ProgressBar::hidden())?;
            root
        }
    };
    let layout = DatasetLayout::new(&dataset);
    let mut rows = Vec::new();
    if !matches!(engine, Engine::Cpu(..)) {
        rows.push(one(&engine, &layout, &a)?);
    }
    if !a.no_cpu {
        rows.push(one(&Engine::cpu("benchmark baseline"), &layout, &a)?);
    }
    let speedup = match rows.as_slice() {
        [gpu, cpu] => Some(cpu.seconds / gpu.seconds),
        _ => None,
    };
    let report = Report {
        dataset,
        obj: a.obj,
        iterations: a.iterations,
        downscale: a.downscale,
        rows,
        speedup,
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(0);
    }
    println!(
        "onboarding object {} of {} ({} iterations, downscale {}):",
        report.obj,
        report.dataset.display(),
        report.iterations,
        report.downscale
    );
    println!(
        "{:<8} {:>9} {:>9} {:>7} {:>10} {:>9} {:>7}  device",
        "backend", "total s", "train s", "it/s", "Gaussians", "PSNR dB", "bank s"
    );
    for r in &report.rows {
        println!(
            "{:<8} {:>9.1} {:>9.1} {:>7.2} {:>10} {:>9.2} {:>7.2}  {}",
            r.backend,
            r.seconds,
            r.train_seconds,
            r.iterations_per_s,
            r.gaussians,
            r.heldout_psnr,
            r.bank_seconds,
            r.device
        );
    }
    if let Some(s) = report.speedup {
        println!("speedup (CPU reference time / GPU time): {s:.2}x");
    }
    Ok(0)
}
