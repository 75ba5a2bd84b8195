//! The DINOv2 ViT forward pass on any burn backend: patch embedding (a 14 × 14 stride-14
//! convolution, done as a matrix product over the unfolded patches), the class token, the
//! register tokens, the positional embedding resized to the input's patch grid, the blocks
//! (pre-norm attention and feed-forward, each scaled by its LayerScale) and the final norm.

use std::collections::HashMap;
use std::sync::Mutex;

use burn_tensor::activation::{gelu, silu, softmax};
use burn_tensor::backend::Backend;
use burn_tensor::{Tensor, TensorData};

use crate::config::{Ffn, PATCH, VitConfig};
use crate::error::DinoError;
use crate::interp;
use crate::weights::{HostTensor, Weights};

/// A linear map `x · w + b` with `w` stored input-major (`[in, out]`, PyTorch's transposed).
struct Linear<B: Backend> {
    w: Tensor<B, 2>,
    b: Tensor<B, 2>,
}

impl<B: Backend> Linear<B> {
    fn load(
        weights: &mut Weights,
        key: &str,
        out: usize,
        inp: usize,
        dev: &B::Device,
    ) -> Result<Self, DinoError> {
        let w = weights.take(&format!("{key}.weight"), &[out, inp])?;
        let b = weights.take(&format!("{key}.bias"), &[out])?;
        Ok(Linear {
            w: tensor2(w, [out, inp], dev).transpose(),
            b: tensor2(b, [1, out], dev),
        })
    }

    /// `x` is `[n, t, in]`.
    fn forward(&self, x: Tensor<B, 3>) -> Tensor<B, 3> {
        let [n, t, d] = x.dims();
        let out = self.w.dims()[1];
        (x.reshape([n * t, d]).matmul(self.w.clone()) + self.b.clone()).reshape([n, t, out])
    }
}

struct LayerNorm<B: Backend> {
    w: Tensor<B, 3>,
    b: Tensor<B, 3>,
    eps: f64,
}

impl<B: Backend> LayerNorm<B> {
    fn load(
        weights: &mut Weights,
        key: &str,
        dim: usize,
        eps: f64,
        dev: &B::Device,
    ) -> Result<Self, DinoError> {
        let w = weights.take(&format!("{key}.weight"), &[dim])?;
        let b = weights.take(&format!("{key}.bias"), &[dim])?;
        Ok(LayerNorm {
            w: tensor3(w, [1, 1, dim], dev),
            b: tensor3(b, [1, 1, dim], dev),
            eps,
        })
    }

    fn forward(&self, x: Tensor<B, 3>) -> Tensor<B, 3> {
        let mean = x.clone().mean_dim(2);
        let centred = x - mean;
        let var = centred.clone().powi_scalar(2).mean_dim(2);
        centred / (var + self.eps).sqrt() * self.w.clone() + self.b.clone()
    }
}

struct Block<B: Backend> {
    norm1: LayerNorm<B>,
    qkv: Linear<B>,
    proj: Linear<B>,
    ls1: Tensor<B, 3>,
    norm2: LayerNorm<B>,
    /// `fc1` (MLP) or `w12` (SwiGLU, both halves).
    ffn_in: Linear<B>,
    /// `fc2` or `w3`.
    ffn_out: Linear<B>,
    ls2: Tensor<B, 3>,
}

impl<B: Backend> Block<B> {
    fn load(
        weights: &mut Weights,
        i: usize,
        cfg: &VitConfig,
        dev: &B::Device,
    ) -> Result<Self, DinoError> {
        let d = cfg.dim;
        let h = cfg.ffn_hidden;
        let key = |part: &str| format!("blocks.{i}.{part}");
        let (fin, fout, fin_width) = match cfg.ffn {
            Ffn::Mlp => ("mlp.fc1", "mlp.fc2", h),
            Ffn::SwiGlu => ("mlp.w12", "mlp.w3", 2 * h),
        };
        let ls = |w: &mut Weights, k: &str| -> Result<Tensor<B, 3>, DinoError> {
            Ok(tensor3(w.take(&key(k), &[d])?, [1, 1, d], dev))
        };
        Ok(Block {
            norm1: LayerNorm::load(weights, &key("norm1"), d, cfg.eps, dev)?,
            qkv: Linear::load(weights, &key("attn.qkv"), 3 * d, d, dev)?,
            proj: Linear::load(weights, &key("attn.proj"), d, d, dev)?,
            ls1: ls(weights, "ls1.gamma")?,
            norm2: LayerNorm::load(weights, &key("norm2"), d, cfg.eps, dev)?,
            ffn_in: Linear::load(weights, &key(fin), fin_width, d, dev)?,
            ffn_out: Linear::load(weights, &key(fout), d, h, dev)?,
            ls2: ls(weights, "ls2.gamma")?,
        })
    }

