//! Which dense descriptor a bank is made with and crops are described by: the built-in
//! weight-free one, or DINOv2 from the user's weight file. [`Extractor::open`] reads the choice
//! once per job (a ViT's weights load once, not per crop); [`Extractor::check`] refuses a bank
//! made by another extractor, other weights, layer, grid or PCA width. A bank fitted with a
//! PCA ([`crate::pca`]) carries it, and [`Extractor::for_bank`] projects crops with it.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use x0_kernels::engine::Engine;
use x0_kernels::features::DenseDescriptors;

pub use x0_dino::Grid;

use crate::bank::{BankError, FeatureBank, FeatureExtractor, GradientColour, Image, describe_each};
use crate::pca::Pca;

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
    /// Where DINOv2's descriptors sit: one per patch (stride 14) or on the shifted grid
    /// (stride 7, four passes).
    #[serde(skip_serializing_if = "is_default")]
    pub grid: Grid,
    /// DINOv2's tokens reduced to this many principal components, fitted on each object's
    /// templates and stored in its bank (default: the full width).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pca: Option<usize>,
}

fn is_default<T: Default + PartialEq>(v: &T) -> bool {
    *v == T::default()
}

impl FeatureSpec {
    /// The choice checked for consistency: DINOv2 needs weights, the built-in descriptor takes
    /// neither weights, a layer, a grid nor a PCA.
    pub fn validate(&self) -> Result<(), String> {
        if self.features == Features::Gradient && self.grid != Grid::Patch {
            return Err("--grid is for --features dinov2".into());
        }
        match (self.features, self.pca) {
            (Features::Gradient, Some(_)) => return Err("--pca is for --features dinov2".into()),
            (_, Some(0)) => return Err("--pca 0: expected a width of at least 1".into()),
            _ => {}
        }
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

/// DINOv2 as a [`FeatureExtractor`] (the network's full width; a bank's PCA is applied by
/// [`bank::build`](crate::bank::build) and [`Extractor::for_bank`]).
pub struct DinoV2 {
    pub describer: x0_dino::Describer,
    /// The PCA width its banks are fitted with, part of their name.
    pub pca: Option<usize>,
}

impl FeatureExtractor for DinoV2 {
    /// `dinov2-vits14/layer12[/grid7][/pca64]/sha256:…`.
    fn name(&self) -> String {
        let pca = self.pca.map(|k| format!("/pca{k}")).unwrap_or_default();
        let d = &self.describer;
        format!("{}{pca}/sha256:{}", d.label(), d.sha256)
    }
    fn dim(&self) -> usize {
        self.describer.dim()
    }
    fn stride(&self) -> u32 {
        self.describer.stride()
    }
    fn describe(&self, image: &Image, mask: &[bool]) -> Result<DenseDescriptors, BankError> {
        self.describer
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
        self.describer
            .describe_many(&rgbs, masks, first.width, first.height)
            .map_err(|e| BankError::Extract(e.to_string()))
    }
}

/// The extractor of one bank's stride (the built-in one) or the loaded ViT, with the bank's
/// PCA where it has one.
pub struct ExtractorRef<'a> {
    inner: Inner<'a>,
    pca: Option<&'a Pca>,
}

enum Inner<'a> {
    Gradient(GradientColour<'a>),
    Dinov2(&'a DinoV2),
}

impl FeatureExtractor for ExtractorRef<'_> {
    fn name(&self) -> String {
        self.inner().name()
    }
    fn dim(&self) -> usize {
        self.pca.map_or_else(|| self.inner().dim(), Pca::k)
    }
    fn stride(&self) -> u32 {
        self.inner().stride()
    }
    fn describe(&self, image: &Image, mask: &[bool]) -> Result<DenseDescriptors, BankError> {
        Ok(self
            .projected(vec![self.inner().describe(image, mask)?])
            .remove(0))
    }
    fn describe_many(
        &self,
        images: &[Image],
        masks: &[&[bool]],
    ) -> Result<Vec<DenseDescriptors>, BankError> {
        Ok(self.projected(self.inner().describe_many(images, masks)?))
    }
}

impl ExtractorRef<'_> {
    fn inner(&self) -> &dyn FeatureExtractor {
        match &self.inner {
            Inner::Gradient(g) => g,
            Inner::Dinov2(d) => *d,
        }
    }

