//! `x0 localize`: one test scene's `eval` job outside a run (coarse pose, routing, 3DGS
//! refinement), from the onboarding artifacts of its objects.

use std::path::PathBuf;

use x0_kernels::engine::Engine;
use x0_localize::scene::{EvalConfig, EvalParams, eval_scene};

use super::devices::DeviceArgs;

#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    pub dataset: PathBuf,
    #[arg(long)]
    pub scene: u32,
    #[arg(long, default_value = "test")]
    pub split: String,
    #[arg(long, value_enum, default_value_t = x0_bop::Task::Bop19)]
    pub task: x0_bop::Task,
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
    #[command(flatten)]
    pub eval: EvalConfigArgs,
    #[command(flatten)]
    pub select: DeviceArgs,
}

/// The eval job's settings from the command line (`x0 localize`, and `x0 plan` for every eval
/// job of a run).
#[derive(clap::Args, Clone, Debug, Default)]
pub struct EvalConfigArgs {
    /// Routing: adaptive (Algorithm 1; the default), always (refine all) or never (coarse
    /// only).
    #[arg(long, value_enum)]
    pub route: Option<x0_localize::scene::RoutePolicy>,
    /// The temporal block: auto (the default: on for video scenes, `x0 synth --video`), on or
    /// off.
    #[arg(long, value_enum)]
    pub temporal: Option<x0_localize::temporal::TemporalMode>,
    /// The eval job's settings as JSON (`EvalConfig`: coarse, refine, routing thresholds,
    /// temporal; missing fields take their defaults, unknown ones are refused). --route,
    /// --temporal, --no-depth and --refine-iterations override it where given.
    #[arg(long = "eval-config", alias = "config", value_name = "FILE.json")]
    pub config: Option<PathBuf>,
    /// Ignore the scene's depth images (RGB only: translation from the silhouette's scale).
    #[arg(long)]
    pub no_depth: bool,
    /// Refinement iterations (default 30).
    #[arg(long)]
    pub refine_iterations: Option<usize>,
    #[command(flatten)]
    pub features: super::features::FeatureArgs,
}

impl EvalConfigArgs {
    /// The settings these flags give, or `None` when none was given (the defaults).
    pub fn config(&self) -> anyhow::Result<Option<EvalConfig>> {
        let features = self.features.spec()?;
        let given = self.route.is_some()
            || self.temporal.is_some()
            || self.config.is_some()
            || self.no_depth
            || self.refine_iterations.is_some()
            || features != Default::default();
        if !given {
            return Ok(None);
        }
        let mut cfg: EvalConfig = match &self.config {
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
                EvalConfig::from_json(&text).map_err(|e| {
                    anyhow::anyhow!(
                        "{}: not an eval config ({e}); expected JSON such as \
                         {{\"coarse\": {{\"turn_seeds\": 3}}, \"eps_c\": 0.85}}",
                        p.display()
                    )
                })?
            }
            None => EvalConfig::default(),
        };
        if let Some(r) = self.route {
            cfg.route = r;
        }
        if let Some(n) = self.refine_iterations {
            cfg.refine.iterations = n;
        }
        if let Some(t) = self.temporal {
            cfg.temporal.mode = t;
        }
        if self.no_depth {
            cfg.use_depth = false;
        }
        if features != Default::default() {
            cfg.features = features;
        }
        Ok(Some(cfg))
    }
}

pub fn run(a: Args) -> anyhow::Result<u8> {
    x0_kernels::engine::prepare_process_env();
    let engine = Engine::open(&a.select.options())?;
    let cfg = a.eval.config()?.unwrap_or_default();
    let p = EvalParams {
        dataset: a.dataset.clone(),
        split: a.split.clone(),
        scene_id: a.scene,
        task: a.task,
        detections: a.detections.clone(),
        oracle_masks: a.oracle_masks,
        onboarding: Some(a.onboarding.clone()),
        config: Some(cfg),
    };
    std::fs::create_dir_all(&a.out)?;
    // Drawn on stderr only when it is a terminal (indicatif hides it otherwise).
    let pb = indicatif::ProgressBar::new(0).with_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} images eta {eta}")
            .expect("valid template"),
    );
    let hooks = x0_localize::scene::Hooks {
        cancel: &|| false,
        log: &|l| pb.suspend(|| tracing::info!("{l}")),
        progress: &|done, total| {
            pb.set_length(total as u64);
            pb.set_position(done as u64);
        },
        checkpoints: None,
    };
    let stats = eval_scene(&engine, &p, &a.onboarding, &a.out, &hooks)?;
    pb.finish_and_clear();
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
