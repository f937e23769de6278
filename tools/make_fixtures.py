#!/usr/bin/env python3
"""Generates travpro's parity fixtures with the reference implementation.

The truth is PyTorch: transformers' DINOv3ViTModel + peft LoRA (unmerged: the forward pass goes
through PEFT's LoRA layers, so travpro's merge is tested too) + the TravPro heads written out in
torch below. Every parameter is randomized, LoRA B included (PEFT initializes it to zero).

    python tools/make_fixtures.py            # small fixtures + the full-size expected outputs
    python tools/make_fixtures.py --skip-vitb

Writes tests/fixtures/<name>/ (backbone/, lora/, heads.safetensors, site.safetensors, images,
expected.safetensors) and tests/fixtures/vitb16_512/expected.safetensors, whose weights are not
stored: both this script and the Rust test derive them from the counter-based hash in
`seeded()` (src/seed.rs is its twin). Also writes tests/fixtures/resize/ (PIL resize truth) and
an untrained model's parts under target/demo-parts/ (the demo model before the mini run's student
replaced it; tools/make_demo.sh no longer reads them).

Requires: torch transformers peft safetensors pillow numpy
"""
import argparse
import json
import math
import os
import shutil
import sys

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from safetensors.torch import save_file
from transformers import DINOv3ViTConfig, DINOv3ViTModel

import peft
from peft import LoraConfig, get_peft_model

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIX = os.path.join(ROOT, "tests", "fixtures")
MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)

# ---------------------------------------------------------------- the seed formula (src/seed.rs)
M64 = (1 << 64) - 1
GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def fnv1a64(s):
    h = 0xCBF29CE484222325
    for b in s.encode():
        h ^= b
        h = (h * 0x100000001B3) & M64
    return h


def unit(name, n):
    """u(name, i) for i < n: uniform [0, 1), exactly as src/seed.rs computes it."""
    with np.errstate(over="ignore"):
        i = np.arange(n, dtype=np.uint64)
        z = np.uint64(fnv1a64(name)) ^ (i * GOLDEN)
        z = z + GOLDEN
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(40)).astype(np.float32) / np.float32(16777216.0)


def seeded(name, shape, scale, offset=0.0):
    n = int(np.prod(shape)) if len(shape) else 1
    u = unit(name, n)
    v = (np.float32(2.0) * u - np.float32(1.0)) * np.float32(scale) + np.float32(offset)
    return torch.from_numpy(v.astype(np.float32).reshape(shape))


def seeded_scale(name, shape):
    """(scale, offset) per tensor kind; must match core/src/model/synthetic.rs."""
    if name.endswith("layer_scale1.lambda1") or name.endswith("layer_scale2.lambda1"):
        return 0.05, 0.1
    if "norm" in name.split(".")[-2] and name.endswith(".weight"):
        return 0.2, 1.0
    if name.endswith(".bias"):
        return 0.1, 0.0
    if name.endswith("cls_token") or name.endswith("register_tokens"):
        return 1.0, 0.0
    if name.endswith(".weight"):
        fan_in = int(np.prod(shape[1:]))
        return math.sqrt(3.0 / fan_in), 0.0
    raise ValueError(name)


# ---------------------------------------------------------------- the reference student


def canonical(name):
    """HF parameter name → travpro canonical name (drops the encoder's `model.`)."""
    return name.replace("model.layer.", "layer.", 1) if name.startswith("model.layer.") else name


def heads_forward(last, cfg, heads, grid):
    """Patch tokens → adaptive_avg_pool2d → φ = GELU(proj) → π, d (and φ)."""
    b, n, d = last.shape
    r1 = 1 + cfg.num_register_tokens
    hp = cfg.image_size[0] // cfg.patch_size
    wp = cfg.image_size[1] // cfg.patch_size
    x = last[:, r1:, :].transpose(1, 2).reshape(b, d, hp, wp)
    x = F.adaptive_avg_pool2d(x, grid).permute(0, 2, 3, 1)
    phi = F.gelu(x @ heads["proj.weight"].T + heads["proj.bias"])
    pi = torch.sigmoid(phi @ heads["nonground.weight"].T + heads["nonground.bias"])[..., 0]
    dd = (phi @ heads["preference.weight"].T + heads["preference.bias"])[..., 0]
    return pi, dd, phi


