//! DINOv2 weight files, read with `burn-store`: the official release's PyTorch checkpoints
//! (`dinov2_vits14_pretrain.pth`, `…_reg4_pretrain.pth`, …) and the Hugging Face layout
//! (`model.safetensors` of `facebook/dinov2-*`, or a `pytorch_model.bin`, with the
//! `config.json` beside it). Both are read into one canonical naming (the official one, with
//! the Hugging Face query, key and value stacked into `qkv`), and the model's shape is inferred
//! from the tensors' shapes; nothing is downloaded.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use burn_store::{ModuleStore, PytorchStore, SafetensorsStore, TensorSnapshot};

use crate::config::{Ffn, HEAD_DIM, HfConfig, PATCH, PosInterp, Variant, VitConfig};
use crate::error::{DinoError, path_str};

/// The two key layouts DINOv2 weights come in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Layout {
    /// The official release (`facebookresearch/dinov2`): `blocks.N.attn.qkv.weight`, ….
    Official,
    /// Hugging Face `transformers`: `encoder.layer.N.attention.attention.query.weight`, ….
    HuggingFace,
}

/// A tensor read from the file, as f32 on the host.
#[derive(Debug, Clone)]
pub struct HostTensor {
    /// Its key in the file (for query, key and value stacked: the query's).
    pub source: String,
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// The weights of one model in the canonical naming, with what they say about the model.
#[derive(Debug)]
pub struct Weights {
    pub path: PathBuf,
    pub layout: Layout,
    pub config: VitConfig,
    /// SHA-256 of the weight file, hex.
    pub sha256: String,
    tensors: BTreeMap<String, HostTensor>,
}

impl Weights {
    /// The canonical tensor `key`, checked against `expected` (its shape).
    pub fn take(&mut self, key: &str, expected: &[usize]) -> Result<HostTensor, DinoError> {
        let t = self.tensors.remove(key).ok_or_else(|| DinoError::Missing {
            path: path_str(&self.path),
            key: file_key(self.layout, key),
            why: format!("a {} model has it", self.config.name()),
        })?;
        if t.shape != expected {
            return Err(DinoError::Shape {
                path: path_str(&self.path),
                key: t.source,
                found: t.shape,
                expected: format!("{expected:?}"),
            });
        }
        Ok(t)
    }
}

impl Weights {
    /// Random weights of a released size, for timing where the real file is absent (the
    /// device check): the shapes, and so the work per forward pass, of the release; the
    /// features mean nothing. `sha256` is `random`.
    pub fn random(variant: Variant, registers: bool) -> Option<Weights> {
        let config = VitConfig::released(variant, registers)?;
        let (dim, depth, ffn, hidden) = (config.dim, config.depth, config.ffn, config.ffn_hidden);
        let mut rng = x0_core::rng::Rng::new(0xd1a0);
        let mut tensors = BTreeMap::new();
        let mut put = |key: String, shape: Vec<usize>, scale: f32, offset: f32| {
            let n = shape.iter().product();
            let data = (0..n)
                .map(|_| offset + scale * (rng.f64() as f32 - 0.5))
                .collect();
            tensors.insert(
                key.clone(),
                HostTensor {
                    source: key,
                    shape,
                    data,
                },
            );
        };
        let d = dim;
        let w = 1.0 / (d as f32).sqrt();
        put("cls_token".into(), vec![1, 1, d], 0.1, 0.0);
        put("pos_embed".into(), vec![1, 1 + 37 * 37, d], 0.1, 0.0);
        if registers {
            put("register_tokens".into(), vec![1, 4, d], 0.1, 0.0);
        }
        put(
            "patch_embed.proj.weight".into(),
            vec![d, 3, PATCH, PATCH],
            0.05,
            0.0,
        );
        put("patch_embed.proj.bias".into(), vec![d], 0.01, 0.0);
        let (fin, fout, fin_rows) = match ffn {
            Ffn::Mlp => ("mlp.fc1", "mlp.fc2", hidden),
            Ffn::SwiGlu => ("mlp.w12", "mlp.w3", 2 * hidden),
        };
        for i in 0..depth {
            let b = |k: &str| format!("blocks.{i}.{k}");
            for n in ["norm1", "norm2"] {
                put(b(&format!("{n}.weight")), vec![d], 0.1, 1.0);
                put(b(&format!("{n}.bias")), vec![d], 0.01, 0.0);
            }
            put(b("attn.qkv.weight"), vec![3 * d, d], w, 0.0);
            put(b("attn.qkv.bias"), vec![3 * d], 0.01, 0.0);
            put(b("attn.proj.weight"), vec![d, d], w, 0.0);
            put(b("attn.proj.bias"), vec![d], 0.01, 0.0);
            put(b(&format!("{fin}.weight")), vec![fin_rows, d], w, 0.0);
            put(b(&format!("{fin}.bias")), vec![fin_rows], 0.01, 0.0);
            put(
                b(&format!("{fout}.weight")),
                vec![d, hidden],
                1.0 / (hidden as f32).sqrt(),
                0.0,
            );
            put(b(&format!("{fout}.bias")), vec![d], 0.01, 0.0);
            put(b("ls1.gamma"), vec![d], 0.1, 0.5);
            put(b("ls2.gamma"), vec![d], 0.1, 0.5);
        }
        put("norm.weight".into(), vec![d], 0.1, 1.0);
        put("norm.bias".into(), vec![d], 0.01, 0.0);
        Some(Weights {
            path: PathBuf::from(format!("random-{}", config.name())),
            layout: Layout::Official,
            config,
            sha256: "random".into(),
            tensors,
        })
    }
}

/// The prefixes a Hugging Face checkpoint of a model with a head puts before the backbone.
const HF_PREFIXES: [&str; 2] = ["dinov2.", "dinov2_with_registers."];

/// Reads `path` (a PyTorch checkpoint or a safetensors file, told apart by their first bytes).
pub fn read(path: &Path) -> Result<Weights, DinoError> {
    let sha256 = x0_core::fsutil::sha256_file(path).map_err(|e| open_err(path, e))?;
    let raw = read_snapshots(path)?;
    let layout = detect_layout(path, &raw)?;
    let tensors = match layout {
        // Official names are the canonical ones; `mask_token` (training only) is never taken.
        Layout::Official => raw,
        Layout::HuggingFace => hf_tensors(path, raw)?,
    };
    let hf = read_hf_config(path)?;
    let config = infer_config(path, &tensors, layout, hf.as_ref())?;
    Ok(Weights {
        path: path.to_path_buf(),
        layout,
        config,
        sha256,
        tensors,
    })
}

fn open_err(path: &Path, message: impl std::fmt::Display) -> DinoError {
    DinoError::Open {
        path: path_str(path),
        message: message.to_string(),
    }
}

/// A zip archive (`torch.save` since 1.6) or a legacy pickle is PyTorch; anything else is tried
/// as safetensors, whose reader checks its header against the file's length.
fn is_pytorch(path: &Path) -> Result<bool, DinoError> {
    let mut head = [0u8; 4];
    let mut file = std::fs::File::open(path).map_err(|e| open_err(path, e))?;
    let n = file.read(&mut head).map_err(|e| open_err(path, e))?;
    Ok(n >= 2 && (head.starts_with(b"PK") || head[0] == 0x80))
}

fn read_snapshots(path: &Path) -> Result<BTreeMap<String, HostTensor>, DinoError> {
    if is_pytorch(path)? {
        host_tensors(path, &mut PytorchStore::from_file(path))
    } else {
        host_tensors(path, &mut SafetensorsStore::from_file(path))
    }
}

/// Every tensor of `store` (the file at `path`) on the host as f32.
fn host_tensors<S: ModuleStore>(
    path: &Path,
    store: &mut S,
) -> Result<BTreeMap<String, HostTensor>, DinoError>
where
    S::Error: std::fmt::Display,
{
    store
        .get_all_snapshots()
        .map_err(|e| open_err(path, e))?
        .iter()
        .map(|(k, s)| Ok((k.clone(), host(path, k, s)?)))
        .collect()
}

fn host(path: &Path, key: &str, snap: &TensorSnapshot) -> Result<HostTensor, DinoError> {
    let data_err = |message: String| DinoError::Data {
        path: path_str(path),
        key: key.to_string(),
        message,
    };
    if !snap.dtype.is_float() {
        return Err(data_err(format!(
            "{:?} values, expected floating point",
            snap.dtype
        )));
    }
    let data = snap
        .to_data()
        .map_err(|e| data_err(format!("cannot read its values: {e}")))?
        .convert::<f32>();
    let values = data
        .to_vec::<f32>()
        .map_err(|e| data_err(format!("cannot convert its values: {e:?}")))?;
    let shape = snap.shape.to_vec();
    if values.len() != shape.iter().product::<usize>() {
        return Err(data_err(format!(
            "{} values for shape {shape:?}",
            values.len()
        )));
    }
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(data_err(format!(
            "value {i} is {}, expected finite",
            values[i]
        )));
    }
    Ok(HostTensor {
        source: key.to_string(),
        shape,
        data: values,
    })
}

