#!/usr/bin/env python3
"""PyTorch CPU reference for `cargo run --release -p docir-segment --example bench_vit`.

Times a DINOv2 ViT-S/14 backbone forward (patch embedding, class token, bicubically
interpolated position embedding from a 37x37 grid, 12 pre-norm blocks with layer scale,
erf GELU, final LayerNorm; random weights: latency does not depend on them) at the same
shapes as the Rust example: 224^2 and 112^2, batch 1 and 2. Attention is PyTorch's
`scaled_dot_product_attention` (what transformers' Dinov2 uses by default).

Each shape: 3 warm-up calls, then --reps timed runs of --secs seconds each (calls back to
back); the figure is the median over the runs of each run's mean ms per call, as in the
Rust example. Prints a table, and a JSON object as the last line.

Usage: python scripts/bench_vit_torch.py [--threads 2] [--secs 1.5] [--reps 3] [--sizes 224 112]
       [--bf16] [--backward N [--train-batch 8]]
Needs: numpy, torch (CPU is enough).
"""
import argparse
import json
import statistics
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


class Block(nn.Module):
    def __init__(self, d=384, heads=6, mlp=4):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(d, eps=1e-6)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.ls1 = nn.Parameter(torch.ones(d))
        self.norm2 = nn.LayerNorm(d, eps=1e-6)
        self.fc1 = nn.Linear(d, mlp * d)
        self.fc2 = nn.Linear(mlp * d, d)
        self.ls2 = nn.Parameter(torch.ones(d))

    def forward(self, x):
        b, n, c = x.shape
        qkv = self.qkv(self.norm1(x)).reshape(b, n, 3, self.heads, c // self.heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)
        a = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, c)
        x = x + self.proj(a) * self.ls1
        return x + self.fc2(F.gelu(self.fc1(self.norm2(x)))) * self.ls2


class ViT(nn.Module):
    def __init__(self, d=384, depth=12, patch=14, grid=37):
        super().__init__()
        self.patch = patch
        self.grid = grid
        self.patch_embed = nn.Conv2d(3, d, patch, patch)
        self.cls_token = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.pos_embed = nn.Parameter(torch.randn(1, 1 + grid * grid, d) * 0.02)
        self.blocks = nn.Sequential(*[Block(d) for _ in range(depth)])
        self.norm = nn.LayerNorm(d, eps=1e-6)

    def pos(self, gh, gw):
        # DINOv2's interpolate_pos_encoding (original release: scale (n + 0.1) / M).
        m, d = self.grid, self.pos_embed.shape[-1]
        g = self.pos_embed[:, 1:].reshape(1, m, m, d).permute(0, 3, 1, 2)
        g = F.interpolate(g, scale_factor=((gh + 0.1) / m, (gw + 0.1) / m), mode="bicubic",
                          align_corners=False)
        return torch.cat([self.pos_embed[:, :1], g.permute(0, 2, 3, 1).reshape(1, -1, d)], 1)

    def forward(self, x):
        b, _, h, w = x.shape
        t = self.patch_embed(x).flatten(2).transpose(1, 2)
        t = torch.cat([self.cls_token.expand(b, -1, -1), t], 1)
        t = t + self.pos(h // self.patch, w // self.patch)
        return self.norm(self.blocks(t))


def time_shape(m, x, secs, reps):
    for _ in range(3):
        m(x)
    runs = []
    for _ in range(max(reps, 1)):
        t = time.perf_counter()
        n = 0
        while n == 0 or time.perf_counter() - t < secs:
            m(x)
            n += 1
        runs.append((time.perf_counter() - t) * 1e3 / n)
    return statistics.median(runs)


def backward(m, a):
    n = min(a.backward, len(m.blocks))
    first = len(m.blocks) - n
    trained = [p for b in m.blocks[first:] for p in b.parameters()] + list(m.norm.parameters())
    for p in m.parameters():
        p.requires_grad_(False)
    for p in trained:
        p.requires_grad_(True)
    rows = []
    print("| input | batch | blocks trained | torch ms / step (forward + backward) |")
    print("| --- | --- | --- | --- |")
    for s in a.sizes:
        x = torch.randn(a.train_batch, 3, s, s)
        with torch.no_grad():
            b, _, h, w = x.shape
            t = m.patch_embed(x).flatten(2).transpose(1, 2)
            t = torch.cat([m.cls_token.expand(b, -1, -1), t], 1) + m.pos(h // m.patch, w // m.patch)
            tok = m.blocks[:first](t)

        def step(bf16=False):
            for p in trained:
                p.grad = None
            # autocast: the linear layers' products in bf16, parameters and loss in f32.
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                out = m.norm(m.blocks[first:](tok))[:, 1:]
                loss = out.float().square().mean()
            loss.backward()

        ms = time_shape(lambda _x: step(), None, a.secs, a.reps)
        row = {"size": s, "batch": a.train_batch, "blocks": n, "ms_per_step": round(ms, 1)}
        line = f"| {s}² | {a.train_batch} | {n} | {ms:.1f}"
        if a.bf16:
            ms_bf16 = time_shape(lambda _x: step(True), None, a.secs, a.reps)
            row["ms_per_step_bf16"] = round(ms_bf16, 1)
            line += f" (bf16 autocast: {ms_bf16:.1f})"
        print(line + " |", flush=True)
        rows.append(row)
    print(json.dumps({"impl": "torch", "bench": "backward", "torch": torch.__version__,
                      "model": "vits14", "threads": a.threads, "secs": a.secs, "reps": a.reps,
                      "results": rows}))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--secs", type=float, default=1.5)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--sizes", type=int, nargs="+", default=[224, 112])
    p.add_argument("--bf16", action="store_true",
                   help="also time under torch.autocast('cpu', torch.bfloat16): oneDNN's bf16 "
                        "products (AMX where the CPU has it), as candle's --bf16")
    p.add_argument("--backward", type=int, default=0,
                   help="instead time a fine-tuning step of the last N blocks + final norm "
                        "(forward and backward of a mean-square loss; earlier blocks cached), "
                        "as bench_vit --backward N")
    p.add_argument("--train-batch", type=int, default=8)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    m = ViT().eval()
    if a.backward > 0:
        return backward(m, a)
    rows = []
    print("| input | batch | torch ms | torch ms (bf16 autocast) |")
    print("| --- | --- | --- | --- |")
    with torch.inference_mode():
        for s in a.sizes:
            for b in (1, 2):
                x = torch.randn(b, 3, s, s)
                ms = time_shape(m, x, a.secs, a.reps)
                row = {"size": s, "batch": b, "ms_per_call": round(ms, 1)}
                if a.bf16:
                    with torch.autocast("cpu", dtype=torch.bfloat16):
                        row["ms_per_call_bf16"] = round(time_shape(m, x, a.secs, a.reps), 1)
                print(f"| {s}² | {b} | {ms:.1f} | {row.get('ms_per_call_bf16', '-')} |",
                      flush=True)
                rows.append(row)
    print(json.dumps({"impl": "torch", "torch": torch.__version__, "model": "vits14",
                      "threads": a.threads, "secs": a.secs, "reps": a.reps, "results": rows}))


if __name__ == "__main__":
    main()