def pixels(u8):
    """[B, H, W, 3] uint8 → normalized pixel_values [B, 3, H, W] float32."""
    x = (u8.astype(np.float32) / np.float32(255.0) - MEAN) / STD
    return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))


def randomize(model, gen):
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("mask_token"):
                continue
            if "layer_scale" in name:
                p.copy_(0.1 + 0.5 * torch.rand(p.shape, generator=gen))
            elif ("norm" in name) and name.endswith("weight"):
                p.copy_(1.0 + 0.2 * torch.randn(p.shape, generator=gen))
            elif name.endswith("bias"):
                p.copy_(0.2 * torch.randn(p.shape, generator=gen))
            elif "lora_B" in name:
                p.copy_(0.3 * torch.randn(p.shape, generator=gen))
            elif p.dim() >= 2 and "token" not in name:
                fan_in = int(np.prod(p.shape[1:]))
                p.copy_(torch.randn(p.shape, generator=gen) / math.sqrt(fan_in))
            else:
                p.copy_(torch.randn(p.shape, generator=gen))


def make_small(name, cfg_kw, lora_kw, grid, channels, n_images, seed, site=True):
    out = os.path.join(FIX, name)
    shutil.rmtree(out, ignore_errors=True)
    os.makedirs(out)
    gen = torch.Generator().manual_seed(seed)
    cfg = DINOv3ViTConfig(**cfg_kw)
    model = DINOv3ViTModel(cfg).eval()
    randomize(model, gen)
    model.save_pretrained(os.path.join(out, "backbone"), safe_serialization=True)
    d = cfg.hidden_size
    heads = {
        "proj.weight": torch.randn(channels, d, generator=gen) / math.sqrt(d),
        "proj.bias": 0.2 * torch.randn(channels, generator=gen),
        "nonground.weight": torch.randn(1, channels, generator=gen) / math.sqrt(channels),
        "nonground.bias": 0.2 * torch.randn(1, generator=gen),
        "preference.weight": torch.randn(1, channels, generator=gen) / math.sqrt(channels),
        "preference.bias": 0.2 * torch.randn(1, generator=gen),
    }
    h, w = cfg.image_size
    meta = {"grid_h": str(grid[0]), "grid_w": str(grid[1]), "image_h": str(h), "image_w": str(w)}
    save_file({k: v.contiguous() for k, v in heads.items()}, os.path.join(out, "heads.safetensors"), metadata=meta)

    net = model
    if lora_kw is not None:
        net = get_peft_model(model, LoraConfig(**lora_kw))
        randomize(net, gen)  # A and B of every adapted module (and re-randomizes the base: fine)
        # base weights changed again: re-save the backbone from inside the PEFT wrapper
        net.save_pretrained(os.path.join(out, "lora"), safe_serialization=True)
        os.remove(os.path.join(out, "lora", "README.md"))
        base = net.get_base_model()
        sd = {k: v for k, v in base.state_dict().items() if "lora_" not in k}
        sd = {k.replace(".base_layer", ""): v.contiguous() for k, v in sd.items()}
        save_file(sd, os.path.join(out, "backbone", "model.safetensors"), metadata={"format": "pt"})
    net.eval()

    rng = np.random.default_rng(seed)
    imgs = rng.integers(0, 256, size=(n_images, h, w, 3), dtype=np.uint8)
    for i in range(n_images):
        Image.fromarray(imgs[i]).save(os.path.join(out, f"img{i}.png"))
    # the reference runs in float64: the fixture holds the exact answer, not torch-f32 rounding
    net.double()
    heads = {k: v.double() for k, v in heads.items()}
    with torch.no_grad():
        last = net(pixel_values=pixels(imgs).double()).last_hidden_state
        pi, dd, phi = heads_forward(last, cfg, heads, grid)
        expected = {"nonground": pi, "preference": dd, "features": phi, "tokens": last}
        if site:
            site_w = torch.randn(1, channels, generator=gen) / math.sqrt(channels)
            site_b = 0.3 * torch.randn(1, generator=gen)
            save_file({"residual.weight": site_w, "residual.bias": site_b}, os.path.join(out, "site.safetensors"))
            expected["preference_site"] = dd + (phi @ site_w.double().T + site_b.double())[..., 0]
    save_file({k: v.contiguous().float() for k, v in expected.items()}, os.path.join(out, "expected.safetensors"))
    print(f"{name}: N={last.shape[1]} D={d} grid={grid} images={n_images} lora={lora_kw is not None}")


