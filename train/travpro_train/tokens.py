"""`travpro-train tokens`: Φ_ℓ, Qwen3-VL's vision encoder truncated at layer ℓ, one forward per image with
no prompt, read at the 2 × 2-merged grid.

- Each image is resized to `--size` (PIL bicubic, the Qwen processor's filter) so the grid is exactly
  (H/32) × (W/32), rescaled to [0, 1] and normalized with the VLM's `image_mean`/`image_std`
  (preprocessor_config.json; Qwen3-VL's 0.5/0.5 when the directory has none), then cut into patches in the
  processor's order (each 2 × 2 merge group contiguous, the frame repeated over temporal_patch_size).
- `--readout deepstack` (default): the output of the deepstack merger of block ℓ − 1 (0-based), which
  exists when ℓ − 1 is in the config's `deepstack_visual_indexes`: [h, w, out_hidden_size].
  Reading Φ_ℓ through that merger is our assumption (the paper says only "truncated at layer ℓ").
- `--readout hidden`: block ℓ − 1's output hidden states, each 2 × 2 patch group concatenated in the
  processor's order: [h, w, 4·hidden_size].
"""

from __future__ import annotations

import glob
import json
import os

import numpy as np
import torch
from PIL import Image
from safetensors import safe_open
from safetensors.torch import save_file
from tqdm import tqdm

from .images import InputError, open_image, to_rgb8, walk_inputs

QWEN_MEAN = [0.5, 0.5, 0.5]
QWEN_STD = [0.5, 0.5, 0.5]
DTYPES = {"f32": torch.float32, "f16": torch.float16, "bf16": torch.bfloat16}


class VisionError(ValueError):
    pass


def load_vision(path: str, dtype=torch.float32):
    """Qwen3VLVisionModel from a full Qwen3-VL directory (weights under `model.visual.` or `visual.`) or
    from a vision-only save_pretrained. Returns (model, image_mean, image_std)."""
    from transformers import Qwen3VLConfig, Qwen3VLVisionConfig
    from transformers.models.qwen3_vl.modeling_qwen3_vl import Qwen3VLVisionModel

    cfg_file = os.path.join(path, "config.json")
    if not os.path.isfile(cfg_file):
        raise VisionError(f"{path}: no config.json (expected a Qwen3-VL or Qwen3-VL vision save)")
    with open(cfg_file) as f:
        mt = json.load(f).get("model_type")
    if mt == "qwen3_vl":
        vcfg = Qwen3VLConfig.from_pretrained(path).vision_config
        prefixes = ["model.visual.", "visual."]
    elif mt == "qwen3_vl_vision":
        vcfg = Qwen3VLVisionConfig.from_pretrained(path)
        prefixes = ["", "model.visual.", "visual."]
    else:
        raise VisionError(f"{path}: model_type {mt!r}, expected 'qwen3_vl' or 'qwen3_vl_vision'")
    model = Qwen3VLVisionModel(vcfg)
    want = set(model.state_dict())
    files = sorted(glob.glob(os.path.join(path, "*.safetensors")))
    if not files:
        raise VisionError(f"{path}: no .safetensors weights")
    sd = {}
    for fn in files:
        with safe_open(fn, framework="pt") as f:
            for k in f.keys():
                for p in prefixes:
                    if k.startswith(p) and k[len(p) :] in want:
                        sd[k[len(p) :]] = f.get_tensor(k)
                        break
    missing = sorted(want - set(sd))
    if missing:
        raise VisionError(
            f"{path}: the vision tower's weights are missing {len(missing)} tensors "
            f"(e.g. {missing[:3]}; looked under {prefixes})"
        )
    model.load_state_dict(sd, strict=True)
    mean, std = QWEN_MEAN, QWEN_STD
    pp = os.path.join(path, "preprocessor_config.json")
    if os.path.isfile(pp):
        with open(pp) as f:
            pc = json.load(f)
        mean, std = pc.get("image_mean", mean), pc.get("image_std", std)
    return model.to(dtype).eval(), mean, std


def patchify(x: torch.Tensor, patch: int, merge: int, temporal: int) -> torch.Tensor:
    """[3, H, W] → [gh·gw, 3·T·p·p] in the Qwen processor's order (each merge group's patches contiguous)."""
    c, hh, ww = x.shape
    gh, gw = hh // patch, ww // patch
    t = x.reshape(c, gh // merge, merge, patch, gw // merge, merge, patch)
    t = t.permute(1, 4, 2, 5, 0, 3, 6)  # [gh/m, gw/m, m, m, c, p, p]
    t = t.unsqueeze(5).expand(-1, -1, -1, -1, -1, temporal, -1, -1)
    return t.reshape(gh * gw, c * temporal * patch * patch)


def preprocess(path: str, size: tuple[int, int], mean, std) -> torch.Tensor:
    """One image → float32 [3, H, W]: PIL bicubic resize to size (H, W), /255, (x − mean)/std."""
    im = to_rgb8(open_image(path))
    h, w = size
    if im.size != (w, h):
        im = im.resize((w, h), Image.BICUBIC)
    a = np.asarray(im, dtype=np.float32) / np.float32(255.0)
    a = (a - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1)))


