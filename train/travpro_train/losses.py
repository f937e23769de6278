"""The student loss L = L_ng + w_d·L_dist + w_r·L_rank(d; P_cond) (the paper's Eq. student-loss)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def loss_ng(logits: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """BCE(π, y) with π = σ(logits), the mean over every cell of the batch; y = 1 marks non-ground."""
    return F.binary_cross_entropy_with_logits(logits, y.to(logits.dtype), reduction="mean")


def loss_dist(d: torch.Tensor, dhat: torch.Tensor, ground: torch.Tensor) -> torch.Tensor:
    """smooth-ℓ1 (β = 1) between d and the teacher map d̂, the mean over the batch's ground cells
    (0 when the batch has none)."""
    if not bool(ground.any()):
        return d.sum() * 0.0
    return F.smooth_l1_loss(d[ground], dhat[ground].to(d.dtype), beta=1.0, reduction="mean")


def region_score(d: torch.Tensor, cover: torch.Tensor) -> torch.Tensor:
    """s̄(R) = Σ c·d / Σ c over the grid, c the region's coverage of each cell ([h, w] each)."""
    c = cover.to(d.dtype)
    return (c * d).sum() / c.sum()


def loss_rank(pos: torch.Tensor, neg: torch.Tensor) -> torch.Tensor:
    """−Σ log σ(s̄(R⁺) − s̄(R⁻)) over the pairs (a sum, as the paper's rank loss); 0 without pairs."""
    if pos.numel() == 0:
        return pos.sum() * 0.0
    return F.softplus(neg - pos).sum()


def total(ng, dist, rank, wd: float, wr: float) -> torch.Tensor:
    return ng + wd * dist + wr * rank