fn detect_layout(path: &Path, raw: &BTreeMap<String, HostTensor>) -> Result<Layout, DinoError> {
    let has = |k: &str| raw.contains_key(k);
    if has("patch_embed.proj.weight") {
        return Ok(Layout::Official);
    }
    let hf = "embeddings.patch_embeddings.projection.weight";
    if has(hf) || HF_PREFIXES.iter().any(|p| has(&format!("{p}{hf}"))) {
        return Ok(Layout::HuggingFace);
    }
    let sample: Vec<_> = raw.keys().take(3).cloned().collect();
    Err(DinoError::Layout {
        path: path_str(path),
        count: raw.len(),
        sample: if sample.is_empty() {
            String::new()
        } else {
            format!(", e.g. `{}`", sample.join("`, `"))
        },
    })
}

/// Hugging Face names mapped onto the official ones, query, key and value stacked into `qkv`.
fn hf_tensors(
    path: &Path,
    raw: BTreeMap<String, HostTensor>,
) -> Result<BTreeMap<String, HostTensor>, DinoError> {
    let mut out = BTreeMap::new();
    let mut qkv: BTreeMap<(usize, String), [Option<HostTensor>; 3]> = BTreeMap::new();
    for (key, t) in raw {
        let key = HF_PREFIXES
            .iter()
            .find_map(|p| key.strip_prefix(p))
            .map(str::to_string)
            .unwrap_or(key);
        if let Some((block, part, which)) = hf_qkv_part(&key) {
            qkv.entry((block, which.to_string())).or_default()[part] = Some(t);
            continue;
        }
        if let Some(name) = hf_name(&key) {
            out.insert(name, t);
        }
    }
    for ((block, which), parts) in qkv {
        let stacked = stack_qkv(path, block, &which, parts)?;
        out.insert(format!("blocks.{block}.attn.qkv.{which}"), stacked);
    }
    Ok(out)
}

