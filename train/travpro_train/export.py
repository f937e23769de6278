"""`travpro-train export RUN -o DIR`: the three parts `travpro convert` reads.

    DIR/backbone/          a copy of the run's --backbone directory (the untouched frozen base)
    DIR/lora/              PEFT save_pretrained of the adapter, unmerged (adapter_config.json +
                           adapter_model.safetensors)
    DIR/heads.safetensors  proj/nonground/preference weights, metadata grid_h, grid_w, image_h, image_w

so that `travpro convert --backbone DIR/backbone --lora DIR/lora --heads DIR/heads.safetensors -o M` works.
"""

from __future__ import annotations

import json
import os
import shutil

import torch
from safetensors.torch import save_file

from .student import CHECKPOINT, RunError, build


def load_run(run: str, device="cpu"):
    """The trained student of a run directory (its latest checkpoint) and the run's config."""
    ckpt = os.path.join(run, CHECKPOINT)
    if not os.path.isfile(ckpt):
        raise RunError(f"{run}: no {CHECKPOINT} (not a travpro-train student run, or no checkpoint saved yet)")
    ck = torch.load(ckpt, map_location="cpu", weights_only=False)
    cfg = ck["config"]
    if not os.path.isdir(cfg["backbone"]):
        raise RunError(f"{run}: its backbone {cfg['backbone']} is gone")
    model = build(cfg, device)
    model.load_trainable_state(ck["trainable"])
    model.eval()
    return model, cfg, ck["step"]


def export(run: str, out: str, force: bool = False) -> int:
    model, cfg, step = load_run(run)
    if os.path.exists(out) and os.listdir(out) and not force:
        raise RunError(f"{out} exists and is not empty (--force overwrites)")
    os.makedirs(out, exist_ok=True)
    bdir = os.path.join(out, "backbone")
    shutil.rmtree(bdir, ignore_errors=True)
    shutil.copytree(cfg["backbone"], bdir, ignore=shutil.ignore_patterns(".*", "README.md"))
    ldir = os.path.join(out, "lora")
    shutil.rmtree(ldir, ignore_errors=True)
    model.net.save_pretrained(ldir, safe_serialization=True)
    readme = os.path.join(ldir, "README.md")
    if os.path.exists(readme):
        os.remove(readme)
    heads = {k: v.detach().float().cpu().contiguous() for k, v in model.heads_state().items()}
    h, w = cfg["grid"]
    ih, iw = cfg["size"]
    save_file(
        heads,
        os.path.join(out, "heads.safetensors"),
        metadata={"grid_h": str(h), "grid_w": str(w), "image_h": str(ih), "image_w": str(iw)},
    )
    with open(os.path.join(out, "export.json"), "w") as f:
        json.dump({"run": os.path.abspath(run), "step": step, **cfg}, f, indent=2)
        f.write("\n")
    print(
        f"exported step {step} of {run} to {out}:\n  travpro convert --backbone {bdir} --lora {ldir} "
        f"--heads {os.path.join(out, 'heads.safetensors')} -o MODEL.safetensors"
    )
    return 0