    fn forward(&self, x: Tensor<B, 3>, cfg: &VitConfig) -> Tensor<B, 3> {
        let a = self.attention(self.norm1.forward(x.clone()), cfg);
        let x = x + a * self.ls1.clone();
        let f = self.feed_forward(self.norm2.forward(x.clone()), cfg);
        x + f * self.ls2.clone()
    }

    fn attention(&self, x: Tensor<B, 3>, cfg: &VitConfig) -> Tensor<B, 3> {
        let [n, t, d] = x.dims();
        let (heads, hd) = (cfg.heads, cfg.head_dim());
        let qkv = self.qkv.forward(x);
        let split = |i: usize| {
            qkv.clone()
                .narrow(2, i * d, d)
                .reshape([n, t, heads, hd])
                .swap_dims(1, 2)
        };
        let (q, k, v) = (split(0), split(1), split(2));
        let scores = q.matmul(k.swap_dims(2, 3)) * (1.0 / (hd as f64).sqrt());
        let out = softmax(scores, 3).matmul(v);
        self.proj.forward(out.swap_dims(1, 2).reshape([n, t, d]))
    }

    fn feed_forward(&self, x: Tensor<B, 3>, cfg: &VitConfig) -> Tensor<B, 3> {
        let hidden = self.ffn_in.forward(x);
        let hidden = match cfg.ffn {
            Ffn::Mlp => gelu(hidden),
            Ffn::SwiGlu => {
                let h = cfg.ffn_hidden;
                silu(hidden.clone().narrow(2, 0, h)) * hidden.narrow(2, h, h)
            }
        };
        self.ffn_out.forward(hidden)
    }
}

/// The class token and the patch tokens of a batch, after the final norm.
pub struct Tokens<B: Backend> {
    /// `[n, dim]`.
    pub cls: Tensor<B, 2>,
    /// `[n, rows · cols, dim]`, row-major over the patch grid.
    pub patches: Tensor<B, 3>,
    pub rows: usize,
    pub cols: usize,
}

/// A loaded DINOv2 ViT on one device.
pub struct Vit<B: Backend> {
    pub config: VitConfig,
    device: B::Device,
    /// `[3 · 14 · 14, dim]`, rows in (channel, y, x) order.
    patch_w: Tensor<B, 2>,
    patch_b: Tensor<B, 2>,
    /// `cls_token + pos_embed[0]`, `[1, 1, dim]`.
    cls: Tensor<B, 3>,
    /// `[1, registers, dim]` (absent without registers).
    registers: Option<Tensor<B, 3>>,
    /// The trained positional grid on the host, `pos_grid² × dim`, for resizing.
    pos_host: Vec<f32>,
    /// The positional embedding per patch grid, made once.
    pos_cache: Mutex<HashMap<(usize, usize), Tensor<B, 3>>>,
    blocks: Vec<Block<B>>,
    norm: LayerNorm<B>,
}

fn tensor2<B: Backend>(t: HostTensor, shape: [usize; 2], dev: &B::Device) -> Tensor<B, 2> {
    Tensor::from_data(TensorData::new(t.data, shape), dev)
}

fn tensor3<B: Backend>(t: HostTensor, shape: [usize; 3], dev: &B::Device) -> Tensor<B, 3> {
    Tensor::from_data(TensorData::new(t.data, shape), dev)
}