/// `encoder.layer.N.attention.attention.{query,key,value}.{weight,bias}` → (N, part, which).
fn hf_qkv_part(key: &str) -> Option<(usize, usize, &str)> {
    let rest = key.strip_prefix("encoder.layer.")?;
    let (block, rest) = rest.split_once('.')?;
    let rest = rest.strip_prefix("attention.attention.")?;
    let (part, which) = rest.split_once('.')?;
    let part = ["query", "key", "value"].iter().position(|p| *p == part)?;
    Some((block.parse().ok()?, part, which))
}

/// Hugging Face names and their official ones, outside the blocks.
const HF_TOP: [(&str, &str); 7] = [
    ("embeddings.cls_token", "cls_token"),
    ("embeddings.position_embeddings", "pos_embed"),
    ("embeddings.register_tokens", "register_tokens"),
    (
        "embeddings.patch_embeddings.projection.weight",
        "patch_embed.proj.weight",
    ),
    (
        "embeddings.patch_embeddings.projection.bias",
        "patch_embed.proj.bias",
    ),
    ("layernorm.weight", "norm.weight"),
    ("layernorm.bias", "norm.bias"),
];

/// The same inside a block (`encoder.layer.N.…` and `blocks.N.…`); the query's names stand
/// for the stacked `qkv` (key and value are stacked onto it before this table is read).
const HF_BLOCK: [(&str, &str); 18] = [
    ("norm1.weight", "norm1.weight"),
    ("norm1.bias", "norm1.bias"),
    ("norm2.weight", "norm2.weight"),
    ("norm2.bias", "norm2.bias"),
    ("attention.output.dense.weight", "attn.proj.weight"),
    ("attention.output.dense.bias", "attn.proj.bias"),
    ("layer_scale1.lambda1", "ls1.gamma"),
    ("layer_scale2.lambda1", "ls2.gamma"),
    ("mlp.fc1.weight", "mlp.fc1.weight"),
    ("mlp.fc1.bias", "mlp.fc1.bias"),
    ("mlp.fc2.weight", "mlp.fc2.weight"),
    ("mlp.fc2.bias", "mlp.fc2.bias"),
    ("mlp.weights_in.weight", "mlp.w12.weight"),
    ("mlp.weights_in.bias", "mlp.w12.bias"),
    ("mlp.weights_out.weight", "mlp.w3.weight"),
    ("mlp.weights_out.bias", "mlp.w3.bias"),
    ("attention.attention.query.weight", "attn.qkv.weight"),
    ("attention.attention.query.bias", "attn.qkv.bias"),
];

