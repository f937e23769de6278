"""`travpro-train student`: trains the paper's student from a manifest (see manifest.py)."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import torch
from tqdm import tqdm

from . import augment as aug
from . import losses
from . import manifest as mf
from .images import MEAN, STD, load_rgb
from .model import Student, load_backbone, resolve_backbone

# options that define the run: --resume refuses to continue a run made with others
RUN_KEYS = [
    "data",
    "backbone",
    "steps",
    "batch",
    "lr_lora",
    "lr_heads",
    "wd",
    "wr",
    "lora_rank",
    "lora_alpha",
    "cdim",
    "grid",
    "size",
    "seed",
    "pairs_per_step",
    "weight_decay",
    "augment",
    "augment_strength",
    "augment_hue",
]
# what a run made before an option existed used (--resume compares against these when the key is missing)
RUN_DEFAULTS = {"augment": False, "augment_strength": 1.0, "augment_hue": aug.HUE_DEG}
CHECKPOINT = "checkpoint.pt"


class RunError(ValueError):
    pass


def take(n: int, k: int, step: int, seed: int, stream: int) -> list[int]:
    """Indices [step·k, step·k + k) of an endless sequence of seeded permutations of range(n): every item once
    per epoch, and the same batches on a resumed run (no RNG state to restore)."""
    out = []
    for pos in range(step * k, step * k + k):
        epoch, i = divmod(pos, n)
        perm = np.random.default_rng([seed, stream, epoch]).permutation(n)
        out.append(int(perm[i]))
    return out


def build(cfg: dict, device) -> Student:
    torch.manual_seed(cfg["seed"])
    backbone = load_backbone(cfg["backbone"])
    model = Student(backbone, cfg["cdim"], tuple(cfg["grid"]), cfg["lora_rank"], cfg["lora_alpha"])
    return model.to(device)


def optimizer_for(model: Student, cfg: dict):
    opt = torch.optim.AdamW(
        [
            {"params": model.lora_parameters(), "lr": cfg["lr_lora"], "name": "lora"},
            {"params": model.head_parameters(), "lr": cfg["lr_heads"], "name": "heads"},
        ],
        weight_decay=cfg["weight_decay"],
    )
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg["steps"], eta_min=0.0)
    return opt, sched


def _atomic_save(obj, path: str):
    tmp = f"{path}.tmp{os.getpid()}"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _write_json(path: str, obj):
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2)
        f.write("\n")
    os.replace(tmp, path)


CACHE_BYTES = 2 << 30  # decoded images kept in memory, at most (the mini run's take ~16 MB)


def decoded(man: mf.Manifest, paths: list[str], size: tuple[int, int], rgb01: bool) -> torch.Tensor:
    """The images at `paths` as a batch [N, 3, H, W] f32: RGB in [0, 1] (rgb01, the augmentation's input) or
    travpro's normalised pixels (images.normalize's values). Each file is read, decoded and resized once a
    run and kept as 8-bit [3, H, W] in man.decoded (up to CACHE_BYTES; images beyond that are read again each
    time), not once a step."""
    u8 = []
    for p in paths:
        a = man.decoded.get((p, size))
        if a is None:
            a = np.ascontiguousarray(load_rgb(p, size).transpose(2, 0, 1))
            if man.decoded_bytes + a.nbytes <= CACHE_BYTES:
                man.decoded[(p, size)] = a
                man.decoded_bytes += a.nbytes
        u8.append(a)
    x = torch.from_numpy(np.stack(u8)).float() / 255.0
    if rgb01:
        return x
    return (x - torch.from_numpy(MEAN)[:, None, None]) / torch.from_numpy(STD)[:, None, None]


def step_loss(model: Student, man: mf.Manifest, cfg: dict, step: int, device):
    """One step's loss terms on the step's batch and pairs: (total, L_ng, L_dist, L_rank)."""
    size = tuple(cfg["size"])
    entries = [man.entries[i] for i in take(len(man.entries), cfg["batch"], step, cfg["seed"], 0)]
    pairs = []
    if man.pairs and cfg["pairs_per_step"] > 0:
        pairs = [man.pairs[i] for i in take(len(man.pairs), cfg["pairs_per_step"], step, cfg["seed"], 1)]
    paths = [e.image for e in entries]
    slot: dict[str, int] = {}
    for i, p in enumerate(paths):
        slot.setdefault(p, i)
    for pr in pairs:
        for r in (pr.pos, pr.neg):
            if r.image not in slot:
                slot[r.image] = len(paths)
                paths.append(r.image)
    if cfg.get("augment"):
        x01 = decoded(man, paths, size, True)
        x01 = aug.photometric(
            x01, aug.sample(len(paths), cfg["seed"], step, cfg["augment_strength"], cfg["augment_hue"])
        )
        x = ((x01 - torch.from_numpy(MEAN)[:, None, None]) / torch.from_numpy(STD)[:, None, None]).to(device)
    else:
        x = decoded(man, paths, size, False).to(device)
    logits, d, _ = model(x)
    b = len(entries)
    y = torch.from_numpy(np.stack([e.nonground for e in entries])).to(device)
    dhat = torch.from_numpy(np.stack([e.teacher for e in entries])).to(device)
    l_ng = losses.loss_ng(logits[:b], y)
    l_dist = losses.loss_dist(d[:b], dhat, ~y)
    if pairs:
        pos = torch.stack(
            [losses.region_score(d[slot[p.pos.image]], torch.from_numpy(p.pos.cover).to(device)) for p in pairs]
        )
        neg = torch.stack(
            [losses.region_score(d[slot[p.neg.image]], torch.from_numpy(p.neg.cover).to(device)) for p in pairs]
        )
    else:
        pos = neg = d.new_zeros(0)
    l_rank = losses.loss_rank(pos, neg)
    return losses.total(l_ng, l_dist, l_rank, cfg["wd"], cfg["wr"]), l_ng, l_dist, l_rank


def run_config(args) -> dict:
    return {
        "data": os.path.abspath(args.data),
        "backbone": resolve_backbone(args.backbone),
        "steps": args.steps,
        "batch": args.batch,
        "lr_lora": args.lr_lora,
        "lr_heads": args.lr_heads,
        "wd": args.wd,
        "wr": args.wr,
        "lora_rank": args.lora_rank,
        "lora_alpha": args.lora_alpha,
        "cdim": args.cdim,
        "grid": list(args.grid),
        "size": list(args.size),
        "seed": args.seed,
        "pairs_per_step": args.pairs_per_step,
        "weight_decay": args.weight_decay,
        "augment": args.augment,
        "augment_strength": args.augment_strength,
        "augment_hue": args.augment_hue,
    }


def train(args) -> int:
    for k in ("steps", "batch", "cdim", "lora_rank", "save_every", "log_every"):
        if getattr(args, k) <= 0:
            raise RunError(f"--{k.replace('_', '-')} must be positive")
    if args.pairs_per_step < 0:
        raise RunError("--pairs-per-step must be ≥ 0")
    if args.augment_strength < 0:
        raise RunError("--augment-strength must be ≥ 0")
    if not 0 <= args.augment_hue <= 180:
        raise RunError("--augment-hue must be in [0, 180]")
    run = args.out
    ckpt_path = os.path.join(run, CHECKPOINT)
    cfg = run_config(args)
    if args.resume:
        if not os.path.isfile(ckpt_path):
            raise RunError(f"--resume: {ckpt_path} does not exist")
    elif os.path.exists(ckpt_path):
        raise RunError(f"{run} already holds a run ({CHECKPOINT}): pass --resume to continue it, or another -o")
    man = mf.load(args.data, tuple(args.grid))
    device = torch.device(args.device if args.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu"))
    model = build(cfg, device)
    opt, sched = optimizer_for(model, cfg)
    start = 0
    if args.resume:
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        diff = [k for k in RUN_KEYS if ck["config"].get(k, RUN_DEFAULTS.get(k)) != cfg[k]]
        if diff:
            raise RunError(
                "--resume: the options differ from the run's: "
                + ", ".join(f"{k} {ck['config'].get(k)!r} (now {cfg[k]!r})" for k in diff)
            )
        model.load_trainable_state(ck["trainable"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        start = ck["step"]
    os.makedirs(run, exist_ok=True)
    _write_json(os.path.join(run, "config.json"), cfg)
    log_path = os.path.join(run, "log.jsonl")
    if args.resume and os.path.exists(log_path):  # drop lines logged after the checkpoint

        def before_checkpoint(ln):
            try:
                return json.loads(ln)["step"] <= start
            except (ValueError, KeyError, TypeError):  # a line cut short by a kill
                return False

        with open(log_path) as f:
            kept = [ln for ln in f if ln.strip() and before_checkpoint(ln)]
        with open(log_path, "w") as f:
            f.writelines(kept)
    elif not args.resume:
        open(log_path, "w").close()
    if not man.pairs:
        print("note: the manifest has no condition pairs: L_rank is 0")

    def save(step_done: int):
        _atomic_save(
            {
                "step": step_done,
                "trainable": model.trainable_state(),
                "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict(),
                "config": cfg,
            },
            ckpt_path,
        )

    model.train()
    t0 = time.time()
    bar = tqdm(total=cfg["steps"], initial=start, disable=True if args.quiet else None, unit="step")
    with open(log_path, "a") as log:
        for step in range(start, cfg["steps"]):
            loss, l_ng, l_dist, l_rank = step_loss(model, man, cfg, step, device)
            if not torch.isfinite(loss):
                raise RunError(
                    f"step {step + 1}: the loss is {loss.item()} (ng {l_ng.item()}, "
                    f"dist {l_dist.item()}, rank {l_rank.item()})"
                )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            lrs = [g["lr"] for g in opt.param_groups]
            opt.step()
            sched.step()
            done = step + 1
            if done % args.log_every == 0 or done == cfg["steps"] or done == start + 1:
                log.write(
                    json.dumps(
                        {
                            "step": done,
                            "loss": loss.item(),
                            "ng": l_ng.item(),
                            "dist": l_dist.item(),
                            "rank": l_rank.item(),
                            "lr_lora": lrs[0],
                            "lr_heads": lrs[1],
                            "seconds": round(time.time() - t0, 3),
                        }
                    )
                    + "\n"
                )
                log.flush()
            bar.set_postfix(loss=f"{loss.item():.4f}")
            bar.update(1)
            if done % args.save_every == 0 or done == cfg["steps"]:
                log.flush()
                save(done)
    bar.close()
    print(f"trained {cfg['steps'] - start} steps in {time.time() - t0:.1f} s: {ckpt_path}")
    return 0
