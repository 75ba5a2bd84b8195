#!/usr/bin/env python3
"""Builds the DINOv2 test fixture of `dino/tests/`: two small random-initialised DINOv2
models, each in both key layouts, and the outputs PyTorch (Hugging Face `transformers`)
gives for fixed inputs. Run once, by hand, when the fixture must change; the tests never run
Python.

    python3 -m venv /tmp/tv && /tmp/tv/bin/pip install torch transformers safetensors "numpy<2"
    /tmp/tv/bin/python bench/dino/make_fixture.py dino/tests/fixtures

Models (random weights; the tests check structure and numerics, not features):
- `tiny`: width 32, 2 heads, 2 blocks, GELU MLP, no registers, trained on a 4 × 4 grid.
  Hugging Face layout (`hf/model.safetensors`, f32) and official layout (`official/model.pth`).
- `tiny-reg`: width 16, 2 heads, 1 block, SwiGLU feed-forward, 4 registers, 4 × 4 grid.
  Hugging Face layout in f16 (the reader converts) and official layout in f32.

Each model folder has the Hugging Face `config.json` (the official release has none; the
reader takes the head count from it where it is there).

`reference.safetensors` holds, per model, layout and input, the class token and the patch
tokens after the last block and after block 1 (both through the final norm). The inputs are
not stored: input k of shape (n, 3, h, w) has value sin(0.013 (k + 1) i + k) · 2 at flat
index i, which the Rust tests make the same way.

The official layout resizes the positional grid with a scale factor (n + 0.1) / grid and no
antialiasing (registers: by size, antialiased), `Dinov2Model` by size without antialiasing;
the official references are computed with the model's resize replaced by the official one.
"""

import json
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import save_file
from transformers import (
    Dinov2Config,
    Dinov2Model,
    Dinov2WithRegistersConfig,
    Dinov2WithRegistersModel,
)

# (name, shape): the inputs every model is run on.
INPUTS = [
    ("native", (2, 3, 56, 56)),  # the trained 4 x 4 grid: no resize
    ("wide", (1, 3, 42, 70)),  # 3 x 5: non-square, resized
    ("large", (1, 3, 84, 84)),  # 6 x 6: square, resized
]


def make_input(k, shape):
    n = int(np.prod(shape))
    i = np.arange(n, dtype=np.float64)
    return torch.from_numpy((np.sin(0.013 * (k + 1) * i + k) * 2.0).astype(np.float32)).reshape(shape)


def randomise(model, seed):
    """Every parameter random, so that no norm, bias or layer scale is trivially 1 or 0."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            r = torch.randn(p.shape, generator=g)
            if name.endswith("lambda1"):
                p.copy_(0.5 + r.abs())
            elif "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.2 * r)
            elif name.endswith("bias"):
                p.copy_(0.1 * r)
            elif p.dim() >= 2:
                p.copy_(r / np.sqrt(p.shape[1] if p.dim() == 2 else p[0].numel()))
            else:
                p.copy_(r)


def official_state(model, registers):
    """The model's weights renamed to the official layout (query, key, value fused)."""
    sd = {k: v.detach().clone().float() for k, v in model.state_dict().items()}
    out = {
        "cls_token": sd["embeddings.cls_token"],
        "pos_embed": sd["embeddings.position_embeddings"],
        "mask_token": sd["embeddings.mask_token"],
        "patch_embed.proj.weight": sd["embeddings.patch_embeddings.projection.weight"],
        "patch_embed.proj.bias": sd["embeddings.patch_embeddings.projection.bias"],
        "norm.weight": sd["layernorm.weight"],
        "norm.bias": sd["layernorm.bias"],
    }
    if registers:
        out["register_tokens"] = sd["embeddings.register_tokens"]
    names = {
        "norm1": "norm1",
        "norm2": "norm2",
        "attention.output.dense": "attn.proj",
        "mlp.fc1": "mlp.fc1",
        "mlp.fc2": "mlp.fc2",
        "mlp.weights_in": "mlp.w12",
        "mlp.weights_out": "mlp.w3",
    }
    for i in range(model.config.num_hidden_layers):
        hf = f"encoder.layer.{i}."
        off = f"blocks.{i}."
        for which in ("weight", "bias"):
            parts = [sd[f"{hf}attention.attention.{p}.{which}"] for p in ("query", "key", "value")]
            out[f"{off}attn.qkv.{which}"] = torch.cat(parts, 0)
            for a, b in names.items():
                if f"{hf}{a}.{which}" in sd:
                    out[f"{off}{b}.{which}"] = sd[f"{hf}{a}.{which}"]
        out[f"{off}ls1.gamma"] = sd[f"{hf}layer_scale1.lambda1"]
        out[f"{off}ls2.gamma"] = sd[f"{hf}layer_scale2.lambda1"]
    return {k: v.contiguous() for k, v in out.items()}


