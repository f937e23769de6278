#!/usr/bin/env python3
"""Writes tests/fixtures/teacher/: the teacher readout computed by numpy in float64, for
tests/teacher.rs. numpy only (safetensors files are written by hand, bf16 included).

The readout (issue 3):
  z <- (z - token_mean) / token_std;  z <- z / max(|z|_2, 1e-12);  logit_k = z.B_k / exp(log_tau)
  alpha = softmax_k(logit);  f = sum_k alpha_k scores_k;  dhat = (f - map_mean) / map_std

Cases:
  k256_c2560  K = 256, C = 2560 (Qwen3-VL-4B's width), tokens [3, 5, 2560] f16 .npy. The bank,
              its statistics and scores are NOT stored: they come from the counter-based hash of
              src/seed.rs (numpy twin below), so the test builds the bank file itself.
  k7_c5       K = 7, C = 5, tokens [2, 3, 4, 5] bf16 in safetensors under `tokens` next to another
              tensor; bank in f16.
  k300_c131   K = 300, C = 131, bank in bf16; three inputs (a.safetensors f32 [5, 7, 131] whose
              single tensor is `x`; b.npy f32 [2, 5, 7, 131]; c.npy f16 [2, 3, 4, 131]) with ground
              masks (a [5, 7], b [2, 5, 7], c [3, 4] shared by both frames); prototype statistics
              with and without masks; teacher-norm's statistics from a partial bank.

Usage: python tools/make_teacher_fixtures.py   (rewrites tests/fixtures/teacher/)
"""
import json
import os
import struct

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "tests", "fixtures", "teacher")
MASS = 0.9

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
    with np.errstate(over="ignore"):
        i = np.arange(n, dtype=np.uint64)
        z = np.uint64(fnv1a64(name)) ^ (i * GOLDEN)
        z = z + GOLDEN
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(40)).astype(np.float32) / np.float32(16777216.0)


def seeded(name, n, scale, offset):
    """seed::tensor(name, n, scale, offset), bit for bit (f32 arithmetic)."""
    u = unit(name, n)
    return (np.float32(2.0) * u - np.float32(1.0)) * np.float32(scale) + np.float32(offset)


# ---------------------------------------------------------------- files
def bf16_bits(x):
    b = np.ascontiguousarray(x, dtype=np.float32).view(np.uint32).astype(np.uint64)
    return ((b + 0x7FFF + ((b >> 16) & 1)) >> 16).astype(np.uint16)


def from_bf16(bits):
    return (bits.astype(np.uint32) << 16).view(np.float32)


def stored(x, dtype):
    """The f32 values a reader gets back from `x` stored as `dtype`."""
    x = np.asarray(x, dtype=np.float32)
    if dtype == "F32":
        return x
    if dtype == "F16":
        return x.astype(np.float16).astype(np.float32)
    if dtype == "BF16":
        return from_bf16(bf16_bits(x))
    raise ValueError(dtype)


def save_st(path, tensors, metadata=None):
    """tensors: {name: (dtype 'F32'|'F16'|'BF16', array)} -> a safetensors file."""
    header, blobs, off = {}, [], 0
    for name, (dt, a) in tensors.items():
        a = np.asarray(a, dtype=np.float32)
        if dt == "F32":
            raw = a.astype("<f4").tobytes()
        elif dt == "F16":
            raw = a.astype("<f2").tobytes()
        else:
            raw = bf16_bits(a).astype("<u2").tobytes()
        header[name] = {"dtype": dt, "shape": list(a.shape), "data_offsets": [off, off + len(raw)]}
        blobs.append(raw)
        off += len(raw)
    if metadata:
        header["__metadata__"] = metadata
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for b in blobs:
            f.write(b)


# ---------------------------------------------------------------- the readout
def readout(tokens, bank):
    """tokens [..., C] (f32 values) -> (dhat [...], alpha [..., K], f [...]) in float64."""
    c = tokens.shape[-1]
    z = tokens.reshape(-1, c).astype(np.float64)
    z = (z - bank["token_mean"].astype(np.float64)) / bank["token_std"].astype(np.float64)
    z = z / np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-12)
    logits = z @ bank["bank"].astype(np.float64).T / np.exp(np.float64(bank["log_tau"][0]))
    logits -= logits.max(axis=1, keepdims=True)
    e = np.exp(logits)
    alpha = e / e.sum(axis=1, keepdims=True)
    f = alpha @ bank["scores"].astype(np.float64)
    dhat = (f - np.float64(bank["map_mean"][0])) / np.float64(bank["map_std"][0])
    grid = tokens.shape[:-1]
    k = alpha.shape[1]
    return dhat.reshape(grid), alpha.reshape(grid + (k,)), f.reshape(grid)


