use anyhow::Context;
use std::path::PathBuf;
use x0_synth::{SynthConfig, generate_dataset};

/// `x0 synth`: a BOP-layout dataset from a seed.
#[derive(clap::Args)]
pub struct Args {
    /// Dataset folder to create. Without --like its name is the dataset name (no `_`, `-`, `.`).
    #[arg(long)]
    out: PathBuf,
    /// Mimic a toolkit registry dataset: its name, object ids, test scene ids and image size
    /// (lm, lmo, tless, tudl, tyol, ruapc, icmi, icbin, itodd, hb, hbs, ycbv, hope, hopev2, handal).
    #[arg(long)]
    like: Option<String>,
    /// Number of objects (default 3; with --like, all of the dataset's objects).
    #[arg(long)]
    objects: Option<usize>,
    /// Number of test scenes.
    #[arg(long, default_value_t = 2)]
    scenes: usize,
    /// Images per test scene.
    #[arg(long, default_value_t = 5)]
    images: usize,
    /// Test image size WxH (default 320x240; with --like, the registry size).
    #[arg(long, value_parser = parse_size)]
    size: Option<(u32, u32)>,
    /// Random seed: the same seed gives the same dataset.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Make test scenes smooth camera trajectories (video).
    #[arg(long)]
    video: bool,
    /// Frames per static onboarding side (up, down); dynamic onboarding gets twice as many.
    /// The default, 24, is a capture 3DGS generalises from (48 views); 8 per side leaves
    /// held-out views about 4 dB worse.
    #[arg(long, default_value_t = x0_synth::SynthConfig::default().onboarding_images)]
    onboarding_images: usize,
    /// Onboarding image size WxH (default: the test size, at most 640 wide).
    #[arg(long, value_parser = parse_size)]
    onboarding_size: Option<(u32, u32)>,
    /// Default detections: probability of missing a visible object.
    #[arg(long, default_value_t = 0.05)]
    det_miss: f64,
    /// Default detections: expected false positives per image.
    #[arg(long, default_value_t = 0.3)]
    det_fp: f64,
    /// Default detections: standard deviation of the score noise.
    #[arg(long, default_value_t = 0.1)]
    det_score_noise: f64,
    /// Default detections: largest mask boundary noise in pixels.
    #[arg(long, default_value_t = 1)]
    det_mask_noise: u32,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    json: bool,
}

pub fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("{s:?}: expected WxH, e.g. 640x480"))?;
    let w = w
        .parse()
        .map_err(|_| format!("{s:?}: width is not a number"))?;
    let h = h
        .parse()
        .map_err(|_| format!("{s:?}: height is not a number"))?;
    Ok((w, h))
}

impl Args {
    pub fn config(&self) -> SynthConfig {
        SynthConfig {
            out: self.out.clone(),
            like: self.like.clone(),
            objects: self.objects,
            scenes: self.scenes,
            images: self.images,
            size: self.size,
            seed: self.seed,
            video: self.video,
            onboarding_images: self.onboarding_images,
            onboarding_size: self.onboarding_size,
            det_miss: self.det_miss,
            det_false_positives: self.det_fp,
            det_score_noise: self.det_score_noise,
            det_mask_noise_px: self.det_mask_noise,
            ..SynthConfig::default()
        }
    }
}

pub fn run(args: Args) -> anyhow::Result<u8> {
    let cfg = args.config();
    let pb = super::progress_bar("synth");
    let summary = generate_dataset(&cfg, &pb)
        .with_context(|| format!("x0 synth --out {}", cfg.out.display()))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "wrote {} ({}): {} objects [{}], {} scenes, {} test images {}x{}, {} onboarding images in {:.1} s",
            summary.root.display(),
            summary.name,
            summary.obj_ids.len(),
            summary.object_kinds.join(", "),
            summary.scene_ids.len(),
            summary.test_images,
            summary.image_size.0,
            summary.image_size.1,
            summary.onboarding_images,
            summary.seconds
        );
    }
    Ok(super::exit::OK)
}
