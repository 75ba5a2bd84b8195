//! `x0 bank`: (re)build an object's feature bank from a fitted `gaussians.ply` (another
//! stride, template size or viewpoint density, without refitting).

use std::path::PathBuf;

use x0_kernels::engine::Engine;
use x0_onboard::bank::{BankConfig, build};
use x0_onboard::features::Extractor;

use super::devices::DeviceArgs;

#[derive(clap::Args)]
pub struct Args {
    /// The fitted model (standard 3DGS PLY).
    #[arg(long)]
    pub model: PathBuf,
    #[arg(long)]
    pub obj: u32,
    /// Output bank file (conventionally bank.x0fb next to the model).
    #[arg(long)]
    pub out: PathBuf,
    /// Icosphere level: 1 → 42 viewpoints, 2 → 162.
    #[arg(long, default_value_t = BankConfig::default().icosphere_level)]
    pub level: u32,
    /// Template edge, pixels.
    #[arg(long, default_value_t = BankConfig::default().template_size)]
    pub size: u32,
    /// Descriptor stride, pixels (the built-in descriptor; DINOv2's is its patch, 14).
    #[arg(long, default_value_t = BankConfig::default().stride)]
    pub stride: u32,
    #[command(flatten)]
    pub features: super::features::FeatureArgs,
    #[command(flatten)]
    pub select: DeviceArgs,
}

pub fn run(a: Args) -> anyhow::Result<u8> {
    x0_kernels::engine::prepare_process_env();
    let engine = Engine::open(&a.select.options())?;
    let g = x0_onboard::gsply::read(&a.model)?;
    let cfg = BankConfig {
        icosphere_level: a.level,
        template_size: a.size,
        stride: a.stride,
        features: a.features.spec()?,
        ..Default::default()
    };
    let ex = Extractor::open(&cfg.features, &engine)?;
    let b = build(&engine, &g, a.obj, &cfg, &ex.at_stride(a.stride))?;
    b.write(&a.out)?;
    println!(
        "object {}: {} templates, {} patches ({}), NLL median {:.1}; wrote {}",
        a.obj,
        b.templates.len(),
        b.len(),
        b.extractor,
        b.nll_quantiles[0],
        a.out.display()
    );
    Ok(0)
}