    /// Descriptors of the full width, projected with the bank's PCA where it has one.
    pub fn projected(&self, d: Vec<DenseDescriptors>) -> Vec<DenseDescriptors> {
        match self.pca {
            Some(p) => d.iter().map(|d| p.project(d)).collect(),
            None => d,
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
                    .map_err(|e| BankError::Extract(e.to_string()))?
                    .with_grid(spec.grid);
                if let Some(k) = spec.pca.filter(|&k| k > d.dim()) {
                    return Err(BankError::Extract(format!(
                        "--pca {k}: this {} is {} wide; expected 1 to {}",
                        d.config.name(),
                        d.dim(),
                        d.dim()
                    )));
                }
                tracing::info!(model = %d.config.name(), layer = d.layer, dim = d.dim(), grid = ?d.grid, pca = ?spec.pca, "DINOv2 loaded");
                Ok(Extractor::Dinov2(DinoV2 {
                    describer: d,
                    pca: spec.pca,
                }))
            }
            _ => Ok(Extractor::Gradient(engine)),
        }
    }

    /// The extractor to build a bank with: the built-in one at `stride`, or the ViT (whose
    /// stride is its grid's), at its full width.
    pub fn at_stride(&self, stride: u32) -> ExtractorRef<'_> {
        let inner = match self {
            Extractor::Gradient(engine) => Inner::Gradient(GradientColour { engine, stride }),
            Extractor::Dinov2(d) => Inner::Dinov2(d),
        };
        ExtractorRef { inner, pca: None }
    }

    /// The extractor to describe crops against `bank` with: at its stride, projected with its
    /// PCA where it has one.
    pub fn for_bank<'a>(&'a self, bank: &'a FeatureBank) -> ExtractorRef<'a> {
        ExtractorRef {
            pca: bank.pca.as_ref(),
            ..self.at_stride(bank.stride)
        }
    }

    /// Images per call that fill its work: DINOv2's forward pass; the built-in descriptor
    /// describes one image at a time.
    pub fn batch(&self) -> usize {
        match self {
            Extractor::Gradient(_) => 1,
            Extractor::Dinov2(_) => x0_dino::extractor::BATCH,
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
            ..Default::default()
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
        let with = |grid, pca| FeatureSpec {
            grid,
            pca,
            ..spec(Features::Gradient, None, None)
        };
        let e = with(Grid::Shifted, None).validate().unwrap_err();
        assert!(e.contains("--grid"), "{e}");
        let e = with(Grid::Patch, Some(64)).validate().unwrap_err();
        assert!(e.contains("--pca"), "{e}");
        let dino = |pca| FeatureSpec {
            pca,
            grid: Grid::Shifted,
            ..spec(Features::Dinov2, Some("w.pth"), None)
        };
        assert!(dino(Some(64)).validate().is_ok());
        assert!(dino(Some(0)).validate().is_err());
    }

    #[test]
    fn a_spec_refuses_unknown_keys() {
        let e = serde_json::from_str::<FeatureSpec>(r#"{"features":"dinov2","weight":"w"}"#)
            .unwrap_err();
        assert!(e.to_string().contains("weight"), "{e}");
        let s: FeatureSpec =
            serde_json::from_str(r#"{"features":"dinov2","weights":"w"}"#).unwrap();
        assert_eq!(s.features, Features::Dinov2);
        assert_eq!((s.grid, s.pca), (Grid::Patch, None));
        // The defaults are left out, so a spec of before the grid and PCA reads the same.
        assert_eq!(
            serde_json::to_string(&s).unwrap(),
            r#"{"features":"dinov2","weights":"w"}"#
        );
        let s: FeatureSpec = serde_json::from_str(
            r#"{"features":"dinov2","weights":"w","grid":"shifted","pca":32}"#,
        )
        .unwrap();
        assert_eq!((s.grid, s.pca), (Grid::Shifted, Some(32)));
    }
}