impl<B: Backend> Vit<B> {
    /// Builds the model from `weights` on `device`; a tensor missing or of the wrong shape is
    /// an error naming its key.
    pub fn load(mut weights: Weights, device: &B::Device) -> Result<Self, DinoError> {
        let cfg = weights.config.clone();
        let d = cfg.dim;
        let patch_len = 3 * PATCH * PATCH;
        let pw = weights.take("patch_embed.proj.weight", &[d, 3, PATCH, PATCH])?;
        let pb = weights.take("patch_embed.proj.bias", &[d])?;
        let cls = weights.take("cls_token", &[1, 1, d])?;
        let positions = cfg.pos_grid * cfg.pos_grid;
        let pos = weights.take("pos_embed", &[1, 1 + positions, d])?;
        let registers = match cfg.registers {
            0 => None,
            r => Some(tensor3(
                weights.take("register_tokens", &[1, r, d])?,
                [1, r, d],
                device,
            )),
        };
        let cls_pos: Vec<f32> = cls
            .data
            .iter()
            .zip(&pos.data[..d])
            .map(|(a, b)| a + b)
            .collect();
        let blocks = (0..cfg.depth)
            .map(|i| Block::load(&mut weights, i, &cfg, device))
            .collect::<Result<Vec<_>, _>>()?;
        let norm = LayerNorm::load(&mut weights, "norm", d, cfg.eps, device)?;
        Ok(Vit {
            device: device.clone(),
            patch_w: tensor2(pw, [d, patch_len], device).transpose(),
            patch_b: tensor2(pb, [1, d], device),
            cls: Tensor::from_data(TensorData::new(cls_pos, [1, 1, d]), device),
            registers,
            pos_host: pos.data[d..].to_vec(),
            pos_cache: Mutex::new(HashMap::new()),
            blocks,
            norm,
            config: cfg,
        })
    }

    pub fn device(&self) -> &B::Device {
        &self.device
    }

    /// The positional embedding of the patches on a `rows × cols` grid, `[1, rows·cols, dim]`.
    fn positions(&self, rows: usize, cols: usize) -> Tensor<B, 3> {
        let mut cache = self.pos_cache.lock().unwrap_or_else(|e| e.into_inner());
        cache
            .entry((rows, cols))
            .or_insert_with(|| {
                let (g, d) = (self.config.pos_grid, self.config.dim);
                // A square grid of the trained size is used as it is, by both sources.
                let grid = if rows == g && cols == g {
                    self.pos_host.clone()
                } else {
                    interp::resize(&self.pos_host, g, d, rows, cols, self.config.interp)
                };
                Tensor::from_data(TensorData::new(grid, [1, rows * cols, d]), &self.device)
            })
            .clone()
    }

    /// The tokens of `images` (`[n, 3, h, w]`, normalised; `h` and `w` multiples of 14) after
    /// `layers` blocks (1..=depth; the last by default) and the final norm.
    pub fn forward(
        &self,
        images: Tensor<B, 4>,
        layers: Option<usize>,
    ) -> Result<Tokens<B>, DinoError> {
        let [n, c, h, w] = images.dims();
        let layers = layers.unwrap_or(self.config.depth);
        if c != 3 || h == 0 || w == 0 || h % PATCH != 0 || w % PATCH != 0 {
            return Err(DinoError::Input(format!(
                "images of {c} × {h} × {w}: expected 3 channels and a size that is a positive \
                 multiple of {PATCH}"
            )));
        }
        if layers == 0 || layers > self.config.depth {
            return Err(DinoError::Input(format!(
                "layer {layers}: the model has blocks 1 to {}",
                self.config.depth
            )));
        }
        let (rows, cols) = (h / PATCH, w / PATCH);
        let d = self.config.dim;
        let patches = images
            .reshape([n, 3, rows, PATCH, cols, PATCH])
            .permute([0, 2, 4, 1, 3, 5])
            .reshape([n * rows * cols, 3 * PATCH * PATCH]);
        let patches = (patches.matmul(self.patch_w.clone()) + self.patch_b.clone()).reshape([
            n,
            rows * cols,
            d,
        ]) + self.positions(rows, cols);
        let mut parts = vec![self.cls.clone().repeat_dim(0, n)];
        if let Some(r) = &self.registers {
            parts.push(r.clone().repeat_dim(0, n));
        }
        parts.push(patches);
        let mut x = Tensor::cat(parts, 1);
        for block in &self.blocks[..layers] {
            x = block.forward(x, &self.config);
        }
        let x = self.norm.forward(x);
        let prefix = self.config.prefix();
        Ok(Tokens {
            cls: x.clone().narrow(1, 0, 1).reshape([n, d]),
            patches: x.narrow(1, prefix, rows * cols),
            rows,
            cols,
        })
    }
}
