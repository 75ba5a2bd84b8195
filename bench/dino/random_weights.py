#!/usr/bin/env python3
"""Writes a random-initialised DINOv2 of a released size (S/B/L/g, with or without
registers) in the official layout: the shapes, and so the time per forward pass, of the real
`dinov2_vit*14*_pretrain.pth`, without its features. For `x0 bench features` on a machine
that has no copy of the real weights; never for accuracy.

    /tmp/tv/bin/python bench/dino/random_weights.py --variant vits14 --out /tmp/vits14.pth
"""

import argparse
import sys
from pathlib import Path

import torch
from transformers import Dinov2Config, Dinov2Model, Dinov2WithRegistersConfig, Dinov2WithRegistersModel

sys.path.insert(0, str(Path(__file__).parent))
from make_fixture import official_state  # noqa: E402

# Width, blocks, heads, SwiGLU: the released models.
SIZES = {
    "vits14": (384, 12, 6, False),
    "vitb14": (768, 12, 12, False),
    "vitl14": (1024, 24, 16, False),
    "vitg14": (1536, 40, 24, True),
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--variant", choices=sorted(SIZES), default="vits14")
    ap.add_argument("--registers", action="store_true")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    dim, depth, heads, swiglu = SIZES[a.variant]
    kw = dict(
        hidden_size=dim,
        num_hidden_layers=depth,
        num_attention_heads=heads,
        mlp_ratio=4,
        image_size=518,
        patch_size=14,
        use_swiglu_ffn=swiglu,
    )
    torch.manual_seed(0)
    if a.registers:
        model = Dinov2WithRegistersModel(Dinov2WithRegistersConfig(num_register_tokens=4, **kw))
    else:
        model = Dinov2Model(Dinov2Config(**kw))
    torch.save(official_state(model.eval(), a.registers), a.out)
    print(f"wrote {a.out} ({Path(a.out).stat().st_size / 2**20:.0f} MiB)")


if __name__ == "__main__":
    main()
