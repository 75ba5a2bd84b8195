//! `--features gradient|dinov2 --weights FILE --layer N --grid patch|shifted --pca K`: the
//! descriptor of templates and crops, shared by `x0 plan`, `x0 onboard`, `x0 bank` and
//! `x0 localize`.

use std::path::PathBuf;

use anyhow::Context;
use x0_onboard::features::{FeatureSpec, Features, Grid};

#[derive(clap::Args, Clone, Debug, Default)]
pub struct FeatureArgs {
    /// Dense descriptor of templates and crops: gradient (built in, weight-free) or dinov2
    /// (DINOv2 patch tokens; needs --weights). Evaluation refuses a bank made with another.
    #[arg(long, value_enum, default_value_t = Features::Gradient)]
    pub features: Features,
    /// DINOv2 weights downloaded once: the official dinov2_vit{s,b,l,g}14[_reg4]_pretrain.pth,
    /// or a Hugging Face facebook/dinov2-* model.safetensors with its config.json beside it.
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// DINOv2 block whose patch tokens are used (1-based; default: the last).
    #[arg(long, value_name = "N")]
    pub layer: Option<usize>,
    /// Where DINOv2's descriptors sit: patch (one per 14 × 14 patch) or shifted (stride 7 from
    /// four passes shifted by half a patch: 4× the correspondences, 4× the network's work).
    #[arg(long, value_enum, default_value_t = Grid::Patch)]
    pub grid: Grid,
    /// Reduce DINOv2's tokens to K principal components, fitted on each object's templates and
    /// stored in its bank (crops are projected with the bank's own); default: the full width.
    #[arg(long, value_name = "K")]
    pub pca: Option<usize>,
}

impl FeatureArgs {
    /// The typed choice, the weights' path made absolute (jobs run elsewhere) and checked.
    pub fn spec(&self) -> anyhow::Result<FeatureSpec> {
        let weights = match &self.weights {
            Some(w) => Some(w.canonicalize().with_context(|| {
                format!(
                    "--weights {}: expected a DINOv2 weight file (.pth or .safetensors)",
                    w.display()
                )
            })?),
            None => None,
        };
        let spec = FeatureSpec {
            features: self.features,
            weights,
            layer: self.layer,
            grid: self.grid,
            pca: self.pca,
        };
        spec.validate().map_err(anyhow::Error::msg)?;
        Ok(spec)
    }
}
