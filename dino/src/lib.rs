//! DINOv2 (Oquab et al., 2023) in Rust on burn: the ViT-S/14, B/14, L/14 and g/14 backbones,
//! with and without registers, loaded from the weight files a user downloaded once (the
//! official release's `.pth` or a Hugging Face `model.safetensors`), run on burn's CPU backend
//! (`burn-ndarray`) or, with the `wgpu` feature, on Vulkan through the same CubeCL version as
//! x0's own kernels.
//!
//! - [`weights`]: the files, their two key layouts, the model's shape inferred from them.
//! - [`model`]: the forward pass ([`Vit::forward`]: class and patch tokens of a chosen layer).
//! - [`interp`]: the positional embedding resized to a crop's patch grid.
//! - [`image`]: crops to the network's input (ImageNet normalisation, channels first).
//! - [`extractor`]: [`Describer`], the model on an x0 engine's device as a dense patch
//!   describer (unit descriptors on the stride-14 grid, valid on the mask).

pub mod config;
mod error;
pub mod extractor;
pub mod image;
pub mod interp;
pub mod model;
pub mod weights;

pub use config::{Ffn, Grid, PosInterp, Variant, VitConfig};
pub use error::DinoError;
pub use extractor::Describer;
pub use model::{Tokens, Vit};
pub use weights::{Layout, Weights};

/// burn's CPU backend.
pub type Cpu = burn_ndarray::NdArray<f32>;

/// burn on wgpu (Vulkan here), with the WGSL compiler x0's own kernels use.
#[cfg(feature = "wgpu")]
pub type Vulkan = burn_wgpu::Wgpu<f32, i32>;
