//! `x0 onboard`: fit one object's 3DGS model outside a run (the `onboard` job does the same
//! inside one).

use std::path::PathBuf;

use indicatif::{ProgressBar, ProgressStyle};
use x0_bop::layout::DatasetLayout;
use x0_kernels::engine::Engine;
use x0_onboard::OnboardConfig;
use x0_onboard::fit::FitConfig;

use super::devices::DeviceArgs;

#[derive(clap::Args)]
pub struct Args {
    /// BOP dataset folder with onboarding_static/obj_XXXXXX_{up,down}/ or
    /// onboarding_dynamic/obj_XXXXXX/.
    #[arg(long)]
    pub dataset: PathBuf,
    /// `static` (given poses, no COLMAP), `dynamic` (poses recovered with COLMAP; needs
    /// depth for the metric scale) or `auto` (static where the dataset has it).
    #[arg(long, value_enum, default_value_t = x0_jobs::plan::OnboardingChoice::Auto)]
    pub source: x0_jobs::plan::OnboardingChoice,
    /// Dynamic: COLMAP's matcher, `sequential` (video neighbours), `exhaustive` (all pairs,
    /// closes the loop of a full turn) or `auto` (exhaustive up to 120 frames).
    #[arg(long, value_enum, default_value_t = x0_onboard::sfm::Matcher::Auto)]
    pub matcher: x0_onboard::sfm::Matcher,
    /// Dynamic: wall-clock limit of each COLMAP stage, seconds.
    #[arg(long, default_value_t = 1800.0)]
    pub colmap_timeout: f64,
    /// Object id.
    #[arg(long)]
    pub obj: u32,
    /// Output folder for gaussians.ply, train.json, bank.x0fb and bank.json (dynamic: also sfm.json, poses.json and
    /// sfm/ with COLMAP's log and model).
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = FitConfig::default().iterations)]
    pub iterations: usize,
    /// Train on images downscaled by this factor.
    #[arg(long, default_value_t = 1)]
    pub downscale: u32,
    #[arg(long, default_value_t = 3)]
    pub sh_degree: u32,
    /// Hold out every k-th view for the PSNR/SSIM report.
    #[arg(long, default_value_t = 8)]
    pub holdout_every: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// `per-view`: learn each training view's exposure and white balance (a gain per colour
    /// channel) with the model, for cameras with automatic exposure; `off` (the default):
    /// compare every render as it is (with a light that moves with the camera, per-view
    /// gains also take up its shading).
    #[arg(long, value_enum, default_value_t = x0_onboard::fit::ExposureMode::default())]
    pub exposure: x0_onboard::fit::ExposureMode,
    /// The feature bank's template edge, pixels (a DINOv2 bank wants 224 or more: 16 × 16
    /// patches).
    #[arg(long, value_name = "PX", default_value_t = x0_onboard::bank::BankConfig::default().template_size)]
    pub template_size: u32,
    #[command(flatten)]
    pub features: super::features::FeatureArgs,
    #[command(flatten)]
    pub select: DeviceArgs,
}

pub fn run(a: Args) -> anyhow::Result<u8> {
    x0_kernels::engine::prepare_process_env();
    let engine = Engine::open(&a.select.options())?;
    let cfg = OnboardConfig {
        fit: FitConfig {
            iterations: a.iterations,
            downscale: a.downscale,
            sh_degree: a.sh_degree,
            holdout_every: a.holdout_every,
            seed: a.seed,
            exposure: a.exposure,
            ..Default::default()
        },
        sfm: x0_onboard::sfm::SfmConfig {
            matcher: a.matcher,
            stage_timeout_s: a.colmap_timeout,
            ..Default::default()
        },
        bank: x0_onboard::bank::BankConfig {
            features: a.features.spec()?,
            template_size: a.template_size,
            ..Default::default()
        },
    };
    std::fs::create_dir_all(&a.out)?;
    let pb = ProgressBar::new(cfg.fit.iterations as u64).with_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} iterations {per_sec} eta {eta}")
            .expect("valid template"),
    );
    let layout = DatasetLayout::new(&a.dataset);
    let source = a.source.resolve(&layout, a.obj)?;
    let mut on_iteration = |it: usize| {
        pb.set_position(it as u64);
        true
    };
    let hooks = x0_onboard::Hooks::progress(&mut on_iteration);
    let r = if source == x0_onboard::OnboardSource::Dynamic {
        pb.set_message("COLMAP");
        let r = x0_onboard::onboard_dynamic(&engine, &layout, a.obj, &cfg, &a.out, hooks)?;
        let s = r.sfm.as_ref().expect("dynamic onboarding reports its SfM");
        pb.suspend(|| {
            println!(
                "object {}: COLMAP registered {} of {} frames ({} points, {:.2} px), scale {:.4} mm/unit (relative spread {:.3})",
                a.obj, s.registered, s.frames, s.points, s.mean_reprojection_px, s.scale_mm_per_unit, s.scale_rel_mad
            )
        });
        r
    } else {
        x0_onboard::onboard_static(&engine, &layout, a.obj, &cfg, &a.out, hooks)?
    };
    pb.finish_and_clear();
    let report = &r.fit;
    println!(
        "object {}: {} -> {} Gaussians, held-out PSNR {:.2} dB ({:.2} dB at each view's exposure), SSIM {:.4} ({} train / {} held-out views), {:.1} it/s on {} {}; wrote {}",
        a.obj,
        report.gaussians_initial,
        report.gaussians_final,
        report.heldout_psnr,
        report.heldout_psnr_gain_aligned,
        report.heldout_ssim,
        report.views_train,
        report.views_heldout,
        report.iterations_per_s,
        engine.info().backend,
        engine.info().device,
        a.out.join("gaussians.ply").display()
    );
    println!(
        "object {}: feature bank of {} templates, {} patches ({}), NLL median {:.1}; wrote {}",
        a.obj,
        r.bank.templates,
        r.bank.patches,
        r.bank.extractor,
        r.bank.nll_quantiles[0],
        a.out.join("bank.x0fb").display()
    );
    Ok(0)
}
