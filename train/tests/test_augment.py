"""--augment: the photometric augmentation's shape, range, determinism, identity, one hand-computed pixel, and
the training run it changes (reproducible for a seed)."""

import math

import numpy as np
import pytest
import torch
from test_train import args_for

from travpro_train import augment as aug
from travpro_train.cli import main


def factors(n, gain=1.0, channel=(1.0, 1.0, 1.0), saturation=1.0, hue_deg=0.0, contrast=1.0):
    return {
        "gain": np.full(n, gain),
        "channel": np.tile(np.asarray(channel, float), (n, 1)),
        "saturation": np.full(n, saturation),
        "hue": np.full(n, math.radians(hue_deg)),
        "contrast": np.full(n, contrast),
    }


def test_shape_range_and_determinism_for_a_seed():
    x = torch.rand((5, 3, 8, 12), generator=torch.Generator().manual_seed(0))
    f = aug.sample(5, seed=7, step=3, hue_deg=180.0)
    assert f["channel"].shape == (5, 3) and all(f[k].shape == (5,) for k in ("gain", "saturation", "hue", "contrast"))
    assert (0.55 <= f["gain"]).all() and (f["gain"] <= 1.25).all() and (np.abs(f["hue"]) <= math.pi).all()
    y = aug.photometric(x, f)
    assert y.shape == x.shape and y.dtype == x.dtype
    assert float(y.min()) >= 0.0 and float(y.max()) <= 1.0
    assert not torch.allclose(y, x, atol=1e-2)
    g = aug.sample(5, seed=7, step=3, hue_deg=180.0)
    assert all(np.array_equal(f[k], g[k]) for k in f)
    assert torch.equal(aug.photometric(x, g), y)
    other = aug.sample(5, seed=7, step=4, hue_deg=180.0)
    assert not np.array_equal(other["gain"], f["gain"])
    assert not np.array_equal(aug.sample(5, seed=8, step=3)["gain"], f["gain"])
    # images are augmented independently: different factors per image
    assert len(set(f["gain"].tolist())) == 5
    # strength 0 and no hue: the identity
    z = aug.sample(5, seed=7, step=3, strength=0.0, hue_deg=0.0)
    torch.testing.assert_close(aug.photometric(x, z), x, rtol=0, atol=1e-6)


def test_identity_when_all_factors_are_1():
    x = torch.tensor([[[[0.2, 0.9]], [[0.5, 0.1]], [[0.7, 0.4]]]])  # [1, 3, 1, 2]
    y = aug.photometric(x, factors(1))
    torch.testing.assert_close(y, x, rtol=0, atol=1e-6)
    assert y[0, :, 0, 0].tolist() == pytest.approx([0.2, 0.5, 0.7], abs=1e-6)


def test_one_pixel_by_hand():
    # two pixels; gain 0.8, channel gains (1.1, 0.9, 1.0), saturation 1.5, hue 180°, contrast 1.25. A YIQ
    # rotation by 180° negates I and Q and keeps Y: RGB' = 2Y − RGB (YIQ → RGB has the column (1, 1, 1) for Y).
    px = [(0.2, 0.5, 0.7), (0.9, 0.1, 0.4)]
    x = torch.tensor(px, dtype=torch.float64).T.reshape(1, 3, 1, 2)
    y = aug.photometric(x, factors(1, 0.8, (1.1, 0.9, 1.0), 1.5, 180.0, 1.25))

    def luma(v):
        return 0.299 * v[0] + 0.587 * v[1] + 0.114 * v[2]

    out = []
    for r, g, b in px:
        v = [0.8 * 1.1 * r, 0.8 * 0.9 * g, 0.8 * 1.0 * b]
        lum = luma(v)
        v = [lum + 1.5 * (c - lum) for c in v]
        lum = luma(v)
        out.append([2 * lum - c for c in v])
    mean = (luma(out[0]) + luma(out[1])) / 2
    want = [[min(1.0, max(0.0, mean + 1.25 * (c - mean))) for c in p] for p in out]
    # pixel 0 on paper: v = (0.176, 0.36, 0.56), Y = 0.327784; saturated (0.100108, 0.376108, 0.676108);
    # rotated (0.55546, 0.27946, −0.02054); pixel 1's Y = 0.315552, so contrast about 0.321668 → (0.613908,
    # 0.268908, 0) after the clamp
    assert want[0] == pytest.approx([0.613908, 0.268908, 0.0], abs=1e-6)
    assert any(c == 0.0 or c == 1.0 for p in want for c in p)  # the clamp is exercised
    np.testing.assert_allclose(y[0, :, 0, :].T.numpy(), np.array(want), rtol=0, atol=1e-9)


