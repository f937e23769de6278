"""`travpro-train features`: a fixed, non-learned filter bank per P × P patch, written in the token format
of `travpro-train tokens` (`tokens` [h, w, C] f32 safetensors, same directory rule), so that `travpro
teacher-norm`, `bank`, `fit-teacher` and `teacher` run on it unchanged.

Why: in the miniature pipeline (examples/mini/) the tokens of a tiny *random* Qwen3-VL separate the terrain
classes in the training domain but not in the held-out one (other palettes and lighting). This extractor
stands in for the VLM there; it is not the paper's Φ_ℓ.

Each image is resized to `--size` (PIL bilinear; skipped when already that size), read as RGB in [0, 1]
(+ 1/255 so logs stay finite), and cut into P × P patches (grid (H/P) × (W/P)). Per patch, C = 20 channels,
every one invariant to a global gain of the lighting (all but 1 and 2 also to a per-channel tint):

 0      log mean luminance of the patch − log mean luminance of the image
 1, 2   patch means of log(R/G), log(B/G)                      (chromaticity)
 3, 4   patch std of log(R/G), log(B/G)                        (hue variation)
 5      std / mean of the luminance                            (local contrast)
 6, 7   mean |∂x log L|, |∂y log L|                            (fine gradients)
 8, 9   the same on log L 2 × 2-average-pooled                 (medium scale)
 10, 11 the same on log L 4 × 4-average-pooled                 (coarse scale)
 12     mean |∇² log L| (4-neighbour Laplacian)                (fine texture)
 13     log((|∂y| + ε)/(|∂x| + ε)) at the fine scale           (orientation)
 14     the same at the medium scale
 15, 16 mean of log L's positive / negative deviations beyond 2 std from the patch mean (speckles, pits)
 17, 18 energy of a 1-D horizontal / vertical Gabor (period 4 px, cosine phase) on log L, per patch mean
 19     the same for period 8 px, vertical
"""

from __future__ import annotations

import os

import numpy as np
from PIL import Image
from safetensors.numpy import save_file
from tqdm import tqdm

from .images import InputError, open_image, to_rgb8, walk_inputs

CHANNELS = 20
EPS = 1.0 / 255.0


