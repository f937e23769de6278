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
RGB2YIQ = np.array([[0.299, 0.587, 0.114],
                    [0.595716, -0.274453, -0.321263],
                    [0.211456, -0.522591, 0.311135]], dtype=np.float64)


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


def photometric(x: torch.Tensor, f: dict[str, np.ndarray]) -> torch.Tensor:
    """x: [N, 3, H, W] RGB in [0, 1]; f: sample()'s factors for N images. Returns [N, 3, H, W] in [0, 1]."""
    n = x.shape[0]
    dt, dev = x.dtype, x.device

    def t(a, shape):
        return torch.as_tensor(np.asarray(a, np.float64).reshape(shape), dtype=dt, device=dev)

    luma = t(LUMA, (1, 3, 1, 1))
    x = x * t(f["gain"], (n, 1, 1, 1)) * t(f["channel"], (n, 3, 1, 1))
    y = (x * luma).sum(1, keepdim=True)
    x = y + t(f["saturation"], (n, 1, 1, 1)) * (x - y)
    m = t(np.stack([hue_matrix(float(a)) for a in f["hue"]]), (n, 3, 3))
    x = torch.einsum("nij,njhw->nihw", m, x)
    mean = (x * luma).sum(1, keepdim=True).mean((2, 3), keepdim=True)
    x = mean + t(f["contrast"], (n, 1, 1, 1)) * (x - mean)
    return x.clamp(0.0, 1.0)
