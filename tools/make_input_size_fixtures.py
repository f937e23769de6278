#!/usr/bin/env python3
"""Writes tests/fixtures/input_size/: fixture A's student (tests/fixtures/a_hd48_reg4, PEFT LoRA
unmerged) run by PyTorch in float64 at another input size than its native 64 × 96, for the
`--input-size` test: DINOv3's RoPE takes any patch grid, the output grid stays, and the pooling
windows adapt (48 × 80: a 3 × 5 patch grid pooled to the 3 × 4 output grid).

The images are fixture A's, resized by PIL (bilinear) to the new size and saved, so travpro scores
exactly these pixels (no resize on either side).

    python tools/make_input_size_fixtures.py

Requires: torch transformers peft safetensors pillow numpy
"""
import os

import numpy as np
import torch
import torch.nn.functional as F
from peft import PeftModel
from PIL import Image
from safetensors.torch import load_file, save_file
from transformers import DINOv3ViTModel

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SRC = os.path.join(ROOT, "tests", "fixtures", "a_hd48_reg4")
OUT = os.path.join(ROOT, "tests", "fixtures", "input_size")
MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
SIZE = (48, 80)  # h, w
GRID = (3, 4)


def main():
    os.makedirs(OUT, exist_ok=True)
    base = DINOv3ViTModel.from_pretrained(os.path.join(SRC, "backbone"))
    net = PeftModel.from_pretrained(base, os.path.join(SRC, "lora")).double().eval()
    cfg = base.config
    heads = {k: v.double() for k, v in load_file(os.path.join(SRC, "heads.safetensors")).items()}
    imgs = []
    for i in range(2):
        im = Image.open(os.path.join(SRC, f"img{i}.png")).convert("RGB")
        im = im.resize((SIZE[1], SIZE[0]), Image.BILINEAR)
        im.save(os.path.join(OUT, f"img{i}.png"))
        imgs.append(np.asarray(im))
    u8 = np.stack(imgs)
    x = (u8.astype(np.float32) / np.float32(255.0) - MEAN) / STD
    x = torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2))).double()
    with torch.no_grad():
        last = net(pixel_values=x).last_hidden_state
        b, _, d = last.shape
        r1 = 1 + cfg.num_register_tokens
        hp, wp = SIZE[0] // cfg.patch_size, SIZE[1] // cfg.patch_size
        t = last[:, r1:, :].transpose(1, 2).reshape(b, d, hp, wp)
        t = F.adaptive_avg_pool2d(t, GRID).permute(0, 2, 3, 1)
        phi = F.gelu(t @ heads["proj.weight"].T + heads["proj.bias"])
        pi = torch.sigmoid(phi @ heads["nonground.weight"].T + heads["nonground.bias"])[..., 0]
        dd = (phi @ heads["preference.weight"].T + heads["preference.bias"])[..., 0]
    save_file({"nonground": pi.float().contiguous(), "preference": dd.float().contiguous(),
               "features": phi.float().contiguous()}, os.path.join(OUT, "expected.safetensors"))
    print(f"wrote {OUT}: {SIZE[0]}x{SIZE[1]} → grid {GRID}")


if __name__ == "__main__":
    main()
