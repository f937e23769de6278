"""Each loss term against a value computed by hand (math, not torch)."""

import math

import numpy as np
import pytest
import torch

from travpro_train import losses
from travpro_train.images import majority


def test_ng_is_the_bce_mean_over_the_batch_cells():
    logits = torch.tensor([[[0.0, math.log(3)], [-math.log(3), 2.0]], [[0.0, 0.0], [0.0, 0.0]]], dtype=torch.float64)
    y = torch.tensor([[[1, 0], [0, 1]], [[0, 0], [0, 0]]], dtype=torch.bool)
    # σ(0) = 1/2, σ(ln 3) = 3/4, σ(−ln 3) = 1/4, σ(2) = 1/(1 + e^−2)
    first = math.log(2) + math.log(4) + math.log(4 / 3) + math.log(1 + math.exp(-2))
    second = 4 * math.log(2)
    assert losses.loss_ng(logits, y).item() == pytest.approx((first + second) / 8, rel=1e-12)


def test_dist_is_smooth_l1_beta1_mean_over_the_batch_ground_cells():
    d = torch.tensor([[[0.5, 10.0]], [[3.0, -0.8]]], dtype=torch.float64)  # [2, 1, 2]
    dhat = torch.tensor([[[0.0, 0.0]], [[1.0, 0.0]]], dtype=torch.float64)
    ground = torch.tensor([[[True, False]], [[True, True]]])
    # |0.5| < 1: 0.5·0.5² = 0.125; |2.0| ≥ 1: 2 − 0.5 = 1.5; |−0.8| < 1: 0.5·0.64 = 0.32; 10 is non-ground
    want = (0.125 + 1.5 + 0.32) / 3  # pooled over the batch's 3 ground cells (not a mean of per-image means)
    assert losses.loss_dist(d, dhat, ground).item() == pytest.approx(want, rel=1e-12)


def test_dist_without_ground_cells_is_zero_and_differentiable():
    d = torch.ones(1, 2, 2, requires_grad=True)
    out = losses.loss_dist(d, torch.zeros(1, 2, 2), torch.zeros(1, 2, 2, dtype=torch.bool))
    assert out.item() == 0.0
    out.backward()
    assert d.grad is not None and float(d.grad.abs().sum()) == 0.0


def test_region_score_is_the_coverage_weighted_mean():
    d = torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=torch.float64)
    c = torch.tensor([[1.0, 0.5], [0.0, 0.0]], dtype=torch.float64)
    assert losses.region_score(d, c).item() == pytest.approx((1 * 1 + 2 * 0.5) / 1.5, rel=1e-12)
    assert losses.region_score(d, torch.ones(2, 2, dtype=torch.float64)).item() == pytest.approx(2.5)


def test_rank_is_the_sum_of_minus_log_sigmoid_of_the_differences():
    pos = torch.tensor([0.3, 2.0, -1.0], dtype=torch.float64)
    neg = torch.tensor([0.3, 1.0, 1.0], dtype=torch.float64)
    # −log σ(0) = ln 2; −log σ(1) = ln(1 + e^−1); −log σ(−2) = ln(1 + e^2)
    want = math.log(2) + math.log(1 + math.exp(-1)) + math.log(1 + math.exp(2))
    assert losses.loss_rank(pos, neg).item() == pytest.approx(want, rel=1e-12)
    assert losses.loss_rank(torch.zeros(0), torch.zeros(0)).item() == 0.0


def test_total_weights():
    t = losses.total(torch.tensor(0.5), torch.tensor(0.25), torch.tensor(2.0), wd=3.0, wr=3.0)
    assert t.item() == pytest.approx(0.5 + 3 * 0.25 + 3 * 2.0)


def test_majority_vote_pooling_ties_go_to_ground():
    m = np.zeros((4, 4), bool)
    m[0:2, 0:2] = [[1, 1], [1, 0]]  # 3/4 → non-ground
    m[0:2, 2:4] = [[1, 0], [0, 0]]  # 1/4 → ground
    m[2:4, 0:2] = [[1, 1], [0, 0]]  # 2/4: a tie → ground
    m[2:4, 2:4] = 1  # 4/4 → non-ground
    assert majority(m, (2, 2)).tolist() == [[True, False], [False, True]]
    # a grid that does not divide the mask: PyTorch's adaptive windows [0, 2) and [1, 3) of 3 rows
    m3 = np.array([[1], [1], [0]], bool)
    assert majority(m3, (2, 1)).tolist() == [[True], [False]]  # rows 0-1: 2/2; rows 1-2: 1/2 (tie)
