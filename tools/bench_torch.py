#!/usr/bin/env python3
"""The PyTorch baseline for `travpro bench --model vitb16-512`: the same network (transformers
DINOv3ViTModel ViT-B/16 at 512², 4 registers, + TravPro heads: adaptive average pool to 15×28,
φ = GELU(proj, C′ = 64), π = σ(nonground·φ), d = preference·φ), eager mode (no torch.compile,
transformers' default attention = SDPA), random weights.

Timed like travpro's latency: a batch of uint8 RGB frames on the host → device → normalise →
model → heads → π and d back on the host, synchronised. Also reports the model alone.

    python3 tools/bench_torch.py --device cuda --batch 1,8 --dtype fp32,fp16 --json out.json
    python3 tools/bench_torch.py --device cpu --batch 1 --dtype fp32 --iters 2   # information only
"""
import argparse
import json
import statistics
import sys
import time

import torch
import torch.nn.functional as F
from transformers import DINOv3ViTConfig, DINOv3ViTModel

MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)


class Student(torch.nn.Module):
    def __init__(self, grid=(15, 28), channels=64):
        super().__init__()
        self.cfg = DINOv3ViTConfig(
            hidden_size=768, num_hidden_layers=12, num_attention_heads=12, intermediate_size=3072,
            patch_size=16, num_register_tokens=4, image_size=[512, 512], rope_theta=100.0,
            layer_norm_eps=1e-5, query_bias=True, key_bias=False, value_bias=True, proj_bias=True,
            mlp_bias=True, hidden_act="gelu", use_gated_mlp=False)
        self.backbone = DINOv3ViTModel(self.cfg)
        self.grid = grid
        self.proj = torch.nn.Linear(768, channels)
        self.nonground = torch.nn.Linear(channels, 1)
        self.preference = torch.nn.Linear(channels, 1)
        self.register_buffer("mean", torch.tensor(MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(STD).view(1, 3, 1, 1))

    def forward(self, frames_u8):
        # [B, H, W, 3] uint8 → normalised [B, 3, H, W]
        x = frames_u8.permute(0, 3, 1, 2).to(self.mean.dtype) / 255.0
        x = (x - self.mean) / self.std
        return self.model(x)

    def model(self, x):
        last = self.backbone(pixel_values=x).last_hidden_state
        b, n, d = last.shape
        r1 = 1 + self.cfg.num_register_tokens
        hp, wp = 512 // 16, 512 // 16
        t = last[:, r1:, :].transpose(1, 2).reshape(b, d, hp, wp)
        t = F.adaptive_avg_pool2d(t, self.grid).permute(0, 2, 3, 1)
        phi = F.gelu(self.proj(t))
        return torch.sigmoid(self.nonground(phi))[..., 0], self.preference(phi)[..., 0]


def timed(fn, iters, warmup, sync):
    for _ in range(warmup):
        fn()
    sync()
    out = []
    for _ in range(iters):
        t = time.perf_counter()
        fn()
        sync()
        out.append(time.perf_counter() - t)
    out.sort()
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batch", default="1,8")
    ap.add_argument("--dtype", default="fp32,fp16")
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--json", help="write the results here")
    a = ap.parse_args()
    dev = torch.device(a.device)
    torch.manual_seed(0)
    cuda = dev.type == "cuda"
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    if cuda:
        # plain fp32 matmuls (no TF32), as travpro's f32 path computes
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
    results = []
    name = torch.cuda.get_device_name(dev) if cuda else "cpu"
    for dt in a.dtype.split(","):
        dtype = {"fp32": torch.float32, "fp16": torch.float16}[dt]
        if dtype == torch.float16 and not cuda:
            print("fp16 skipped on cpu", file=sys.stderr)
            continue
        m = Student().to(dev, dtype).eval()
        for b in [int(s) for s in a.batch.split(",")]:
            frames = torch.randint(0, 256, (b, 512, 512, 3), dtype=torch.uint8)
            if cuda:
                frames = frames.pin_memory()
            x_dev = torch.randn(b, 3, 512, 512, device=dev, dtype=dtype)

            def end_to_end():
                with torch.inference_mode():
                    pi, d = m(frames.to(dev, non_blocking=True))
                    return pi.float().cpu(), d.float().cpu()

            def model_only():
                with torch.inference_mode():
                    return m.model(x_dev)

            e2e = timed(end_to_end, a.iters, a.warmup, sync)
            mo = timed(model_only, a.iters, a.warmup, sync)
            mem = torch.cuda.max_memory_allocated(dev) if cuda else 0
            r = {
                "framework": "pytorch-eager", "device": name, "dtype": dt, "batch": b,
                "p50_ms": 1e3 * statistics.median(e2e), "p90_ms": 1e3 * e2e[int(0.9 * (len(e2e) - 1))],
                "images_per_s": b / statistics.median(e2e),
                "model_p50_ms": 1e3 * statistics.median(mo), "peak_mem_bytes": mem,
                "torch": torch.__version__,
            }
            results.append(r)
            print(f"torch {dt} batch {b}: p50 {r['p50_ms']:.2f} ms p90 {r['p90_ms']:.2f} ms "
                  f"{r['images_per_s']:.1f} images/s (model alone {r['model_p50_ms']:.2f} ms)", flush=True)
        m = None  # free the model before the next dtype (a `del` confuses closures' linting)
        if cuda:
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats(dev)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