def _blocks(a: np.ndarray, p: int) -> np.ndarray:
    """[H, W] → [H/p, W/p, p·p]: each patch's values."""
    h, w = a.shape
    return a.reshape(h // p, p, w // p, p).transpose(0, 2, 1, 3).reshape(h // p, w // p, p * p)


def _pool(a: np.ndarray, k: int) -> np.ndarray:
    h, w = a.shape
    return a.reshape(h // k, k, w // k, k).mean(axis=(1, 3))


def _patch_mean(a: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """Mean of a map over each of the grid's cells (the map's size is a multiple of the grid)."""
    gh, gw = grid
    h, w = a.shape
    return a.reshape(gh, h // gh, gw, w // gw).mean(axis=(1, 3))


def _grad(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """|∂x|, |∂y| by forward differences, the last column/row repeated so the size is kept."""
    gx = np.abs(np.diff(a, axis=1, append=a[:, -1:]))
    gy = np.abs(np.diff(a, axis=0, append=a[-1:, :]))
    return gx, gy


def _gabor_energy(a: np.ndarray, period: float, axis: int) -> np.ndarray:
    """|a ∗ g| for a 1-D zero-mean Gabor g along `axis` (cos(2πx/period)·gauss, σ = period/2), reflect edges."""
    sigma = period / 2.0
    r = int(np.ceil(2 * sigma))
    x = np.arange(-r, r + 1, dtype=np.float64)
    g = np.cos(2 * np.pi * x / period) * np.exp(-0.5 * (x / sigma) ** 2)
    g -= g.mean()
    pad = [(0, 0), (0, 0)]
    pad[axis] = (r, r)
    ap = np.pad(a, pad, mode="reflect")
    out = np.zeros_like(a, dtype=np.float64)
    n = a.shape[axis]
    for i, gi in enumerate(g):
        sl = [slice(None), slice(None)]
        sl[axis] = slice(i, i + n)
        out += gi * ap[tuple(sl)]
    return np.abs(out)


def features(rgb8: np.ndarray, patch: int = 16) -> np.ndarray:
    """The filter bank of one 8-bit RGB image [H, W, 3] (H, W multiples of 4·patch/4 and of patch): float32
    [H/patch, W/patch, CHANNELS]."""
    h, w, _ = rgb8.shape
    if h % patch or w % patch or patch % 4:
        raise ValueError(f"image {h}x{w} is not a multiple of the patch {patch} (itself a multiple of 4)")
    grid = (h // patch, w // patch)
    x = rgb8.astype(np.float64) / 255.0 + EPS
    lum = x.mean(axis=2)
    log_l = np.log(lum)
    rg, bg = np.log(x[..., 0] / x[..., 1]), np.log(x[..., 2] / x[..., 1])
    out = np.zeros((*grid, CHANNELS), np.float64)
    lb = _blocks(lum, patch)
    out[..., 0] = np.log(lb.mean(-1)) - np.log(lum.mean())
    out[..., 1], out[..., 2] = _patch_mean(rg, grid), _patch_mean(bg, grid)
    out[..., 3], out[..., 4] = _blocks(rg, patch).std(-1), _blocks(bg, patch).std(-1)
    out[..., 5] = lb.std(-1) / lb.mean(-1)
    gx, gy = _grad(log_l)
    out[..., 6], out[..., 7] = _patch_mean(gx, grid), _patch_mean(gy, grid)
    l2 = _pool(log_l, 2)
    gx2, gy2 = _grad(l2)
    out[..., 8], out[..., 9] = _patch_mean(gx2, grid), _patch_mean(gy2, grid)
    l4 = _pool(log_l, 4)
    gx4, gy4 = _grad(l4)
    out[..., 10], out[..., 11] = _patch_mean(gx4, grid), _patch_mean(gy4, grid)
    lp = np.pad(log_l, 1, mode="edge")
    lap = np.abs(4 * log_l - lp[:-2, 1:-1] - lp[2:, 1:-1] - lp[1:-1, :-2] - lp[1:-1, 2:])
    out[..., 12] = _patch_mean(lap, grid)
    e = 1e-3
    out[..., 13] = np.log((out[..., 7] + e) / (out[..., 6] + e))
    out[..., 14] = np.log((out[..., 9] + e) / (out[..., 8] + e))
    b = _blocks(log_l, patch)
    dev = b - b.mean(-1, keepdims=True)
    s = b.std(-1, keepdims=True) + 1e-6
    out[..., 15] = np.where(dev > 2 * s, dev, 0).mean(-1)
    out[..., 16] = np.where(dev < -2 * s, -dev, 0).mean(-1)
    out[..., 17] = _patch_mean(_gabor_energy(log_l, 4.0, 1), grid)
    out[..., 18] = _patch_mean(_gabor_energy(log_l, 4.0, 0), grid)
    out[..., 19] = _patch_mean(_gabor_energy(log_l, 8.0, 0), grid)
    return out.astype(np.float32)


def load(path: str, size: tuple[int, int]) -> np.ndarray:
    im = to_rgb8(open_image(path))
    h, w = size
    if im.size != (w, h):
        im = im.resize((w, h), Image.BILINEAR)
    return np.asarray(im, dtype=np.uint8)


def run(args) -> int:
    if args.patch <= 0 or args.patch % 4:
        raise InputError("--patch must be a positive multiple of 4")
    h, w = args.size
    if h % args.patch or w % args.patch:
        raise InputError(f"--size {h}x{w} is not a multiple of --patch {args.patch}")
    jobs = walk_inputs(args.images, ".safetensors")
    if not jobs:
        raise InputError("no images found (.png, .jpg, .jpeg)")
    if args.skip_existing:
        jobs = [(s, r) for s, r in jobs if not os.path.exists(os.path.join(args.out, r))]
    meta = {
        "extractor": "travpro_train.features",
        "channels": str(CHANNELS),
        "patch": str(args.patch),
        "size": f"{h}x{w}",
        "resize": "PIL bilinear",
    }
    failed = 0
    for src, rel in tqdm(jobs, disable=True if args.quiet else None, unit="img"):
        try:
            f = features(load(src, args.size), args.patch)
        except InputError as e:
            print(f"error: {e}")
            failed += 1
            continue
        dst = os.path.join(args.out, rel)
        os.makedirs(os.path.dirname(dst) or ".", exist_ok=True)
        tmp = os.path.join(os.path.dirname(dst) or ".", f".{os.path.basename(dst)}.tmp{os.getpid()}")
        save_file({"tokens": np.ascontiguousarray(f)}, tmp, metadata=meta)
        os.replace(tmp, dst)
    print(f"features: {len(jobs) - failed} image(s) → {args.out}" + (f", {failed} failed" if failed else ""))
    return 1 if failed else 0
