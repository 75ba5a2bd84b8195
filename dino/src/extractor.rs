//! DINOv2 as a dense patch describer on the device of an x0 [`Engine`]: the CPU reference runs
//! it on burn's CPU backend, a GPU engine on burn's backend for the same CubeCL runtime and the
//! same device (the engine's own `Gpu::device`), so the backbone and x0's kernels share one
//! context.

use std::path::Path;

use burn_tensor::backend::Backend;
use x0_kernels::engine::Engine;
use x0_kernels::features::DenseDescriptors;

use crate::config::{PATCH, VitConfig};
use crate::error::DinoError;
use crate::model::Vit;
use crate::{Cpu, image, weights};

/// The loaded model on one burn backend (boxed: a ViT's handles differ in size per backend).
enum Runner {
    Cpu(Box<Vit<Cpu>>),
    #[cfg(feature = "wgpu")]
    Wgpu(Box<Vit<crate::Vulkan>>),
    #[cfg(feature = "cuda")]
    Cuda(Box<Vit<burn_cuda::Cuda<f32, i32>>>),
    #[cfg(feature = "hip")]
    Hip(Box<Vit<burn_rocm::Rocm<f32, i32>>>),
}

/// DINOv2 patch tokens of a chosen layer as unit descriptors on a stride-14 grid.
pub struct Describer {
    runner: Runner,
    pub config: VitConfig,
    /// Blocks run (1..=depth).
    pub layer: usize,
    /// SHA-256 of the weight file.
    pub sha256: String,
}

impl Describer {
    /// Loads `path` onto `engine`'s device; `layer` defaults to the last block.
    pub fn open(path: &Path, layer: Option<usize>, engine: &Engine) -> Result<Self, DinoError> {
        Self::from_weights(weights::read(path)?, layer, engine)
    }

    /// [`Describer::open`] of weights already read (or [`weights::Weights::random`]).
    pub fn from_weights(
        w: weights::Weights,
        layer: Option<usize>,
        engine: &Engine,
    ) -> Result<Self, DinoError> {
        let path = w.path.clone();
        let (config, sha256) = (w.config.clone(), w.sha256.clone());
        let layer = layer.unwrap_or(config.depth);
        if layer == 0 || layer > config.depth {
            return Err(DinoError::Config {
                path: path.display().to_string(),
                message: format!(
                    "layer {layer}: this {} has blocks 1 to {}",
                    config.name(),
                    config.depth
                ),
            });
        }
        let runner = match engine {
            Engine::Cpu(..) => Runner::Cpu(Box::new(Vit::load(w, &Default::default())?)),
            #[cfg(feature = "wgpu")]
            Engine::Wgpu(g, _) => Runner::Wgpu(Box::new(Vit::load(w, &g.device)?)),
            #[cfg(feature = "cuda")]
            Engine::Cuda(g, _) => Runner::Cuda(Box::new(Vit::load(w, &g.device)?)),
            #[cfg(feature = "hip")]
            Engine::Hip(g, _) => Runner::Hip(Box::new(Vit::load(w, &g.device)?)),
            #[allow(unreachable_patterns)]
            _ => {
                return Err(DinoError::Input(format!(
                    "this build has no burn backend for the {} engine; rebuild x0 with the \
                     matching feature (wgpu, cuda, hip) or use --backend cpu",
                    engine.info().backend
                )));
            }
        };
        Ok(Describer {
            runner,
            config,
            layer,
            sha256,
        })
    }

    /// The name banks record: model, layer and the weights' SHA-256, so that a bank made with
    /// other weights or another layer is told apart.
    pub fn name(&self) -> String {
        format!(
            "{}/layer{}/sha256:{}",
            self.config.name(),
            self.layer,
            self.sha256
        )
    }

    pub fn dim(&self) -> usize {
        self.config.dim
    }

    /// Unit descriptors of the stride-14 patches of `rgb` (`width × height`, interleaved,
    /// 0..1) whose centre lies on `mask`. The image is cut to whole patches from its top-left
    /// corner and pixels off the mask are set to black first (templates and crops alike).
    pub fn describe(
        &self,
        rgb: &[f32],
        mask: &[bool],
        width: u32,
        height: u32,
    ) -> Result<DenseDescriptors, DinoError> {
        let mut all = self.describe_many(&[rgb], &[mask], width, height)?;
        Ok(all.remove(0))
    }

