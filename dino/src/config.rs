//! The shape of a DINOv2 ViT: what the released variants are, and what a weight file's tensor
//! shapes (and, for the Hugging Face layout, its `config.json`) say a model is.

use serde::{Deserialize, Serialize};

/// The patch size of every DINOv2 release (`…/14`).
pub const PATCH: usize = 14;

/// Where the patch descriptors sit on an image.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Grid {
    /// One token per 14 × 14 patch (stride 14), one pass through the network.
    #[default]
    Patch,
    /// Stride 7: four passes with the image shifted by half a patch across and down,
    /// interleaved, so four times the correspondences for four times the work.
    Shifted,
}

impl Grid {
    /// The name flags and configs use.
    pub fn as_str(self) -> &'static str {
        match self {
            Grid::Patch => "patch",
            Grid::Shifted => "shifted",
        }
    }

    /// The descriptor stride in pixels.
    pub fn stride(self) -> usize {
        match self {
            Grid::Patch => PATCH,
            Grid::Shifted => PATCH / 2,
        }
    }

    /// The offsets (pixels, on one axis) of the passes: the token `i` of pass `k` sits at
    /// grid index `passes · i + k`, its patch starting at `offset + PATCH · i`, so that its centre
    /// lies where [`x0_kernels::features::DenseDescriptors::centre`] puts that grid index.
    pub fn offsets(self) -> &'static [isize] {
        match self {
            Grid::Patch => &[0],
            // Centre of grid index g at stride 7: 7g + 3 (+½); pass 0 has g = 2i, centre
            // −4 + 14i + 7 = 14i + 3; pass 1 has g = 2i + 1, centre 3 + 14i + 7 = 14i + 10.
            Grid::Shifted => &[-4, 3],
        }
    }
}

/// The width of one attention head in every DINOv2 release; a file without a `config.json`
/// beside it has `dim / HEAD_DIM` heads.
pub const HEAD_DIM: usize = 64;

/// The released model sizes, named by their token width.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    /// ViT-S/14: 384 wide, 12 blocks, 6 heads (21 M parameters).
    Small,
    /// ViT-B/14: 768 wide, 12 blocks, 12 heads (86 M).
    Base,
    /// ViT-L/14: 1024 wide, 24 blocks, 16 heads (300 M).
    Large,
    /// ViT-g/14: 1536 wide, 40 blocks, 24 heads, SwiGLU feed-forward (1.1 B).
    Giant,
    /// Any other width (test fixtures, fine-tuned models): the shapes say what it is.
    Custom,
}

impl Variant {
    const RELEASED: [Variant; 4] = [
        Variant::Small,
        Variant::Base,
        Variant::Large,
        Variant::Giant,
    ];

    /// The release of this width and depth, else `Custom`.
    pub fn of(dim: usize, depth: usize) -> Variant {
        Self::RELEASED
            .into_iter()
            .find(|v| v.released().is_some_and(|r| (r.0, r.1) == (dim, depth)))
            .unwrap_or(Variant::Custom)
    }

    /// The variant a short name (`vits14`, `vitb14`, `vitl14`, `vitg14`) names.
    pub fn from_name(name: &str) -> Option<Variant> {
        Self::RELEASED.into_iter().find(|v| v.as_str() == name)
    }

    /// Width, blocks, heads and feed-forward of a released variant.
    pub fn released(self) -> Option<(usize, usize, usize, Ffn)> {
        match self {
            Variant::Small => Some((384, 12, 6, Ffn::Mlp)),
            Variant::Base => Some((768, 12, 12, Ffn::Mlp)),
            Variant::Large => Some((1024, 24, 16, Ffn::Mlp)),
            Variant::Giant => Some((1536, 40, 24, Ffn::SwiGlu)),
            Variant::Custom => None,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Variant::Small => "vits14",
            Variant::Base => "vitb14",
            Variant::Large => "vitl14",
            Variant::Giant => "vitg14",
            Variant::Custom => "custom",
        }
    }
}

/// The feed-forward part of a block.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Ffn {
    /// `fc2(gelu(fc1(x)))` (S, B, L).
    Mlp,
    /// `w3(silu(a) * b)` with `[a, b] = w12(x)` (g).
    SwiGlu,
}

/// How the positional embedding (trained on a `grid × grid` patch grid) is resized to another
/// grid: PyTorch's bicubic interpolation (corners not aligned) as each source calls it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PosInterp {
    /// The official release without registers: the scale factor `(n + 0.1) / grid` is given,
    /// so an output coordinate maps back by `grid / (n + 0.1)`.
    OffsetScale,
    /// Hugging Face `transformers` (`Dinov2Model`): the output size is given, so the map is
    /// `grid / n`.
    Size,
    /// The register models (official `…_reg4` and `Dinov2WithRegistersModel`): the size is
    /// given and the interpolation is antialiased.
    SizeAntialias,
}

impl PosInterp {
    /// How a model's source resizes its grid: the register models by size, antialiased (both
    /// sources); otherwise the official release by its offset scale, `transformers` by size.
    pub fn of_source(official: bool, registers: usize) -> PosInterp {
        match (official, registers) {
            (_, 1..) => PosInterp::SizeAntialias,
            (true, 0) => PosInterp::OffsetScale,
            (false, 0) => PosInterp::Size,
        }
    }
}

/// Everything the forward pass needs to know about a model's shape.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VitConfig {
    pub variant: Variant,
    /// Token width.
    pub dim: usize,
    /// Transformer blocks.
    pub depth: usize,
    pub heads: usize,
    /// Hidden width of the feed-forward part.
    pub ffn_hidden: usize,
    pub ffn: Ffn,
    /// Register tokens (0, or 4 in the `_reg` releases).
    pub registers: usize,
    /// Side of the patch grid the positional embedding was trained on (37 for 518 px).
    pub pos_grid: usize,
    /// LayerNorm epsilon.
    pub eps: f64,
    pub interp: PosInterp,
}

impl VitConfig {
    /// The shape of a released variant (37 × 37 positions, as trained at 518 px).
    pub fn released(variant: Variant, registers: bool) -> Option<VitConfig> {
        let (dim, depth, heads, ffn) = variant.released()?;
        let ffn_hidden = match ffn {
            // The release's SwiGLU width: (int(4 · dim · 2/3) + 7) // 8 · 8.
            Ffn::SwiGlu => (4 * dim * 2 / 3).div_ceil(8) * 8,
            Ffn::Mlp => 4 * dim,
        };
        Some(VitConfig {
            variant,
            dim,
            depth,
            heads,
            ffn_hidden,
            ffn,
            registers: if registers { 4 } else { 0 },
            pos_grid: 37,
            eps: 1e-6,
            interp: PosInterp::of_source(true, usize::from(registers) * 4),
        })
    }

    /// Tokens before the patches: the class token and the registers.
    pub fn prefix(&self) -> usize {
        1 + self.registers
    }

    /// Width of one attention head.
    pub fn head_dim(&self) -> usize {
        self.dim / self.heads
    }

    /// A short, stable name for banks and logs, e.g. `dinov2-vits14-reg`.
    pub fn name(&self) -> String {
        let reg = if self.registers > 0 { "-reg" } else { "" };
        format!("dinov2-{}{reg}", self.variant.as_str())
    }
}

/// The fields of a Hugging Face `config.json` that shape a model; every other field is ignored
/// (that file carries training and library settings that do not concern the forward pass).
#[derive(Debug, Clone, Deserialize)]
pub struct HfConfig {
    pub num_attention_heads: Option<usize>,
    pub layer_norm_eps: Option<f64>,
    pub hidden_act: Option<String>,
}
