//! `x0 localize`: one test scene's `eval` job outside a run (coarse pose, routing, 3DGS
//! refinement), from the onboarding artifacts of its objects.

use std::path::PathBuf;

use x0_jobs::eval::scene::{EvalConfig, EvalParams, eval_scene};
use x0_kernels::engine::Engine;

use super::devices::DeviceArgs;

#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    pub dataset: PathBuf,
    #[arg(long)]
    pub scene: u32,
    #[arg(long, default_value = "test")]
    pub split: String,
    #[arg(long, default_value = "bop19", value_parser = ["bop19", "bop24"])]
    pub task: String,
    /// Folder with obj_XXXXXX/{gaussians.ply,bank.x0fb} (a run's onboarding/ folder).
    #[arg(long)]
    pub onboarding: PathBuf,
    /// Output folder for results.csv, routes.jsonl and stats.json.
    #[arg(long)]
    pub out: PathBuf,
    /// Detections JSON (default: the dataset's default_detections/*-SPLIT.json).
    #[arg(long)]
    pub detections: Option<PathBuf>,
    /// Use the GT visible masks as detections (diagnostics).
    #[arg(long)]
    pub oracle_masks: bool,
    /// Routing: adaptive (Algorithm 1), always (refine all) or never (coarse only).
    #[arg(long, default_value = "adaptive", value_parser = ["adaptive", "always", "never"])]
    pub route: String,
    /// The temporal block: auto (on for video scenes, `x0 synth --video`), on or off.
    #[arg(long, default_value = "auto", value_parser = ["auto", "on", "off"])]
    pub temporal: String,
    /// Refinement iterations.
    #[arg(long, default_value_t = x0_jobs::eval::refine::RefineConfig::default().iterations)]
    pub refine_iterations: usize,
    #[command(flatten)]
    pub select: DeviceArgs,
}

pub fn run(a: Args) -> anyhow::Result<u8> {
    x0_kernels::engine::prepare_process_env();
    let engine = Engine::open(&a.select.options())?;
    let mut cfg = EvalConfig {
        route: a.route.clone(),
        ..Default::default()
    };
    cfg.refine.iterations = a.refine_iterations;
    cfg.temporal.mode = a.temporal.clone();
    let p = EvalParams {
        dataset: a.dataset.clone(),
        split: a.split.clone(),
        scene_id: a.scene,
        task: a.task.clone(),
        detections: a.detections.clone(),
        oracle_masks: a.oracle_masks,
        onboarding: Some(a.onboarding.clone()),
        config: Some(cfg),
    };
    std::fs::create_dir_all(&a.out)?;
    let stats = eval_scene(&engine, &p, &a.onboarding, &a.out, &|| false, &|l| {
        tracing::info!("{l}")
    })?;
    println!(
        "scene {}: {} images, {} detections, {} estimates, routes {:?}, {:.2} s/image on {}; wrote {}",
        a.scene,
        stats.images,
        stats.detections,
        stats.estimates,
        stats.routes,
        stats.seconds_per_image,
        engine.info().backend,
        a.out.join("results.csv").display()
    );
    Ok(0)
}
