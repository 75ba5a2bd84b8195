//! Which dense descriptor a bank is made with and crops are described by: the built-in
//! weight-free one, or DINOv2 from the user's weight file. [`Extractor::open`] reads the choice
//! once per job (a ViT's weights load once, not per crop); [`Extractor::check`] refuses a bank
//! made by another extractor, other weights or another layer.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use x0_kernels::engine::Engine;
use x0_kernels::features::DenseDescriptors;

use crate::bank::{BankError, FeatureBank, FeatureExtractor, GradientColour, Image, describe_each};

/// The descriptor families.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Features {
    /// The built-in weight-free descriptor (oriented gradients and colour).
    #[default]
    Gradient,
    /// DINOv2 patch tokens (needs the weights file).
    Dinov2,
}

impl Features {
    pub fn as_str(self) -> &'static str {
        match self {
            Features::Gradient => "gradient",
            Features::Dinov2 => "dinov2",
        }
    }
}

/// The descriptor choice as a config records it (`run.toml`, the jobs' parameters).
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FeatureSpec {
    pub features: Features,
    /// The DINOv2 weights: the official `dinov2_vit*14*_pretrain.pth` or a Hugging Face
    /// `model.safetensors` (with its `config.json` beside it).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub weights: Option<PathBuf>,
    /// The DINOv2 block whose tokens are used (1-based; default: the last).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub layer: Option<usize>,
}

impl FeatureSpec {
    /// The choice checked for consistency: DINOv2 needs weights, the built-in descriptor takes
    /// neither weights nor a layer.
    pub fn validate(&self) -> Result<(), String> {
        match (self.features, &self.weights, self.layer) {
            (Features::Dinov2, None, _) => Err(
                "--features dinov2 needs --weights FILE (dinov2_vits14_pretrain.pth or a \
                 Hugging Face model.safetensors; see the README's \"Learned features\")"
                    .into(),
            ),
            (Features::Gradient, Some(w), _) => Err(format!(
                "--weights {} is for --features dinov2; the built-in descriptor has none",
                w.display()
            )),
            (Features::Gradient, None, Some(_)) => Err("--layer is for --features dinov2".into()),
            _ => Ok(()),
        }
    }
}

/// An opened extractor for one job.
pub enum Extractor<'e> {
    Gradient(&'e Engine),
    Dinov2(DinoV2),
}

/// DINOv2 as a [`FeatureExtractor`].
pub struct DinoV2(pub x0_dino::Describer);

impl FeatureExtractor for DinoV2 {
    fn name(&self) -> String {
        self.0.name()
    }
    fn dim(&self) -> usize {
        self.0.dim()
    }
    fn stride(&self) -> u32 {
        x0_dino::config::PATCH as u32
    }
    fn describe(&self, image: &Image, mask: &[bool]) -> Result<DenseDescriptors, BankError> {
        self.0
            .describe(image.rgb, mask, image.width, image.height)
            .map_err(|e| BankError::Extract(e.to_string()))
    }
    /// Batched through the network ([`x0_dino::extractor::BATCH`] per pass) where the images
    /// share a size, as a bank's templates and a detection's crops do.
    fn describe_many(
        &self,
        images: &[Image],
        masks: &[&[bool]],
    ) -> Result<Vec<DenseDescriptors>, BankError> {
        let Some(first) = images.first() else {
            return Ok(vec![]);
        };
        if images
            .iter()
            .any(|i| (i.width, i.height) != (first.width, first.height))
        {
            return describe_each(self, images, masks);
        }
        let rgbs: Vec<&[f32]> = images.iter().map(|i| i.rgb).collect();
        self.0
            .describe_many(&rgbs, masks, first.width, first.height)
            .map_err(|e| BankError::Extract(e.to_string()))
    }
}