# ---------------------------------------------------------------- full size, seeded

VITB = dict(
    hidden_size=768, num_hidden_layers=12, num_attention_heads=12, intermediate_size=3072, patch_size=16,
    num_register_tokens=4, image_size=[512, 512], rope_theta=100.0, layer_norm_eps=1e-5,
    query_bias=True, key_bias=False, value_bias=True, proj_bias=True, mlp_bias=True, hidden_act="gelu",
)
VITB_GRID = (15, 28)
VITB_CHANNELS = 64
VITB_LORA_R = 8
VITB_LORA_ALPHA = 16.0


def make_vitb():
    out = os.path.join(FIX, "vitb16_512")
    os.makedirs(out, exist_ok=True)
    cfg = DINOv3ViTConfig(**VITB)
    model = DINOv3ViTModel(cfg).eval()
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("mask_token"):
                continue
            c = canonical(name)
            s, o = seeded_scale(c, list(p.shape))
            p.copy_(seeded(c, list(p.shape), s, o))
    targets = ["q_proj", "k_proj", "v_proj", "o_proj"]
    net = get_peft_model(model, LoraConfig(r=VITB_LORA_R, lora_alpha=VITB_LORA_ALPHA, target_modules=targets))
    with torch.no_grad():
        for name, p in net.named_parameters():
            if "lora_A" in name or "lora_B" in name:
                # base_model.model.model.layer.3.attention.q_proj.lora_A.default.weight
                mod = name.split("base_model.model.", 1)[1].split(".lora_")[0]
                c = canonical(mod) + (".lora_A" if "lora_A" in name else ".lora_B")
                fan_in = p.shape[1]
                scale = math.sqrt(3.0 / fan_in) if "lora_A" in name else 0.05
                p.copy_(seeded(c, list(p.shape), scale))
    d = cfg.hidden_size
    heads = {}
    for k, shape in [("proj.weight", [VITB_CHANNELS, d]), ("proj.bias", [VITB_CHANNELS]),
                     ("nonground.weight", [1, VITB_CHANNELS]), ("nonground.bias", [1]),
                     ("preference.weight", [1, VITB_CHANNELS]), ("preference.bias", [1])]:
        s, o = seeded_scale(k, shape)
        heads[k] = seeded(k, shape, s, o)
    img = (unit("image", 512 * 512 * 3) * np.float32(256.0)).astype(np.uint8).reshape(1, 512, 512, 3)
    net.eval().double()
    heads = {k: v.double() for k, v in heads.items()}
    with torch.no_grad():
        last = net(pixel_values=pixels(img).double()).last_hidden_state
        pi, dd, phi = heads_forward(last, cfg, heads, VITB_GRID)
    save_file({"nonground": pi.float().contiguous(), "preference": dd.float().contiguous(),
               "features": phi.float().contiguous()},
              os.path.join(out, "expected.safetensors"))
    print("vitb16_512: done", tuple(last.shape))


def make_seed_check():
    """A few seeded tensors, so a Rust test can tell a seed-formula mismatch from an engine bug."""
    out = os.path.join(FIX, "vitb16_512")
    os.makedirs(out, exist_ok=True)
    save_file({"image": torch.from_numpy(unit("image", 97)),
               "layer.0.attention.q_proj.weight": seeded("layer.0.attention.q_proj.weight", [5, 7], 0.5, 0.25)},
              os.path.join(out, "seed_check.safetensors"))


# ---------------------------------------------------------------- PIL resize truth


def make_resize():
    out = os.path.join(FIX, "resize")
    shutil.rmtree(out, ignore_errors=True)
    os.makedirs(out)
    rng = np.random.default_rng(7)
    # a smooth-ish random picture (real photos are smooth; pure noise exaggerates filter differences)
    small = rng.integers(0, 256, size=(20, 15, 3), dtype=np.uint8)
    src = Image.fromarray(small).resize((150, 200), Image.BICUBIC)
    src.save(os.path.join(out, "src.png"))
    cases = {}
    for (w, h) in [(96, 64), (48, 112), (224, 224)]:
        cases[f"{h}x{w}"] = torch.from_numpy(np.asarray(src.resize((w, h), Image.BILINEAR)).astype(np.float32))
    save_file({k: v.contiguous() for k, v in cases.items()}, os.path.join(out, "expected.safetensors"))
    print("resize: done")


# ---------------------------------------------------------------- the demo model's parts


