"""Random weights of a realistic scale for tiny test and mini-run models (no download)."""

import math

import numpy as np
import torch


def randomize(model: torch.nn.Module, gen: torch.Generator) -> None:
    """Overwrites every parameter in place, drawing from `gen` in `named_parameters` order: LayerScale
    0.1–0.6, norm weights ≈ 1, biases ±0.2, fan-in-scaled matrices, unit-scale tokens (HF's init leaves
    LayerScale at 1 and tokens tiny, which hides mistakes in a parity test); mask tokens are left alone."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("mask_token"):
                continue
            if "layer_scale" in name:
                p.copy_(0.1 + 0.5 * torch.rand(p.shape, generator=gen))
            elif "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.2 * torch.randn(p.shape, generator=gen))
            elif name.endswith("bias"):
                p.copy_(0.2 * torch.randn(p.shape, generator=gen))
            elif p.dim() >= 2 and "token" not in name:
                p.copy_(torch.randn(p.shape, generator=gen) / math.sqrt(int(np.prod(p.shape[1:]))))
            else:
                p.copy_(torch.randn(p.shape, generator=gen))