class Reader:
    """Φ_ℓ on batches of same-size images."""

    def __init__(self, model, layer: int, readout: str, mean, std):
        cfg = model.config
        if not 1 <= layer <= cfg.depth:
            raise VisionError(f"--layer {layer}: the vision encoder has layers 1..{cfg.depth}")
        idx = list(cfg.deepstack_visual_indexes)
        if readout == "deepstack" and layer - 1 not in idx:
            ok = ", ".join(str(i + 1) for i in idx) or "none"
            raise VisionError(
                f"--layer {layer}: block {layer - 1} (0-based) has no deepstack merger "
                f"(deepstack_visual_indexes {idx}: layers {ok}); use one of those or --readout hidden"
            )
        if readout not in ("deepstack", "hidden"):
            raise VisionError(f"--readout {readout!r}: expected deepstack or hidden")
        self.model = model
        self.model.blocks = self.model.blocks[:layer]  # truncated at layer ℓ
        self.layer, self.readout, self.mean, self.std = layer, readout, mean, std
        self.patch, self.merge, self.temporal = cfg.patch_size, cfg.spatial_merge_size, cfg.temporal_patch_size
        self.k = idx.index(layer - 1) if readout == "deepstack" else None

    def check_size(self, size):
        f = self.patch * self.merge
        if size[0] % f or size[1] % f:
            raise VisionError(f"--size {size[0]}x{size[1]}: both sides must be multiples of patch × merge = {f}")

    @torch.no_grad()
    def __call__(self, images: list[torch.Tensor]) -> torch.Tensor:
        """float32 [3, H, W] images of one size → tokens [N, h, w, C] (in the model's dtype)."""
        _, hh, ww = images[0].shape
        gh, gw = hh // self.patch, ww // self.patch
        h, w = gh // self.merge, gw // self.merge
        p = next(self.model.parameters())
        x = torch.cat([patchify(im, self.patch, self.merge, self.temporal) for im in images]).to(p.device, p.dtype)
        thw = torch.tensor([[1, gh, gw]] * len(images), device=p.device)
        out = self.model(hidden_states=x, grid_thw=thw)
        if self.readout == "deepstack":
            t = out.deepstack_features[self.k]
        else:
            t = out.last_hidden_state  # block ℓ − 1's output: the tower is truncated at ℓ
        return t.reshape(len(images), h, w, -1)


def run(args) -> int:
    dtype = args.dtype
    device = torch.device(args.device if args.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu"))
    if dtype == "auto":
        dtype = "f16" if device.type == "cuda" else "f32"
    if dtype not in DTYPES:
        raise VisionError(f"--dtype {dtype!r}: expected f32, f16, bf16 or auto")
    if args.batch <= 0:
        raise VisionError("--batch must be positive")
    jobs = walk_inputs(args.images, ".safetensors")
    if not jobs:
        raise InputError("no images found (.png, .jpg, .jpeg)")
    model, mean, std = load_vision(args.vlm, DTYPES[dtype])
    reader = Reader(model.to(device), args.layer, args.readout, mean, std)
    reader.check_size(args.size)
    if args.skip_existing:
        jobs = [(s, r) for s, r in jobs if not os.path.exists(os.path.join(args.out, r))]
    failed = 0
    meta = {
        "vlm": os.path.abspath(args.vlm),
        "layer": str(args.layer),
        "readout": args.readout,
        "size": f"{args.size[0]}x{args.size[1]}",
        "resize": "PIL bicubic",
    }
    bar = tqdm(total=len(jobs), disable=True if args.quiet else None, unit="img")
    for i in range(0, len(jobs), args.batch):
        chunk = jobs[i : i + args.batch]
        ok, ims = [], []
        for src, rel in chunk:
            try:
                ims.append(preprocess(src, args.size, mean, std))
                ok.append((src, rel))
            except InputError as e:
                print(f"error: {e}")
                failed += 1
        if ims:
            toks = reader(ims).cpu()
            for (_, rel), t in zip(ok, toks, strict=True):
                dst = os.path.join(args.out, rel)
                os.makedirs(os.path.dirname(dst) or ".", exist_ok=True)
                tmp = os.path.join(os.path.dirname(dst) or ".", f".{os.path.basename(dst)}.tmp{os.getpid()}")
                save_file({"tokens": t.contiguous()}, tmp, metadata=meta)
                os.replace(tmp, dst)
        bar.update(len(chunk))
    bar.close()
    print(f"tokens: {len(jobs) - failed} image(s) → {args.out}" + (f", {failed} failed" if failed else ""))
    return 1 if failed else 0
