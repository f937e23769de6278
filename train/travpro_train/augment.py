"""Photometric augmentation for `travpro-train student --augment` (our addition, not the paper's recipe).

Per training image, independently, on the [0, 1] RGB tensor before ImageNet normalisation, in this order: a
global brightness gain, a per-channel gain, a saturation change (a mix with the luminance), a hue rotation
(in YIQ, about the Y axis), a contrast change (about the image's mean luminance), then a clamp to [0, 1].
The targets (teacher maps, masks) are unchanged. The factors come from numpy's default_rng([seed, 2, step]),
so a run is reproducible and a resumed run draws the same factors as an uninterrupted one."""

from __future__ import annotations

import math

import numpy as np
import torch

# the ranges at strength 1: factors U(lo, hi); the hue angle's default bound (degrees)
GAIN = (0.55, 1.25)
CHANNEL = (0.8, 1.2)
SATURATION = (0.5, 1.5)
HUE_DEG = 60.0
CONTRAST = (0.7, 1.3)
LUMA = (0.299, 0.587, 0.114)  # Rec. 601, the Y row of YIQ
RGB2YIQ = np.array(
    [[0.299, 0.587, 0.114], [0.595716, -0.274453, -0.321263], [0.211456, -0.522591, 0.311135]], dtype=np.float64
)


def _scaled(r: tuple[float, float], s: float) -> tuple[float, float]:
    """A factor range about 1 scaled by the strength s (s = 0: the identity; s = 1: r)."""
    return 1.0 + s * (r[0] - 1.0), 1.0 + s * (r[1] - 1.0)


def sample(n: int, seed: int, step: int, strength: float = 1.0, hue_deg: float = HUE_DEG) -> dict[str, np.ndarray]:
    """The factors of step `step`'s n images: gain [n], channel [n, 3], saturation [n], hue [n] (radians,
    U(−hue_deg, hue_deg)°), contrast [n]. `strength` scales the factor ranges about 1."""
    rng = np.random.default_rng([seed, 2, step])
    return {
        "gain": rng.uniform(*_scaled(GAIN, strength), size=n),
        "channel": rng.uniform(*_scaled(CHANNEL, strength), size=(n, 3)),
        "saturation": rng.uniform(*_scaled(SATURATION, strength), size=n),
        "hue": np.deg2rad(rng.uniform(-hue_deg, hue_deg, size=n)),
        "contrast": rng.uniform(*_scaled(CONTRAST, strength), size=n),
    }


def hue_matrix(theta: float) -> np.ndarray:
    """RGB → RGB: to YIQ, rotate (I, Q) by theta, back to RGB. theta = 0 gives the identity."""
    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)
    return np.linalg.inv(RGB2YIQ) @ rot @ RGB2YIQ


def matrices(f: dict[str, np.ndarray]) -> np.ndarray:
    """The linear part of gain, channel gains, saturation and hue rotation for each image: f64 [n, 3, 3]
    (x' = M x per pixel). Saturation is y + s·(x − y) = (s·I + (1 − s)·1·Lᵀ) x with L the luma row."""
    n = len(f["gain"])
    luma = np.asarray(LUMA, np.float64)
    s = np.asarray(f["saturation"], np.float64)[:, None, None]
    sat = s * np.eye(3) + (1.0 - s) * np.outer(np.ones(3), luma)[None]
    gains = np.asarray(f["gain"], np.float64)[:, None] * np.asarray(f["channel"], np.float64).reshape(n, 3)
    hue = np.stack([hue_matrix(float(a)) for a in f["hue"]])
    return hue @ sat @ (gains[:, :, None] * np.eye(3))


def photometric(x: torch.Tensor, f: dict[str, np.ndarray]) -> torch.Tensor:
    """x: [N, 3, H, W] RGB in [0, 1]; f: sample()'s factors for N images. Returns [N, 3, H, W] in [0, 1].

    Every step before the clamp is affine per image, so they run fused as one x' = c·M x + (1 − c)·ȳ with M
    from matrices(), c the contrast and ȳ = Lᵀ M x̄ the mean luminance of M x (x̄ the image's mean colour):
    one pass over the pixels instead of six."""
    n, _, h, w = x.shape
    dt, dev = x.dtype, x.device
    m = matrices(f)
    c = np.asarray(f["contrast"], np.float64)
    xbar = x.mean((2, 3), dtype=torch.float64).cpu().numpy()  # [n, 3]
    ybar = np.einsum("j,nji,ni->n", np.asarray(LUMA, np.float64), m, xbar)
    a = torch.as_tensor(c[:, None, None] * m, dtype=dt, device=dev)
    b = torch.as_tensor(((1.0 - c) * ybar)[:, None, None], dtype=dt, device=dev)
    return torch.baddbmm(b, a, x.reshape(n, 3, h * w)).reshape(n, 3, h, w).clamp_(0.0, 1.0)