def test_hue_rotation_against_the_published_yiq_matrices():
    # 90°: (I, Q) → (−Q, I); the FCC YIQ matrices to 3-4 decimals, hence the tolerance
    fwd = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
    inv = np.array([[1.0, 0.956, 0.621], [1.0, -0.272, -0.647], [1.0, -1.106, 1.703]])
    rgb = np.array([0.3, 0.6, 0.2])
    yy, i, q = fwd @ rgb
    want = inv @ np.array([yy, -q, i])
    x = torch.tensor(rgb, dtype=torch.float64).reshape(1, 3, 1, 1)
    got = aug.photometric(x, factors(1, hue_deg=90.0))[0, :, 0, 0].numpy()
    np.testing.assert_allclose(got, want, rtol=0, atol=3e-3)
    assert float(aug.hue_matrix(0.0).__sub__(np.eye(3)).__abs__().max()) < 1e-12


def sequential(x, f):
    """The augmentation step by step in numpy f64, in its documented order (the fused code's reference)."""
    x = np.asarray(x, np.float64)
    luma = np.array(aug.LUMA)[None, :, None, None]
    x = x * f["gain"][:, None, None, None] * f["channel"][:, :, None, None]
    y = (x * luma).sum(1, keepdims=True)
    x = y + f["saturation"][:, None, None, None] * (x - y)
    yiq = np.einsum("ij,njhw->nihw", aug.RGB2YIQ, x)
    c, s = np.cos(f["hue"])[:, None, None], np.sin(f["hue"])[:, None, None]
    yiq = np.stack([yiq[:, 0], c * yiq[:, 1] - s * yiq[:, 2], s * yiq[:, 1] + c * yiq[:, 2]], 1)
    x = np.einsum("ij,njhw->nihw", np.linalg.inv(aug.RGB2YIQ), yiq)
    mean = (x * luma).sum(1, keepdims=True).mean((2, 3), keepdims=True)
    x = mean + f["contrast"][:, None, None, None] * (x - mean)
    return np.clip(x, 0.0, 1.0)


def test_fused_augmentation_equals_the_step_by_step_one():
    x = torch.rand((6, 3, 16, 24), generator=torch.Generator().manual_seed(3))
    f = aug.sample(6, seed=11, step=2, strength=1.5, hue_deg=180.0)
    want = sequential(x.numpy(), f)
    assert (want == 0.0).any() and (want == 1.0).any()  # both clamps exercised
    np.testing.assert_allclose(aug.photometric(x.double(), f).numpy(), want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(aug.photometric(x, f).numpy(), want, rtol=0, atol=2e-6)


def test_training_with_augment_is_reproducible_and_differs(dataset, backbone, tmp_path):
    assert main(args_for(dataset, backbone, tmp_path / "a", "--augment", "--augment-hue", "180")) == 0
    assert main(args_for(dataset, backbone, tmp_path / "b", "--augment", "--augment-hue", "180")) == 0
    assert main(args_for(dataset, backbone, tmp_path / "c")) == 0
    a, b, c = (torch.load(tmp_path / r / "checkpoint.pt", weights_only=False) for r in "abc")
    assert a["config"]["augment"] is True and c["config"]["augment"] is False
    for k in a["trainable"]:
        assert torch.equal(a["trainable"][k], b["trainable"][k])
    assert any(not torch.allclose(a["trainable"][k], c["trainable"][k]) for k in a["trainable"])
    assert main(args_for(dataset, backbone, tmp_path / "d", "--augment", "--augment-hue", "200")) == 2


def test_resume_with_augment_continues_exactly(dataset, backbone, tmp_path, monkeypatch):
    from travpro_train import student

    aug_args = ("--augment", "--augment-hue", "180")
    assert main(args_for(dataset, backbone, tmp_path / "a", *aug_args)) == 0
    real = student.step_loss

    def killed_at_5(model, man, cfg, step, device):
        if step == 4:  # steps 1-4 done, the checkpoint holds step 3
            raise KeyboardInterrupt
        return real(model, man, cfg, step, device)

    monkeypatch.setattr(student, "step_loss", killed_at_5)
    with pytest.raises(KeyboardInterrupt):
        main(args_for(dataset, backbone, tmp_path / "b", *aug_args))
    monkeypatch.setattr(student, "step_loss", real)
    assert main(args_for(dataset, backbone, tmp_path / "b", "--resume")) == 2  # without --augment: refused
    assert main(args_for(dataset, backbone, tmp_path / "b", "--resume", *aug_args)) == 0
    a = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)
    b = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)
    assert a["step"] == b["step"] == 6
    for k in a["trainable"]:
        torch.testing.assert_close(b["trainable"][k], a["trainable"][k], rtol=0, atol=1e-6)


def test_a_checkpoint_from_before_augment_resumes_without_it(dataset, backbone, tmp_path):
    run = tmp_path / "old"
    assert main(args_for(dataset, backbone, run)) == 0
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    for k in ("augment", "augment_strength", "augment_hue"):
        del ck["config"][k]
    ck["step"] = 3
    torch.save(ck, run / "checkpoint.pt")
    assert main(args_for(dataset, backbone, run, "--resume", "--augment")) == 2
    assert main(args_for(dataset, backbone, run, "--resume")) == 0