/// The extractor of one bank's stride (the built-in one) or the loaded ViT.
pub enum ExtractorRef<'a> {
    Gradient(GradientColour<'a>),
    Dinov2(&'a DinoV2),
}

impl FeatureExtractor for ExtractorRef<'_> {
    fn name(&self) -> String {
        self.inner().name()
    }
    fn dim(&self) -> usize {
        self.inner().dim()
    }
    fn stride(&self) -> u32 {
        self.inner().stride()
    }
    fn describe(&self, image: &Image, mask: &[bool]) -> Result<DenseDescriptors, BankError> {
        self.inner().describe(image, mask)
    }
    fn describe_many(
        &self,
        images: &[Image],
        masks: &[&[bool]],
    ) -> Result<Vec<DenseDescriptors>, BankError> {
        self.inner().describe_many(images, masks)
    }
}

impl ExtractorRef<'_> {
    fn inner(&self) -> &dyn FeatureExtractor {
        match self {
            ExtractorRef::Gradient(g) => g,
            ExtractorRef::Dinov2(d) => *d,
        }
    }
}

impl<'e> Extractor<'e> {
    /// Opens the extractor `spec` names on `engine` (DINOv2: its weights loaded onto the
    /// engine's device).
    pub fn open(spec: &FeatureSpec, engine: &'e Engine) -> Result<Self, BankError> {
        spec.validate().map_err(BankError::Extract)?;
        match (&spec.features, &spec.weights) {
            (Features::Dinov2, Some(w)) => {
                let d = x0_dino::Describer::open(w, spec.layer, engine)
                    .map_err(|e| BankError::Extract(e.to_string()))?;
                tracing::info!(model = %d.config.name(), layer = d.layer, dim = d.dim(), "DINOv2 loaded");
                Ok(Extractor::Dinov2(DinoV2(d)))
            }
            _ => Ok(Extractor::Gradient(engine)),
        }
    }

    /// The extractor to build or search a bank with: the built-in one at `stride`, or the
    /// ViT (whose stride is its patch).
    pub fn at_stride(&self, stride: u32) -> ExtractorRef<'_> {
        match self {
            Extractor::Gradient(engine) => {
                ExtractorRef::Gradient(GradientColour { engine, stride })
            }
            Extractor::Dinov2(d) => ExtractorRef::Dinov2(d),
        }
    }

    /// The name the banks of this extractor carry (the built-in one: without its stride).
    pub fn name(&self) -> String {
        match self {
            Extractor::Gradient(_) => GradientColour::NAME.to_string(),
            Extractor::Dinov2(d) => d.name(),
        }
    }

    /// `bank` was made by this extractor (the built-in one: at any stride), else an error
    /// that says which extractor made it.
    pub fn check(&self, bank: &FeatureBank) -> Result<(), BankError> {
        let ok = match self {
            Extractor::Gradient(_) => bank
                .extractor
                .strip_prefix(GradientColour::NAME)
                .is_some_and(|rest| rest.starts_with('/')),
            Extractor::Dinov2(d) => bank.extractor == d.name(),
        };
        if ok {
            return Ok(());
        }
        Err(BankError::OtherExtractor {
            obj_id: bank.obj_id,
            bank: bank.extractor.clone(),
            ours: self.name(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_spec_is_checked_for_its_weights_and_layer() {
        let spec = |features, weights: Option<&str>, layer| FeatureSpec {
            features,
            weights: weights.map(PathBuf::from),
            layer,
        };
        assert!(spec(Features::Gradient, None, None).validate().is_ok());
        assert!(
            spec(Features::Dinov2, Some("w.pth"), Some(9))
                .validate()
                .is_ok()
        );
        let e = spec(Features::Dinov2, None, None).validate().unwrap_err();
        assert!(e.contains("--weights"), "{e}");
        let e = spec(Features::Gradient, Some("w.pth"), None)
            .validate()
            .unwrap_err();
        assert!(e.contains("w.pth"), "{e}");
        assert!(spec(Features::Gradient, None, Some(3)).validate().is_err());
    }

    #[test]
    fn a_spec_refuses_unknown_keys() {
        let e = serde_json::from_str::<FeatureSpec>(r#"{"features":"dinov2","weight":"w"}"#)
            .unwrap_err();
        assert!(e.to_string().contains("weight"), "{e}");
        let s: FeatureSpec =
            serde_json::from_str(r#"{"features":"dinov2","weights":"w"}"#).unwrap();
        assert_eq!(s.features, Features::Dinov2);
    }
}
