#!/usr/bin/env python3
"""Reference fixtures for crates/docir-segment/tests/dinov2_reference.rs.

Writes a tiny random DINOv2 (2 blocks, width 32, 2 heads, patch 14, a 4x4 position grid,
i.e. trained at 56x56) in three tensor namings, and the outputs a PyTorch reference gives
for it at two input sizes that are not the trained one (70x70: a 5x5 patch grid, batch 1;
42x84: a 3x6 grid, batch 2), so the position embedding is interpolated, up in both
directions and down in one:

  dinov2_tiny_hf.safetensors            what transformers' `save_pretrained` writes
                                        (`encoder.layer.0.attention.attention.query.weight`)
  dinov2_tiny_transformers5.safetensors `model.state_dict()` saved as it is; transformers >= 5
                                        names its modules `attention.q_proj` ... `o_proj`
  dinov2_tiny_original.safetensors      the facebookresearch/dinov2 naming (`blocks.0.attn.qkv`),
                                        converted here from the same tensors (q, k, v concatenated)
  dinov2_tiny_config.json               the transformers config (shape of the model)
  dinov2_tiny_expected.safetensors      inputs and expected outputs:
      input.<H>x<W>                          normalised images (B, 3, H, W)
      <convention>.<H>x<W>.block.<i>         output of block i, all tokens, before the final norm
      <convention>.<H>x<W>.last_hidden_state final LayerNorm of the last block (class token first)

The two conventions differ only in how the position embedding is resized:

  hf        transformers' Dinov2Model as it is: bicubic (align_corners=False) to the target
            grid size, i.e. a scale factor of n / M.
  original  the same transformers model with its position-embedding resize replaced by the
            original release's: bicubic with the scale factor (n + 0.1) / M passed to
            `interpolate` (its `interpolate_offset`, 0.1; output size floor(M * scale) = n),
            rows along the image height. This is a reimplementation of what
            facebookresearch/dinov2's `interpolate_pos_encoding` computes (the tensors are the
            same; only this resize differs between the two codes), not that repository's
            code, which is not installed here.

Every parameter is random (normal, seeded), including the layer norms, layer scales and
biases, and the position embedding has unit scale, so each term and the interpolation
convention show in the outputs.

Made with: Python 3.11.7, torch 2.15.0+cu132 (run on the CPU), transformers 5.27.1,
safetensors 0.8.0, numpy 2.4.6.

Regenerate (from the repository root):
    python -m venv /tmp/torch-venv && /tmp/torch-venv/bin/pip install torch transformers safetensors numpy
    /tmp/torch-venv/bin/python scripts/dinov2_reference.py
then `cargo test -p docir-segment --test dinov2_reference`. Other versions may change the
random draws (new fixtures, same test) or transformers' resize (the test then fails, as it
should).
"""
import argparse
import json
import math
import os
import shutil
import tempfile

import torch
import torch.nn.functional as F
import transformers
from safetensors.torch import save_file
from transformers import Dinov2Config, Dinov2Model

FIXTURES = os.path.join(
    os.path.dirname(os.path.abspath(__file__)), "..", "crates", "docir-segment", "tests", "fixtures"
)
SIZES = [((70, 70), 1), ((42, 84), 2)]
OFFSET = 0.1


def tiny_model(seed):
    cfg = Dinov2Config(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        mlp_ratio=4,
        patch_size=14,
        image_size=56,
        layer_norm_eps=1e-6,
        hidden_act="gelu",
        qkv_bias=True,
    )
    model = Dinov2Model(cfg).eval()
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            r = torch.randn(p.shape, generator=g)
            if name.endswith("position_embeddings") or name.endswith("cls_token"):
                p.copy_(r)
            elif "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.2 * r)
            elif "lambda1" in name:
                p.copy_(0.5 + 0.2 * r)
            elif name.endswith("bias"):
                p.copy_(0.1 * r)
            else:
                fan_in = p[0].numel()
                p.copy_(r / math.sqrt(fan_in))
    return model


def original_resize(embeddings_module):
    """The original release's position-embedding resize, in place of transformers' own."""

    def resize(embeddings, height, width):
        pos = embeddings_module.position_embeddings
        n_patches = embeddings.shape[1] - 1
        n_pos = pos.shape[1] - 1
        if n_patches == n_pos and height == width:
            return pos
        m = int(math.sqrt(n_pos))
        p = embeddings_module.patch_embeddings.patch_size[0]
        rows, cols = height // p, width // p
        grid = pos[:, 1:].reshape(1, m, m, -1).permute(0, 3, 1, 2).float()
        grid = F.interpolate(
            grid,
            scale_factor=((rows + OFFSET) / m, (cols + OFFSET) / m),
            mode="bicubic",
            align_corners=False,
        )
        assert grid.shape[-2:] == (rows, cols), grid.shape
        grid = grid.permute(0, 2, 3, 1).reshape(1, rows * cols, -1).to(pos.dtype)
        return torch.cat((pos[:, :1], grid), dim=1)

    return resize


