//! `x0 bench features`: DINOv2 describing crops on the selected engine and on the CPU
//! reference in the same run, against the built-in descriptor on the same crops: ms per crop,
//! and what that makes a bank (its templates) and an image (detections × in-plane crops).

use std::path::PathBuf;
use std::time::Instant;

use serde::Serialize;
use x0_kernels::engine::Engine;

use super::devices::DeviceArgs;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub select: DeviceArgs,
    /// DINOv2 weights (.pth or .safetensors).
    #[arg(long, required_unless_present = "random", conflicts_with = "random")]
    pub weights: Option<PathBuf>,
    /// Random weights of a released size instead (vits14, vitb14, vitl14, vitg14): timing
    /// does not depend on the values, so where the real file is absent (the device check)
    /// this times the same work.
    #[arg(long, value_name = "VARIANT", value_parser = parse_variant)]
    pub random: Option<x0_dino::Variant>,
    /// DINOv2 block whose tokens are used (default: the last).
    #[arg(long)]
    pub layer: Option<usize>,
    /// Where the descriptors sit: patch (stride 14) or shifted (stride 7, four passes).
    #[arg(long, value_enum, default_value_t = x0_dino::Grid::Patch)]
    pub grid: x0_dino::Grid,
    /// Crop edge, pixels (the bank's template size; crops are resampled to it).
    #[arg(long, default_value_t = x0_onboard::bank::BankConfig::default().template_size)]
    pub size: u32,
    /// Crops described per measurement (42: the templates of a level-1 bank).
    #[arg(long, default_value_t = 42)]
    pub crops: usize,
    /// Detections per image, for the per-image figure (each is described at the coarse
    /// stage's in-plane steps).
    #[arg(long, default_value_t = 3)]
    pub detections: usize,
    /// Skip the CPU reference.
    #[arg(long)]
    pub no_cpu: bool,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

fn parse_variant(s: &str) -> Result<x0_dino::Variant, String> {
    x0_dino::Variant::from_name(s)
        .ok_or_else(|| format!("`{s}`: expected vits14, vitb14, vitl14 or vitg14"))
}

#[derive(Serialize)]
struct Row {
    backend: String,
    device: String,
    model: String,
    dim: usize,
    grid: &'static str,
    size: u32,
    batch: usize,
    crops: usize,
    dinov2_ms_per_crop: f64,
    gradient_ms_per_crop: f64,
    /// DINOv2 time / built-in descriptor time on the same crops.
    ratio: f64,
    bank_templates: usize,
    dinov2_ms_per_bank: f64,
    crops_per_image: usize,
    dinov2_ms_per_image: f64,
}

/// Deterministic crops: a textured disc on black, the disc as the mask.
fn crops(n: usize, size: u32) -> Vec<(Vec<f32>, Vec<bool>)> {
    let s = size as usize;
    (0..n)
        .map(|k| {
            let mut rgb = Vec::with_capacity(s * s * 3);
            let mut mask = Vec::with_capacity(s * s);
            for y in 0..s {
                for x in 0..s {
                    let (dx, dy) = (x as f32 - s as f32 / 2.0, y as f32 - s as f32 / 2.0);
                    let on = dx * dx + dy * dy < (0.4 * s as f32).powi(2);
                    mask.push(on);
                    for c in 0..3 {
                        let v = 0.5 + 0.5 * ((x * (c + 1) + y * 3 + k) as f32 * 0.07).sin();
                        rgb.push(if on { v } else { 0.0 });
                    }
                }
            }
            (rgb, mask)
        })
        .collect()
}

fn measure(engine: &Engine, a: &Args) -> anyhow::Result<Row> {
    let w = match (&a.weights, a.random) {
        (Some(p), _) => x0_dino::weights::read(p)?,
        (None, Some(v)) => x0_dino::Weights::random(v, false).expect("a released variant"),
        (None, None) => anyhow::bail!("give --weights FILE or --random VARIANT"),
    };
    let d = x0_dino::Describer::from_weights(w, a.layer, engine)?.with_grid(a.grid);
    let data = crops(a.crops.max(1), a.size);
    let rgbs: Vec<&[f32]> = data.iter().map(|c| c.0.as_slice()).collect();
    let masks: Vec<&[bool]> = data.iter().map(|c| c.1.as_slice()).collect();
    // One batch first: shaders compiled, buffers allocated.
    let warm = x0_dino::extractor::BATCH.min(rgbs.len());
    d.describe_many(&rgbs[..warm], &masks[..warm], a.size, a.size)?;
    let t = Instant::now();
    d.describe_many(&rgbs, &masks, a.size, a.size)?;
    let dino_ms = t.elapsed().as_secs_f64() * 1e3 / rgbs.len() as f64;
    let stride = x0_onboard::bank::BankConfig::default().stride;
    engine.describe(rgbs[0], masks[0], a.size, a.size, stride)?;
    let t = Instant::now();
    for (rgb, mask) in rgbs.iter().zip(&masks) {
        engine.describe(rgb, mask, a.size, a.size, stride)?;
    }
    let grad_ms = t.elapsed().as_secs_f64() * 1e3 / rgbs.len() as f64;
    let templates = x0_onboard::bank::icosphere(1).len();
    let per_image = a.detections
        * x0_localize::coarse::CoarseConfig::default()
            .in_plane_steps
            .max(1);
    Ok(Row {
        backend: engine.info().backend.to_string(),
        device: engine.info().device.clone(),
        model: d.config.name(),
        dim: d.dim(),
        grid: a.grid.as_str(),
        size: a.size,
        batch: x0_dino::extractor::BATCH,
        crops: rgbs.len(),
        dinov2_ms_per_crop: dino_ms,
        gradient_ms_per_crop: grad_ms,
        ratio: dino_ms / grad_ms,
        bank_templates: templates,
        dinov2_ms_per_bank: dino_ms * templates as f64,
        crops_per_image: per_image,
        dinov2_ms_per_image: dino_ms * per_image as f64,
    })
}

pub fn run(a: Args) -> anyhow::Result<u8> {
    x0_kernels::engine::prepare_process_env();
    let engine = Engine::open(&a.select.options())?;
    let mut rows = vec![measure(&engine, &a)?];
    if !a.no_cpu && !matches!(engine, Engine::Cpu(..)) {
        rows.push(measure(
            &Engine::cpu("bench features: the CPU reference"),
            &a,
        )?);
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(0);
    }
    for r in &rows {
        println!(
            "{} ({}): {} (dim {}, {} grid) on {} crops of {} px, batch {}: {:.1} ms/crop, built-in \
             descriptor {:.1} ms/crop ({:.1}x); a bank of {} templates {:.0} ms, an image of {} \
             crops {:.0} ms",
            r.backend,
            r.device,
            r.model,
            r.dim,
            r.grid,
            r.crops,
            r.size,
            r.batch,
            r.dinov2_ms_per_crop,
            r.gradient_ms_per_crop,
            r.ratio,
            r.bank_templates,
            r.dinov2_ms_per_bank,
            r.crops_per_image,
            r.dinov2_ms_per_image
        );
    }
    Ok(0)
}