def make_demo():
    out = os.path.join(ROOT, "target", "demo-parts")
    shutil.rmtree(out, ignore_errors=True)
    os.makedirs(out)
    gen = torch.Generator().manual_seed(2026)
    cfg = DINOv3ViTConfig(hidden_size=64, num_hidden_layers=4, num_attention_heads=4, intermediate_size=256,
                          patch_size=16, num_register_tokens=4, image_size=[224, 224])
    model = DINOv3ViTModel(cfg).eval()
    randomize(model, gen)
    model.save_pretrained(os.path.join(out, "backbone"), safe_serialization=True)
    c = 32
    heads = {
        "proj.weight": torch.randn(c, 64, generator=gen) / 8.0,
        "proj.bias": 0.1 * torch.randn(c, generator=gen),
        "nonground.weight": torch.randn(1, c, generator=gen) / math.sqrt(c),
        "nonground.bias": torch.zeros(1),
        "preference.weight": torch.randn(1, c, generator=gen) / math.sqrt(c),
        "preference.bias": torch.zeros(1),
    }
    # centre the untrained non-ground head on the sample images, so the overlay shows both classes
    ex = os.path.join(ROOT, "examples", "images")
    imgs = [np.asarray(Image.open(os.path.join(ex, f)).convert("RGB").resize((224, 224), Image.BILINEAR))
            for f in sorted(os.listdir(ex)) if f.endswith((".png", ".jpg"))]
    with torch.no_grad():
        last = model(pixel_values=pixels(np.stack(imgs))).last_hidden_state
        _, _, phi = heads_forward(last, cfg, heads, (7, 13))
        logits = phi @ heads["nonground.weight"].T
        heads["nonground.bias"] = -logits.median().reshape(1)
    save_file(heads, os.path.join(out, "heads.safetensors"),
              metadata={"grid_h": "7", "grid_w": "13", "image_h": "224", "image_w": "224"})
    print("demo parts:", out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--skip-vitb", action="store_true")
    args = ap.parse_args()
    torch.manual_seed(0)
    print("torch", torch.__version__, "peft", peft.__version__)
    # A: head_dim 48, 4 registers, non-square 64x96 input, grid 3x4 (divides neither 4 nor 6),
    #    LoRA on q,k,v,o with the plain alpha/r scaling
    make_small("a_hd48_reg4", dict(hidden_size=96, num_hidden_layers=2, num_attention_heads=2, intermediate_size=200,
                                   patch_size=16, num_register_tokens=4, image_size=[64, 96], rope_theta=100.0),
               dict(r=4, lora_alpha=8, target_modules=["q_proj", "k_proj", "v_proj", "o_proj"]),
               grid=(3, 4), channels=24, n_images=2, seed=11)
    # B: head_dim 64, no registers, square 80x80, grid 5x5 (divides), LoRA with rsLoRA,
    #    rank_pattern/alpha_pattern, and MLP targets
    make_small("b_hd64_reg0", dict(hidden_size=128, num_hidden_layers=3, num_attention_heads=2, intermediate_size=256,
                                   patch_size=16, num_register_tokens=0, image_size=[80, 80], rope_theta=100.0,
                                   layer_norm_eps=1e-6),
               dict(r=6, lora_alpha=12, use_rslora=True, target_modules=["q_proj", "v_proj", "o_proj", "up_proj", "down_proj"],
                    rank_pattern={"layer.1.attention.q_proj": 2}, alpha_pattern={"down_proj": 3.0}),
               grid=(5, 5), channels=16, n_images=3, seed=12)
    # C: head_dim 24, 1 register, patch 8, tall-wide 48x112 input, grid 4x5, no LoRA, gated SiLU MLP
    #    without MLP biases, a key bias and no output-projection bias
    make_small("c_hd24_reg1_gated", dict(hidden_size=72, num_hidden_layers=2, num_attention_heads=3, intermediate_size=100,
                                         patch_size=8, num_register_tokens=1, image_size=[48, 112], rope_theta=50.0,
                                         use_gated_mlp=True, hidden_act="silu", mlp_bias=False, key_bias=True,
                                         proj_bias=False),
               None, grid=(4, 5), channels=20, n_images=2, seed=13, site=False)
    make_resize()
    make_demo()
    make_seed_check()
    make_eval()
    if not args.skip_vitb:
        make_vitb()



# ---------------------------------------------------------------- eval fixtures (issue: eval/adapt)


def region_mask_np(region, base, size):
    """The region's pixel mask at the image size (h, w), as travpro defines it."""
    h, w = size
    if "point" in region:
        x, y = int(math.floor(region["point"][0])), int(math.floor(region["point"][1]))
        m = np.zeros((h, w), bool)
        m[y, x] = True
        return m
    if "mask" in region:
        im = Image.open(os.path.join(base, region["mask"]))
        a = np.asarray(im)
        if a.ndim == 3:
            a = a.max(axis=2)
        if a.shape != (h, w):
            raise ValueError("mask size")
        return a == region["label"] if "label" in region else a != 0
    return np.ones((h, w), bool)


def coverage_np(mask, grid):
    """adaptive_avg_pool2d of the pixel mask to the grid (PyTorch's windows)."""
    t = torch.from_numpy(mask.astype(np.float64))[None, None]
    return F.adaptive_avg_pool2d(t, grid)[0, 0].numpy()


def make_eval():
    out = os.path.join(FIX, "eval")
    shutil.rmtree(out, ignore_errors=True)
    os.makedirs(out)
    src = load_file_np(os.path.join(FIX, "a_hd48_reg4", "expected.safetensors"))
    d = src["preference"].astype(np.float64)   # [2, 3, 4]
    pi = src["nonground"].astype(np.float64)
    h, w, grid = 64, 96, (3, 4)
    imgs = ["../a_hd48_reg4/img0.png", "../a_hd48_reg4/img1.png"]
    rng = np.random.default_rng(5)
    yy, xx = np.mgrid[0:h, 0:w]
    # masks: 8-bit labels (4 blobs), 16-bit labels, palette labels, binary 0/255, RGB binary,
    # an empty one and one of the wrong size
    lab = ((yy // 32) * 2 + (xx // 48)).astype(np.uint8)                  # quadrants 0..3
    Image.fromarray(lab).save(os.path.join(out, "labels8.png"))
    lab16 = np.where(xx < 30, 0, np.where(yy < 20, 1000, 60000)).astype(np.uint16)
    Image.fromarray(lab16).save(os.path.join(out, "labels16.png"))
    pal = Image.fromarray(((xx // 24) % 4).astype(np.uint8), mode="P")
    pal.putpalette([0, 0, 0, 200, 0, 0, 0, 200, 0, 0, 0, 200] + [0] * (256 * 3 - 12))
    pal.save(os.path.join(out, "palette.png"))
    circ = (((yy - 40) ** 2 + (xx - 60) ** 2) < 15 ** 2).astype(np.uint8) * 255
    Image.fromarray(circ).save(os.path.join(out, "binary.png"))
    rgbm = np.zeros((h, w, 3), np.uint8)
    rgbm[5:25, 10:40, 1] = 9
    Image.fromarray(rgbm).save(os.path.join(out, "rgb_binary.png"))
    Image.fromarray(np.zeros((h, w), np.uint8)).save(os.path.join(out, "empty.png"))
    Image.fromarray(np.ones((50, 50), np.uint8)).save(os.path.join(out, "wrong_size.png"))

    regions = []
    for im in imgs:
        regions.append({"image": im})
        for l in range(4):
            regions.append({"image": im, "mask": "labels8.png", "label": l})
        for l in (0, 1000, 60000):
            regions.append({"image": im, "mask": "labels16.png", "label": l})
        for l in range(4):
            regions.append({"image": im, "mask": "palette.png", "label": l})
        regions.append({"image": im, "mask": "binary.png"})
        regions.append({"image": im, "mask": "rgb_binary.png"})
        for _ in range(4):
            regions.append({"image": im, "point": [float(rng.integers(0, w)) + 0.5, int(rng.integers(0, h))]})

    def score(r):
        i = imgs.index(r["image"])
        c = coverage_np(region_mask_np(r, out, (h, w)), grid)
        return float((c * d[i]).sum() / c.sum())

    rels = ["soil>puddle", "grass>rock", None]
    lines, n, correct, relations = [], 0, 0, {}
    while n < 40:
        a, b = rng.choice(len(regions), 2, replace=False)
        sa, sb = score(regions[a]), score(regions[b])
        if abs(sa - sb) < 1e-3:      # keep clear margins: f32 vs f64 cannot flip them
            continue
        rel = rels[n % 3]
        line = {"pos": regions[a], "neg": regions[b]}
        if rel:
            line["relation"] = rel
        lines.append(json.dumps(line))
        ok = sa > sb
        n += 1
        correct += ok
        if rel:
            e = relations.setdefault(rel, [0, 0])
            e[0] += 1
            e[1] += ok
    # a tie (the same region on both sides) is scored and wrong
    tie = {"image": imgs[0], "mask": "labels8.png", "label": 2}
    lines.append(json.dumps({"pos": tie, "neg": tie, "relation": "soil>puddle"}))
    n += 1
    relations["soil>puddle"][0] += 1
    # bad lines: each is reported and skipped, the rest are evaluated
    bad = [
        json.dumps({"pos": {"image": imgs[0], "mask": "empty.png"}, "neg": {"image": imgs[1]}}),        # empty region
        json.dumps({"pos": {"image": imgs[0], "mask": "wrong_size.png"}, "neg": {"image": imgs[1]}}),   # wrong size
        '{"pos": {"image": "' + imgs[0] + '"}, "neg": ',                                                  # bad JSON
        json.dumps({"pos": {"image": imgs[0]}}),                                                          # missing key
        json.dumps({"pos": {"image": imgs[0], "mask": "nope.png"}, "neg": {"image": imgs[1]}}),         # missing file
        json.dumps({"pos": {"image": "missing.png"}, "neg": {"image": imgs[1]}}),                         # missing image
        json.dumps({"pos": {"image": imgs[0], "point": [96, 3]}, "neg": {"image": imgs[1]}}),            # outside
        json.dumps({"pos": {"image": imgs[0], "point": "x"}, "neg": {"image": imgs[1]}}),               # wrong type
    ]
    bad_lines = []
    for i, b in enumerate(bad):
        pos = 3 + 5 * i
        lines.insert(pos, b)
    for i, l in enumerate(lines):
        if l in bad:
            bad_lines.append(i + 1)
    with open(os.path.join(out, "pairs.jsonl"), "w") as f:
        f.write("\n".join(lines) + "\n")

    # non-ground: two full-size masks and one at half resolution (π is upsampled to the mask)
    ng_masks = {
        "ng0.png": (((yy - 20) ** 2 + (xx - 30) ** 2) < 18 ** 2).astype(np.uint8),
        "ng1.png": (xx > 50).astype(np.uint8) * 255,
        "ng_half.png": ((yy[::2, ::2] + xx[::2, ::2]) % 7 < 3).astype(np.uint8),
    }
    for k, v in ng_masks.items():
        Image.fromarray(v).save(os.path.join(out, k))
    ng_lines = [("ng0.png", 0), ("ng1.png", 1), ("ng_half.png", 1)]
    with open(os.path.join(out, "nonground.jsonl"), "w") as f:
        for m, i in ng_lines:
            f.write(json.dumps({"image": imgs[i], "mask": m}) + "\n")
    from sklearn.metrics import roc_auc_score
    scores, labels = [], []
    for m, i in ng_lines:
        mask = ng_masks[m] != 0
        up = F.interpolate(torch.from_numpy(pi[i])[None, None], size=mask.shape, mode="bilinear", align_corners=False)
        scores.append(up[0, 0].numpy().ravel())
        labels.append(mask.ravel())
    auroc = roc_auc_score(np.concatenate(labels), np.concatenate(scores))

    expected = {"pairs": n, "correct": int(correct), "accuracy": correct / n, "skipped": len(bad),
                "relations": {k: {"pairs": v[0], "correct": int(v[1])} for k, v in relations.items()},
                "bad_lines": bad_lines, "nonground_auroc": auroc}
    with open(os.path.join(out, "expected.json"), "w") as f:
        json.dump(expected, f, indent=1)

    # the AUROC itself on heavily tied scores, against scikit-learn
    r = np.random.default_rng(9)
    s = np.round(r.random(5000), 1).astype(np.float32)
    y = (r.random(5000) < 0.3 + 0.4 * s).astype(np.float32)
    save_file({"scores": torch.from_numpy(s), "labels": torch.from_numpy(y)}, os.path.join(out, "auroc_ties.safetensors"),
              metadata={"auroc": repr(float(roc_auc_score(y, s)))})
    print("eval: done", expected["pairs"], "pairs, auroc", auroc)


def load_file_np(path):
    from safetensors.numpy import load_file
    return load_file(path)


if __name__ == "__main__":
    sys.exit(main())