def to_original_names(sd):
    """transformers >= 5 module names -> facebookresearch/dinov2 names."""
    out = {}
    fixed = {
        "embeddings.cls_token": "cls_token",
        "embeddings.mask_token": "mask_token",
        "embeddings.position_embeddings": "pos_embed",
        "embeddings.patch_embeddings.projection.weight": "patch_embed.proj.weight",
        "embeddings.patch_embeddings.projection.bias": "patch_embed.proj.bias",
        "layernorm.weight": "norm.weight",
        "layernorm.bias": "norm.bias",
    }
    for k, v in sd.items():
        if k in fixed:
            out[fixed[k]] = v
            continue
        assert k.startswith("encoder.layer."), k
        i, rest = k[len("encoder.layer."):].split(".", 1)
        b = f"blocks.{i}"
        if rest.startswith("attention.q_proj."):
            wb = rest.rsplit(".", 1)[1]
            qkv = [sd[f"encoder.layer.{i}.attention.{x}_proj.{wb}"] for x in "qkv"]
            out[f"{b}.attn.qkv.{wb}"] = torch.cat(qkv, 0)
        elif rest.startswith(("attention.k_proj.", "attention.v_proj.")):
            continue
        elif rest.startswith("attention.o_proj."):
            out[f"{b}.attn.proj.{rest.rsplit('.', 1)[1]}"] = v
        elif rest == "layer_scale1.lambda1":
            out[f"{b}.ls1.gamma"] = v
        elif rest == "layer_scale2.lambda1":
            out[f"{b}.ls2.gamma"] = v
        else:
            # norm1, norm2, mlp.fc1, mlp.fc2 have the same names in both.
            out[f"{b}.{rest}"] = v
    return out


def outputs(model, x, prefix, into):
    with torch.no_grad():
        o = model(pixel_values=x, output_hidden_states=True)
    # hidden_states[0] is the embedding, [i + 1] the output of block i.
    for i, h in enumerate(o.hidden_states[1:]):
        into[f"{prefix}.block.{i}"] = h.contiguous()
    into[f"{prefix}.last_hidden_state"] = o.last_hidden_state.contiguous()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=FIXTURES)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    torch.manual_seed(args.seed)
    model = tiny_model(args.seed)
    sd = {k: v.contiguous() for k, v in model.state_dict().items()}
    assert any(".attention.q_proj." in k for k in sd), "transformers < 5: no q_proj names"

    with tempfile.TemporaryDirectory() as tmp:
        model.save_pretrained(tmp)
        shutil.copy(os.path.join(tmp, "model.safetensors"), os.path.join(args.out, "dinov2_tiny_hf.safetensors"))
        with open(os.path.join(tmp, "config.json")) as f:
            config = json.load(f)
        # What was saved loads back to the same model.
        back = Dinov2Model.from_pretrained(tmp).eval()
    with open(os.path.join(args.out, "dinov2_tiny_config.json"), "w") as f:
        json.dump(config, f, indent=2, sort_keys=True)
        f.write("\n")
    save_file(sd, os.path.join(args.out, "dinov2_tiny_transformers5.safetensors"))
    save_file(to_original_names(sd), os.path.join(args.out, "dinov2_tiny_original.safetensors"))

    g = torch.Generator().manual_seed(args.seed + 1)
    expected = {}
    for (h, w), batch in SIZES:
        x = torch.randn((batch, 3, h, w), generator=g)
        key = f"{h}x{w}"
        expected[f"input.{key}"] = x
        outputs(model, x, f"hf.{key}", expected)
        check = {}
        outputs(back, x, "back", check)
        assert torch.equal(check["back.last_hidden_state"], expected[f"hf.{key}.last_hidden_state"])
    model.embeddings.interpolate_pos_encoding = original_resize(model.embeddings)
    for (h, w), _ in SIZES:
        key = f"{h}x{w}"
        outputs(model, expected[f"input.{key}"], f"original.{key}", expected)
        d = (expected[f"original.{key}.last_hidden_state"] - expected[f"hf.{key}.last_hidden_state"]).abs().max()
        print(f"{key}: the two conventions differ by up to {d:.3f} after the last norm")
    save_file(expected, os.path.join(args.out, "dinov2_tiny_expected.safetensors"))
    total = sum(os.path.getsize(os.path.join(args.out, f)) for f in os.listdir(args.out) if f.startswith("dinov2_tiny"))
    print(f"torch {torch.__version__}, transformers {transformers.__version__}: {total} bytes in {args.out}")


if __name__ == "__main__":
    main()