def official_resize(embeddings_module):
    """The official release's positional resize (no registers): scale factor (n + 0.1) / grid."""

    def resize(embeddings, height, width):
        pos = embeddings_module.position_embeddings
        positions = pos.shape[1] - 1
        grid = int(round(positions**0.5))
        rows, cols = height // 14, width // 14
        if positions == embeddings.shape[1] - 1 and height == width:
            return pos
        dim = pos.shape[-1]
        patch = pos[:, 1:].reshape(1, grid, grid, dim).permute(0, 3, 1, 2)
        patch = F.interpolate(
            patch,
            scale_factor=((rows + 0.1) / grid, (cols + 0.1) / grid),
            mode="bicubic",
            antialias=False,
        )
        assert patch.shape[-2:] == (rows, cols), patch.shape
        patch = patch.permute(0, 2, 3, 1).reshape(1, -1, dim)
        return torch.cat((pos[:, :1], patch), dim=1)

    return resize


def outputs(model, tag, refs):
    """Class and patch tokens after the last block and after block 1, both normed."""
    prefix = 1 + getattr(model.config, "num_register_tokens", 0)
    for k, (name, shape) in enumerate(INPUTS):
        x = make_input(k, shape)
        with torch.no_grad():
            o = model(pixel_values=x, output_hidden_states=True)
        last = o.last_hidden_state
        first = model.layernorm(o.hidden_states[1])
        for layer, t in (("last", last), ("1", first)):
            refs[f"{tag}.{name}.{layer}.cls"] = t[:, 0].contiguous()
            refs[f"{tag}.{name}.{layer}.patches"] = t[:, prefix:].contiguous()


def write_config(model, folder):
    folder.mkdir(parents=True, exist_ok=True)
    model.config.to_json_file(str(folder / "config.json"))


def main(out):
    out = Path(out)
    refs = {}

    cfg = Dinov2Config(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        mlp_ratio=4,
        image_size=56,
        patch_size=14,
    )
    torch.manual_seed(0)
    tiny = Dinov2Model(cfg).eval()
    randomise(tiny, 1)
    (out / "tiny/hf").mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in tiny.state_dict().items()}, str(out / "tiny/hf/model.safetensors"))
    write_config(tiny, out / "tiny/hf")
    (out / "tiny/official").mkdir(parents=True, exist_ok=True)
    torch.save(official_state(tiny, False), str(out / "tiny/official/model.pth"))
    write_config(tiny, out / "tiny/official")
    outputs(tiny, "tiny.hf", refs)
    tiny.embeddings.interpolate_pos_encoding = official_resize(tiny.embeddings)
    outputs(tiny, "tiny.official", refs)

    rcfg = Dinov2WithRegistersConfig(
        hidden_size=16,
        num_hidden_layers=1,
        num_attention_heads=2,
        mlp_ratio=4,
        image_size=56,
        patch_size=14,
        use_swiglu_ffn=True,
        num_register_tokens=4,
    )
    torch.manual_seed(0)
    reg = Dinov2WithRegistersModel(rcfg).eval()
    randomise(reg, 2)
    # The Hugging Face copy is stored in f16; the model the references come from has the
    # same rounded weights, so both layouts are checked against one set of outputs.
    with torch.no_grad():
        for p in reg.parameters():
            p.copy_(p.half().float())
    (out / "tiny-reg/hf").mkdir(parents=True, exist_ok=True)
    save_file(
        {k: v.half().contiguous() for k, v in reg.state_dict().items()},
        str(out / "tiny-reg/hf/model.safetensors"),
    )
    write_config(reg, out / "tiny-reg/hf")
    (out / "tiny-reg/official").mkdir(parents=True, exist_ok=True)
    torch.save(official_state(reg, True), str(out / "tiny-reg/official/model.pth"))
    write_config(reg, out / "tiny-reg/official")
    outputs(reg, "tiny-reg", refs)

    save_file(refs, str(out / "reference.safetensors"))
    meta = {
        "inputs": [{"name": n, "shape": list(s)} for n, s in INPUTS],
        "torch": torch.__version__,
        "transformers": __import__("transformers").__version__,
    }
    (out / "reference.json").write_text(json.dumps(meta, indent=1) + "\n")
    total = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print(f"wrote {out} ({total / 1024:.0f} KiB)")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "dino/tests/fixtures")