/// The official name of a Hugging Face key other than query/key/value; `None` for keys the
/// forward pass does not use (the mask token, a classifier head).
fn hf_name(key: &str) -> Option<String> {
    if let Some((_, off)) = HF_TOP.iter().find(|(hf, _)| *hf == key) {
        return Some(off.to_string());
    }
    let rest = key.strip_prefix("encoder.layer.")?;
    let (block, rest) = rest.split_once('.')?;
    let (_, off) = HF_BLOCK.iter().find(|(hf, _)| *hf == rest)?;
    Some(format!("blocks.{block}.{off}"))
}

/// The key a file of `layout` has for the canonical (official) `key`, for messages.
fn file_key(layout: Layout, key: &str) -> String {
    if layout == Layout::Official {
        return key.to_string();
    }
    if let Some((hf, _)) = HF_TOP.iter().find(|(_, off)| *off == key) {
        return hf.to_string();
    }
    let found = key.strip_prefix("blocks.").and_then(|rest| {
        let (block, rest) = rest.split_once('.')?;
        let (hf, _) = HF_BLOCK.iter().find(|(_, off)| *off == rest)?;
        Some(format!("encoder.layer.{block}.{hf}"))
    });
    found.unwrap_or_else(|| key.to_string())
}

fn stack_qkv(
    path: &Path,
    block: usize,
    which: &str,
    parts: [Option<HostTensor>; 3],
) -> Result<HostTensor, DinoError> {
    let names = ["query", "key", "value"];
    let mut shape: Option<Vec<usize>> = None;
    let mut data = Vec::new();
    for (part, name) in parts.into_iter().zip(names) {
        let key = format!("encoder.layer.{block}.attention.attention.{name}.{which}");
        let t = part.ok_or_else(|| DinoError::Missing {
            path: path_str(path),
            key: key.clone(),
            why: "the layer has the other attention projections".into(),
        })?;
        match &shape {
            Some(s) if *s != t.shape => {
                return Err(DinoError::Shape {
                    path: path_str(path),
                    key,
                    found: t.shape,
                    expected: format!("{s:?} (as the query's)"),
                });
            }
            _ => shape = Some(t.shape.clone()),
        }
        data.extend_from_slice(&t.data);
    }
    let mut shape = shape.unwrap_or_default();
    if let Some(rows) = shape.first_mut() {
        *rows *= 3;
    }
    Ok(HostTensor {
        source: format!("encoder.layer.{block}.attention.attention.query.{which}"),
        shape,
        data,
    })
}

/// `config.json` beside a Hugging Face file (or beside any weight file, for a custom model).
fn read_hf_config(path: &Path) -> Result<Option<HfConfig>, DinoError> {
    let Some(cfg) = path.parent().map(|d| d.join("config.json")) else {
        return Ok(None);
    };
    let text = match std::fs::read_to_string(&cfg) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(open_err(&cfg, e)),
    };
    serde_json::from_str(&text)
        .map(Some)
        .map_err(|e| DinoError::Config {
            path: path_str(&cfg),
            message: format!("not a model config: {e}"),
        })
}