def effective(alpha_rows):
    """Effective number per row, and the smallest distance of a cumulative sum to the 90 % goal
    (the test needs the GPU's f32 α to land on the same side)."""
    a = -np.sort(-alpha_rows, axis=1)
    cs = np.cumsum(a, axis=1)
    goal = MASS * cs[:, -1:]
    n = np.argmax(cs >= goal, axis=1) + 1
    r = np.arange(len(n))
    above = cs[r, n - 1] - goal[:, 0]
    below = np.where(n > 1, goal[:, 0] - cs[r, np.maximum(n - 2, 0)], np.inf)
    return n, float(min(above.min(), below.min()))


def stats(alpha_rows, ground):
    rows = alpha_rows[ground]
    n, margin = effective(rows)
    return rows.mean(axis=0), float(n.mean()), float(np.median(n)), margin


def bhattacharyya(usages):
    u = np.stack(usages)
    return np.sqrt(u[:, None, :] * u[None, :, :]).sum(axis=2)


def save_npy(path, a):
    np.save(path, a)


# ---------------------------------------------------------------- cases
def make_k256():
    k, c = 256, 2560
    d = os.path.join(OUT, "k256_c2560")
    os.makedirs(d, exist_ok=True)
    # must match tests/teacher.rs `seeded_bank`
    bank = {
        "bank": seeded("teacher.bank", k * c, 0.52, 0.0).reshape(k, c),
        "token_mean": seeded("teacher.token_mean", c, 2.0, 0.5),
        "token_std": seeded("teacher.token_std", c, 0.5, 1.0),
        "scores": seeded("teacher.scores", k, 1.0, 0.0),
        "log_tau": np.array([np.log(0.07)], dtype=np.float32),
        "map_mean": np.array([0.1], dtype=np.float32),
        "map_std": np.array([0.8], dtype=np.float32),
    }
    rng = np.random.default_rng(256)
    tokens = bank["token_mean"] + bank["token_std"] * rng.standard_normal((3, 5, c)).astype(np.float32) * 1.3
    tokens = stored(tokens, "F16")
    save_npy(os.path.join(d, "tokens.npy"), tokens.astype(np.float16))
    dhat, alpha, _ = readout(tokens, bank)
    save_st(os.path.join(d, "expected.safetensors"),
            {"dhat": ("F32", dhat), "alpha": ("F32", alpha)})
    print(f"k256_c2560: dhat std {dhat.std():.3f}, max alpha {alpha.max():.3f}")


def make_k7():
    k, c = 7, 5
    d = os.path.join(OUT, "k7_c5")
    os.makedirs(d, exist_ok=True)
    rng = np.random.default_rng(7)
    bank = {
        "bank": stored(rng.uniform(-0.8, 0.8, (k, c)), "F16"),
        "token_mean": stored(rng.uniform(-1, 1, c), "F16"),
        "token_std": stored(rng.uniform(0.5, 2.0, c), "F16"),
        "scores": stored(rng.standard_normal(k), "F16"),
        "log_tau": stored([np.log(0.2)], "F16"),
        "map_mean": stored([-0.25], "F16"),
        "map_std": stored([1.5], "F16"),
    }
    save_st(os.path.join(d, "bank.safetensors"), {n: ("F16", v) for n, v in bank.items()},
            {"made_by": "tools/make_teacher_fixtures.py"})
    tokens = stored(bank["token_mean"] + bank["token_std"] * rng.standard_normal((2, 3, 4, c)), "BF16")
    save_st(os.path.join(d, "tokens.safetensors"),
            {"tokens": ("BF16", tokens), "frame_ids": ("F32", np.arange(2, dtype=np.float32))})
    dhat, alpha, _ = readout(tokens, bank)
    save_st(os.path.join(d, "expected.safetensors"),
            {"dhat": ("F32", dhat), "alpha": ("F32", alpha)})
    print(f"k7_c5: dhat std {dhat.std():.3f}")


