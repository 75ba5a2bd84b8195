//! DINOv2 as a dense patch describer on the device of an x0 [`Engine`]: the CPU reference runs
//! it on burn's CPU backend, a GPU engine on burn's backend for the same CubeCL runtime and the
//! same device (the engine's own `Gpu::device`), so the backbone and x0's kernels share one
//! context.

use std::path::Path;

use burn_tensor::backend::Backend;
use x0_kernels::engine::Engine;
use x0_kernels::features::DenseDescriptors;

use crate::config::{Grid, PATCH, VitConfig};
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

/// DINOv2 patch tokens of a chosen layer as unit descriptors on a stride-14 grid (or, shifted,
/// stride 7).
pub struct Describer {
    runner: Runner,
    pub config: VitConfig,
    /// Blocks run (1..=depth).
    pub layer: usize,
    /// Where the descriptors sit (set with [`Describer::with_grid`]; default: one per patch).
    pub grid: Grid,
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
            grid: Grid::Patch,
            sha256,
        })
    }

    /// The describer with its descriptors on `grid`.
    pub fn with_grid(mut self, grid: Grid) -> Self {
        self.grid = grid;
        self
    }

    /// The name banks record: [`Describer::label`] and the weights' SHA-256, so that a bank
    /// made with other weights, another layer or grid is told apart.
    pub fn name(&self) -> String {
        format!("{}/sha256:{}", self.label(), self.sha256)
    }

    /// Model, layer and grid (where not one per patch): `dinov2-vits14/layer12[/grid7]`.
    pub fn label(&self) -> String {
        let grid = match self.grid {
            Grid::Patch => String::new(),
            Grid::Shifted => format!("/grid{}", self.grid.stride()),
        };
        format!("{}/layer{}{grid}", self.config.name(), self.layer)
    }

    pub fn dim(&self) -> usize {
        self.config.dim
    }

    /// The descriptor stride, pixels.
    pub fn stride(&self) -> u32 {
        self.grid.stride() as u32
    }

    /// Unit descriptors of `rgb` (`width × height`, interleaved, 0..1) on the grid's patches
    /// whose centre lies on `mask`. The image is cut to whole patches from its top-left corner
    /// (the shifted passes: from half a patch either side, black beyond the image) and pixels
    /// off the mask are set to black first (templates and crops alike).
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

    /// [`Describer::describe`] of several images of one size, [`BATCH`] per forward pass (and,
    /// on the shifted grid, one pass per shift).
    pub fn describe_many(
        &self,
        rgbs: &[&[f32]],
        masks: &[&[bool]],
        width: u32,
        height: u32,
    ) -> Result<Vec<DenseDescriptors>, DinoError> {
        let (w, h) = (width as usize, height as usize);
        if w < PATCH || h < PATCH {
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
        let stride = self.grid.stride();
        let (cols, rows) = (w / stride, h / stride);
        let dim = self.config.dim;
        let mut grids = vec![vec![0f32; rows * cols * dim]; rgbs.len()];
        let offsets = self.grid.offsets();
        let k = offsets.len();
        for (py, &oy) in offsets.iter().enumerate() {
            for (px, &ox) in offsets.iter().enumerate() {
                // This pass's tokens land on grid indices k·i + p.
                let pass = Pass {
                    origin: (ox, oy),
                    cols: (cols + k - 1 - px) / k,
                    rows: (rows + k - 1 - py) / k,
                };
                let tokens = self.pass(rgbs, masks, (w, h), &pass)?;
                for (grid, t) in grids.iter_mut().zip(tokens) {
                    for (j, i) in (0..pass.rows).flat_map(|j| (0..pass.cols).map(move |i| (j, i))) {
                        let g = (k * j + py) * cols + k * i + px;
                        let src = (j * pass.cols + i) * dim;
                        grid[g * dim..(g + 1) * dim].copy_from_slice(&t[src..src + dim]);
                    }
                }
            }
        }
        Ok(grids
            .into_iter()
            .zip(masks)
            .map(|(t, mask)| unit_descriptors(t, mask, w, (cols, rows, stride), dim))
            .collect())
    }

    /// The patch tokens (row-major, per image) of one pass over every image, [`BATCH`] at a
    /// time.
    fn pass(
        &self,
        rgbs: &[&[f32]],
        masks: &[&[bool]],
        size: (usize, usize),
        pass: &Pass,
    ) -> Result<Vec<Vec<f32>>, DinoError> {
        let (cw, ch) = (pass.cols * PATCH, pass.rows * PATCH);
        let per = pass.rows * pass.cols * self.config.dim;
        let mut out = Vec::with_capacity(rgbs.len());
        for (rgb_chunk, mask_chunk) in rgbs.chunks(BATCH).zip(masks.chunks(BATCH)) {
            let mut cut = Vec::with_capacity(rgb_chunk.len() * ch * cw * 3);
            for (rgb, mask) in rgb_chunk.iter().zip(mask_chunk) {
                cut_masked(rgb, mask, size, pass.origin, (cw, ch), &mut cut)?;
            }
            let n = rgb_chunk.len();
            let tokens = match &self.runner {
                Runner::Cpu(v) => tokens(v, &cut, n, ch, cw, self.layer)?,
                #[cfg(feature = "wgpu")]
                Runner::Wgpu(v) => tokens(v, &cut, n, ch, cw, self.layer)?,
                #[cfg(feature = "cuda")]
                Runner::Cuda(v) => tokens(v, &cut, n, ch, cw, self.layer)?,
                #[cfg(feature = "hip")]
                Runner::Hip(v) => tokens(v, &cut, n, ch, cw, self.layer)?,
            };
            out.extend(tokens.chunks_exact(per).map(<[f32]>::to_vec));
        }
        Ok(out)
    }
}

/// One pass through the network: the window of the image it sees (from `origin`, whole
/// patches, black where it leaves the image) in patches.
struct Pass {
    origin: (isize, isize),
    cols: usize,
    rows: usize,
}

/// Images per forward pass: the templates of a bank and the in-plane crops of an image's
/// detections (two detections' eight each) go through the network this many at a time (memory grows with it; 16 crops of 224 px through
/// ViT-L stay under 1 GB of activations).
pub const BATCH: usize = 16;

/// The `cw × ch` window of `rgb` from `origin` (which may lie off the image), masked: black off
/// the mask and off the image, appended to `out`.
fn cut_masked(
    rgb: &[f32],
    mask: &[bool],
    (w, h): (usize, usize),
    (ox, oy): (isize, isize),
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
    for y in 0..ch as isize {
        for x in 0..cw as isize {
            let (sx, sy) = (x + ox, y + oy);
            let inside = (0..w as isize).contains(&sx) && (0..h as isize).contains(&sy);
            let i = if inside {
                sy as usize * w + sx as usize
            } else {
                0
            };
            if inside && mask[i] {
                out.extend_from_slice(&rgb[i * 3..i * 3 + 3]);
            } else {
                out.extend([0.0; 3]);
            }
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

/// Tokens on a `cols × rows` grid at `stride` normalised to unit length; a patch is valid where
/// the mask holds at its centre.
fn unit_descriptors(
    mut desc: Vec<f32>,
    mask: &[bool],
    width: usize,
    (cols, rows, stride): (usize, usize, usize),
    dim: usize,
) -> DenseDescriptors {
    let mut out = DenseDescriptors {
        grid_w: cols as u32,
        grid_h: rows as u32,
        stride: stride as u32,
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