fn shape_of<'a>(
    path: &Path,
    layout: Layout,
    tensors: &'a BTreeMap<String, HostTensor>,
    key: &str,
    rank: usize,
) -> Result<&'a [usize], DinoError> {
    let t = tensors.get(key).ok_or_else(|| DinoError::Missing {
        path: path_str(path),
        key: file_key(layout, key),
        why: "every DINOv2 model has it".into(),
    })?;
    if t.shape.len() != rank {
        return Err(DinoError::Shape {
            path: path_str(path),
            key: t.source.clone(),
            found: t.shape.clone(),
            expected: format!("{rank} dimensions"),
        });
    }
    Ok(&t.shape)
}

/// The model's shape from its tensors: width from the patch embedding, depth from the block
/// numbers, the feed-forward kind and width from its first layer, registers and the trained
/// grid from their tables; heads from `config.json` where there is one, else width / 64.
fn infer_config(
    path: &Path,
    tensors: &BTreeMap<String, HostTensor>,
    layout: Layout,
    hf: Option<&HfConfig>,
) -> Result<VitConfig, DinoError> {
    let patch = shape_of(path, layout, tensors, "patch_embed.proj.weight", 4)?;
    if patch[1..] != [3, PATCH, PATCH] {
        return Err(DinoError::Shape {
            path: path_str(path),
            key: file_key(layout, "patch_embed.proj.weight"),
            found: patch.to_vec(),
            expected: format!("[width, 3, {PATCH}, {PATCH}]"),
        });
    }
    let dim = patch[0];
    let depth = (0..)
        .take_while(|i| tensors.contains_key(&format!("blocks.{i}.norm1.weight")))
        .count();
    if depth == 0 {
        return Err(DinoError::Missing {
            path: path_str(path),
            key: file_key(layout, "blocks.0.norm1.weight"),
            why: "a model has at least one block".into(),
        });
    }
    let (ffn, ffn_hidden) = if tensors.contains_key("blocks.0.mlp.w12.weight") {
        let s = shape_of(path, layout, tensors, "blocks.0.mlp.w12.weight", 2)?;
        (Ffn::SwiGlu, s[0] / 2)
    } else {
        let s = shape_of(path, layout, tensors, "blocks.0.mlp.fc1.weight", 2)?;
        (Ffn::Mlp, s[0])
    };
    let registers = match tensors.get("register_tokens") {
        Some(t) if t.shape.len() == 3 => t.shape[1],
        Some(t) => {
            return Err(DinoError::Shape {
                path: path_str(path),
                key: file_key(layout, "register_tokens"),
                found: t.shape.clone(),
                expected: "[1, registers, width]".into(),
            });
        }
        None => 0,
    };
    let pos = shape_of(path, layout, tensors, "pos_embed", 3)?;
    let positions = pos[1].saturating_sub(1);
    let pos_grid = (positions as f64).sqrt().round() as usize;
    if pos_grid * pos_grid != positions || pos_grid == 0 {
        return Err(DinoError::Shape {
            path: path_str(path),
            key: file_key(layout, "pos_embed"),
            found: pos.to_vec(),
            expected: "[1, 1 + n², width] (a square grid and the class token)".into(),
        });
    }
    let heads = match hf.and_then(|c| c.num_attention_heads) {
        Some(h) => h,
        None => dim / HEAD_DIM,
    };
    if heads == 0 || dim % heads != 0 {
        return Err(DinoError::Config {
            path: path_str(path),
            message: format!(
                "width {dim} cannot be split into {heads} attention heads; put the \
                 Hugging Face config.json (num_attention_heads) beside the weights"
            ),
        });
    }
    if let Some(act) = hf.and_then(|c| c.hidden_act.as_deref())
        && ffn == Ffn::Mlp
        && act != "gelu"
    {
        return Err(DinoError::Config {
            path: path_str(path),
            message: format!("hidden_act `{act}`: only `gelu` (the released models') is built"),
        });
    }
    Ok(VitConfig {
        variant: Variant::of(dim, depth),
        dim,
        depth,
        heads,
        ffn_hidden,
        ffn,
        registers,
        pos_grid,
        eps: hf.and_then(|c| c.layer_norm_eps).unwrap_or(1e-6),
        interp: PosInterp::of_source(layout == Layout::Official, registers),
    })
}