def make_k300():
    k, c = 300, 131
    d = os.path.join(OUT, "k300_c131")
    for sub in ("tokens", "masks"):
        os.makedirs(os.path.join(d, sub), exist_ok=True)
    for seed in range(300, 400):
        rng = np.random.default_rng(seed)
        mean = rng.uniform(-1, 3, c).astype(np.float32)
        std = rng.uniform(0.3, 2.0, c).astype(np.float32)
        bank = {
            "bank": stored(rng.uniform(-0.6, 0.6, (k, c)), "BF16"),
            "token_mean": stored(mean + rng.uniform(-0.1, 0.1, c), "BF16"),
            "token_std": stored(std * rng.uniform(0.9, 1.1, c), "BF16"),
            "scores": stored(rng.standard_normal(k), "BF16"),
            "log_tau": stored([np.log(0.04)], "BF16"),
            "map_mean": stored([0.05], "BF16"),
            "map_std": stored([0.6], "BF16"),
        }
        shapes = {"a": (5, 7, c), "b": (2, 5, 7, c), "c": (2, 3, 4, c)}
        dtypes = {"a": "F32", "b": "F32", "c": "F16"}
        toks, masks = {}, {}
        for i, (name, shape) in enumerate(shapes.items()):
            shift = rng.standard_normal(c) * 0.8  # each input its own domain
            x = mean + std * (rng.standard_normal(shape) + shift)
            toks[name] = stored(x, dtypes[name])
        masks["a"] = rng.random((5, 7)) < 0.6
        masks["b"] = rng.random((2, 5, 7)) < 0.6
        masks["c"] = rng.random((3, 4)) < 0.6
        ground = {
            "a": masks["a"].reshape(-1),
            "b": masks["b"].reshape(-1),
            "c": np.broadcast_to(masks["c"], (2, 3, 4)).reshape(-1),
        }
        out = {}
        res = {}
        margin = np.inf
        for name in shapes:
            dhat, alpha, f = readout(toks[name], bank)
            rows = alpha.reshape(-1, k)
            res[name] = (dhat, alpha, f, rows)
            for g in (ground[name], np.ones_like(ground[name])):
                margin = min(margin, stats(rows, g)[3])
        if margin > 2e-5:
            break
    else:
        raise SystemExit("no seed gives effective-number margins > 2e-5")
    print(f"k300_c131: seed {seed}, effective-number margin {margin:.2e}")

    save_st(os.path.join(d, "bank.safetensors"), {n: ("BF16", v) for n, v in bank.items()})
    save_st(os.path.join(d, "partial_bank.safetensors"),
            {n: ("BF16", bank[n]) for n in ("bank", "scores", "log_tau")})
    save_st(os.path.join(d, "tokens", "a.safetensors"), {"x": ("F32", toks["a"])})
    save_npy(os.path.join(d, "tokens", "b.npy"), toks["b"].astype(np.float32))
    save_npy(os.path.join(d, "tokens", "c.npy"), toks["c"].astype(np.float16))
    for name, m in masks.items():
        save_npy(os.path.join(d, "masks", f"{name}.npy"), m)

    for name in shapes:
        dhat, alpha, f, rows = res[name]
        out[f"dhat_{name}"] = ("F32", dhat)
        if name != "b":
            out[f"alpha_{name}"] = ("F32", alpha)
    for suffix, use_mask in (("ground", True), ("all", False)):
        us, em, ed = [], [], []
        for name in shapes:
            rows = res[name][3]
            g = ground[name] if use_mask else np.ones(rows.shape[0], dtype=bool)
            u, mean_n, med_n, _ = stats(rows, g)
            us.append(u)
            em.append(mean_n)
            ed.append(med_n)
        out[f"usage_{suffix}"] = ("F32", np.stack(us))
        out[f"eff_mean_{suffix}"] = ("F32", np.array(em))
        out[f"eff_median_{suffix}"] = ("F32", np.array(ed))
        out[f"bhattacharyya_{suffix}"] = ("F32", bhattacharyya(us))
        out[f"counted_{suffix}"] = ("F32", np.array([
            (ground[n] if use_mask else np.ones_like(ground[n])).sum() for n in shapes], dtype=np.float64))

    # teacher-norm: token statistics over every token of a, b, c (ddof = 0), then f through the
    # partial bank with those statistics, its mean/std (ddof = 0) over ground tokens
    allt = np.concatenate([toks[n].reshape(-1, c).astype(np.float64) for n in shapes])
    tm, ts = allt.mean(axis=0), allt.std(axis=0)
    nb = dict(bank)
    nb["token_mean"] = tm.astype(np.float32)
    nb["token_std"] = ts.astype(np.float32)
    nb["map_mean"] = np.array([0.0], dtype=np.float32)
    nb["map_std"] = np.array([1.0], dtype=np.float32)
    fs = np.concatenate([readout(toks[n], nb)[2].reshape(-1)[ground[n]] for n in shapes])
    fs_all = np.concatenate([readout(toks[n], nb)[2].reshape(-1) for n in shapes])
    out["norm_token_mean"] = ("F32", tm)
    out["norm_token_std"] = ("F32", ts)
    out["norm_map"] = ("F32", np.array([fs.mean(), fs.std(), fs_all.mean(), fs_all.std()]))
    save_st(os.path.join(d, "expected.safetensors"), out)
    print("k300_c131: usage BC (ground)\n", bhattacharyya(
        [out["usage_ground"][1][i] for i in range(3)]).round(3))


def main():
    make_k256()
    make_k7()
    make_k300()
    total = 0
    for root, _, files in os.walk(OUT):
        total += sum(os.path.getsize(os.path.join(root, f)) for f in files)
    print(f"tests/fixtures/teacher: {total / 1024:.0f} KiB")


if __name__ == "__main__":
    main()