    /// [`Describer::describe`] of several images of one size, [`BATCH`] per forward pass.
    pub fn describe_many(
        &self,
        rgbs: &[&[f32]],
        masks: &[&[bool]],
        width: u32,
        height: u32,
    ) -> Result<Vec<DenseDescriptors>, DinoError> {
        let (w, h) = (width as usize, height as usize);
        let (cols, rows) = (w / PATCH, h / PATCH);
        if cols == 0 || rows == 0 {
            return Err(DinoError::Input(format!(
                "a {w} × {h} image has no whole {PATCH} × {PATCH} patch"
            )));
        }
        if rgbs.len() != masks.len() {
            return Err(DinoError::Input(format!(
                "{} images and {} masks",
                rgbs.len(),
                masks.len()
            )));
        }
        let mut out = Vec::with_capacity(rgbs.len());
        for (rgb_chunk, mask_chunk) in rgbs.chunks(BATCH).zip(masks.chunks(BATCH)) {
            let mut cut = Vec::with_capacity(rgb_chunk.len() * rows * cols * PATCH * PATCH * 3);
            for (rgb, mask) in rgb_chunk.iter().zip(mask_chunk) {
                cut_masked(rgb, mask, w, h, (cols * PATCH, rows * PATCH), &mut cut)?;
            }
            let (n, ch, cw) = (rgb_chunk.len(), rows * PATCH, cols * PATCH);
            let tokens = match &self.runner {
                Runner::Cpu(v) => tokens(v, &cut, n, ch, cw, self.layer)?,
                #[cfg(feature = "wgpu")]
                Runner::Wgpu(v) => tokens(v, &cut, n, ch, cw, self.layer)?,
                #[cfg(feature = "cuda")]
                Runner::Cuda(v) => tokens(v, &cut, n, ch, cw, self.layer)?,
                #[cfg(feature = "hip")]
                Runner::Hip(v) => tokens(v, &cut, n, ch, cw, self.layer)?,
            };
            let per = rows * cols * self.config.dim;
            for (t, mask) in tokens.chunks_exact(per).zip(mask_chunk) {
                out.push(unit_descriptors(
                    t.to_vec(),
                    mask,
                    w,
                    cols,
                    rows,
                    self.config.dim,
                ));
            }
        }
        Ok(out)
    }
}

/// Images per forward pass: the templates of a bank and the in-plane crops of a detection go
/// through the network this many at a time (memory grows with it; 16 crops of 224 px through
/// ViT-L stay under 1 GB of activations).
pub const BATCH: usize = 16;

/// `rgb` cut to its top-left `cw × ch` and masked (black off the mask), appended to `out`.
fn cut_masked(
    rgb: &[f32],
    mask: &[bool],
    w: usize,
    h: usize,
    (cw, ch): (usize, usize),
    out: &mut Vec<f32>,
) -> Result<(), DinoError> {
    if rgb.len() != w * h * 3 || mask.len() != w * h {
        return Err(DinoError::Input(format!(
            "{} colour values and {} mask values for a {w} × {h} image",
            rgb.len(),
            mask.len()
        )));
    }
    for y in 0..ch {
        for x in 0..cw {
            let i = y * w + x;
            let keep = if mask[i] { 1.0 } else { 0.0 };
            out.extend(rgb[i * 3..i * 3 + 3].iter().map(|v| v * keep));
        }
    }
    Ok(())
}

/// The patch tokens of `n` images, image by image and row-major, on the host.
fn tokens<B: Backend>(
    vit: &Vit<B>,
    rgb: &[f32],
    n: usize,
    h: usize,
    w: usize,
    layer: usize,
) -> Result<Vec<f32>, DinoError> {
    let x = image::batch::<B>(rgb, n, h, w, vit.device())?;
    let t = vit.forward(x, Some(layer))?;
    t.patches
        .into_data()
        .convert::<f32>()
        .to_vec::<f32>()
        .map_err(|e| DinoError::Input(format!("reading the patch tokens back: {e:?}")))
}

/// Tokens normalised to unit length; a patch is valid where the mask holds at its centre.
fn unit_descriptors(
    mut desc: Vec<f32>,
    mask: &[bool],
    width: usize,
    cols: usize,
    rows: usize,
    dim: usize,
) -> DenseDescriptors {
    let mut out = DenseDescriptors {
        grid_w: cols as u32,
        grid_h: rows as u32,
        stride: PATCH as u32,
        desc: Vec::new(),
        valid: vec![false; cols * rows],
    };
    for (p, d) in desc.chunks_exact_mut(dim).enumerate() {
        let (cx, cy) = out.centre(p);
        let norm = d.iter().map(|v| v * v).sum::<f32>().sqrt();
        if mask[cy as usize * width + cx as usize] && norm > 0.0 {
            d.iter_mut().for_each(|v| *v /= norm);
            out.valid[p] = true;
        } else {
            d.iter_mut().for_each(|v| *v = 0.0);
        }
    }
    out.desc = desc;
    out
}
