"""travpro.Teacher and travpro.metrics against numpy references written from the definitions."""

import numpy as np
import pytest

import travpro
from conftest import write_safetensors


def teacher_numpy(tokens, b):
    """d̂ and α in float64, from the readout's definition (model/teacher.rs's doc comment)."""
    z = (tokens.astype(np.float64) - b["token_mean"]) / b["token_std"]
    z = z / np.maximum(np.linalg.norm(z, axis=-1, keepdims=True), 1e-12)
    logit = z @ b["bank"].astype(np.float64).T / np.exp(np.float64(b["log_tau"][0]))
    logit -= logit.max(axis=-1, keepdims=True)
    a = np.exp(logit)
    a /= a.sum(axis=-1, keepdims=True)
    f = a @ b["scores"].astype(np.float64)
    return (f - b["map_mean"][0]) / b["map_std"][0], a


def make_bank(path, k, c, seed):
    rng = np.random.default_rng(seed)
    b = {
        "bank": rng.normal(size=(k, c)).astype(np.float32),
        "token_mean": rng.normal(size=c).astype(np.float32),
        "token_std": rng.uniform(0.5, 2.0, size=c).astype(np.float32),
        "scores": rng.normal(size=k).astype(np.float32),
        "log_tau": np.array([-2.5], np.float32),
        "map_mean": np.array([0.1], np.float32),
        "map_std": np.array([0.7], np.float32),
    }
    b["bank"] /= np.linalg.norm(b["bank"], axis=1, keepdims=True)
    write_safetensors(path, b)
    return b


def assert_dhat(got, want):
    # the Rust tests' bar (tests/teacher.rs): |Δd̂| ≤ 1e-5 · std(d̂)
    err = np.abs(got.astype(np.float64) - want).max() / want.std()
    assert err <= 1e-5, f"max |Δd̂| = {err:e} · std"


@pytest.mark.parametrize("k, c, shape", [(7, 5, (2, 3, 4)), (300, 131, (3, 37))])
def test_teacher_against_numpy(tmp_path, k, c, shape):
    b = make_bank(tmp_path / "bank.safetensors", k, c, seed=k)
    t = travpro.Teacher(tmp_path / "bank.safetensors")
    assert (t.k, t.c) == (k, c)
    tokens = np.random.default_rng(1).normal(size=(*shape, c)).astype(np.float32)
    want_d, want_a = teacher_numpy(tokens, b)
    d = t.run(tokens)
    assert d.dtype == np.float32 and d.shape == shape
    assert_dhat(d, want_d)
    d2, a = t.run(tokens, alpha=True)
    assert a.dtype == np.float32 and a.shape == (*shape, k)
    assert np.abs(a - want_a).max() < 1e-5
    assert d2.tobytes() == d.tobytes()
    # a non-contiguous view reads the same tokens
    wide = np.zeros((*shape, 2 * c), np.float32)
    wide[..., ::2] = tokens
    assert t.run(wide[..., ::2]).tobytes() == d.tobytes()
    assert t.run(np.asfortranarray(tokens)).tobytes() == d.tobytes()


def test_teacher_errors(tmp_path):
    make_bank(tmp_path / "bank.safetensors", 4, 6, seed=0)
    t = travpro.Teacher(tmp_path / "bank.safetensors")
    with pytest.raises(ValueError, match="float32"):
        t.run(np.zeros((3, 6), np.float64))
    with pytest.raises(ValueError, match=r"\[\.\.\., 6\]"):
        t.run(np.zeros((3, 5), np.float32))
    with pytest.raises(ValueError, match=r"\[\.\.\., 6\]"):
        t.run(np.array(1.0, np.float32))
    with pytest.raises(travpro.TravproError, match="missing.safetensors"):
        travpro.Teacher(tmp_path / "missing.safetensors")
    write_safetensors(tmp_path / "partial.safetensors", {"bank": np.ones((2, 3), np.float32)})
    with pytest.raises(travpro.TravproError, match="missing"):
        travpro.Teacher(tmp_path / "partial.safetensors")


def auroc_numpy(s, y):
    """Mann–Whitney U / (P·N), ties counted half."""
    s, y = s.ravel().astype(np.float64), y.ravel()
    pos, neg = np.sort(s[y]), np.sort(s[~y])
    below = np.searchsorted(neg, pos, side="left")
    equal = np.searchsorted(neg, pos, side="right") - below
    return (below + 0.5 * equal).sum() / (len(pos) * len(neg))


def test_auroc_against_numpy():
    rng = np.random.default_rng(2)
    for shape in [(50,), (13, 17), (3, 20, 30)]:
        y = rng.random(shape) < 0.3
        s = (rng.normal(size=shape) + y).astype(np.float32)
        assert travpro.metrics.auroc(s, y) == pytest.approx(auroc_numpy(s, y), abs=1e-12)
        q = np.round(s * 2).astype(np.float32)  # many ties
        assert travpro.metrics.auroc(q, y) == pytest.approx(auroc_numpy(q, y), abs=1e-12)
        assert travpro.metrics.auroc(q.T, y.T) == pytest.approx(auroc_numpy(q, y), abs=1e-12)
    assert travpro.metrics.auroc(np.array([1, 2], np.float32), np.array([False, True])) == 1.0
    assert travpro.metrics.auroc(np.array([1, 1], np.float32), np.array([False, True])) == 0.5


def test_auroc_errors():
    s = np.zeros(4, np.float32)
    with pytest.raises(ValueError, match="both classes"):
        travpro.metrics.auroc(s, np.zeros(4, bool))
    with pytest.raises(ValueError, match="float32"):
        travpro.metrics.auroc(s.astype(np.float64), np.zeros(4, bool))
    with pytest.raises(ValueError, match="bool"):
        travpro.metrics.auroc(s, np.zeros(4, np.int64))
    with pytest.raises(ValueError, match="shape"):
        travpro.metrics.auroc(s, np.zeros(5, bool))
    with pytest.raises(ValueError, match="not a number"):
        travpro.metrics.auroc(np.array([np.nan, 1], np.float32), np.array([False, True]))


def coverage_numpy(mask, gh, gw):
    """Adaptive average pooling (PyTorch's windows: floor(i·n/out) to ceil((i+1)·n/out))."""
    h, w = mask.shape
    c = np.zeros((gh, gw))
    for i in range(gh):
        r0, r1 = (i * h) // gh, -((-(i + 1) * h) // gh)
        for j in range(gw):
            c0, c1 = (j * w) // gw, -((-(j + 1) * w) // gw)
            c[i, j] = mask[r0:r1, c0:c1].mean()
    return c


def test_coverage_region_score_pairwise_against_numpy():
    rng = np.random.default_rng(4)
    gh, gw = 7, 13
    pos, neg, want_pos, want_neg = [], [], [], []
    for _ in range(40):
        d = rng.normal(size=(gh, gw)).astype(np.float32)
        h, w = rng.integers(gh, 90), rng.integers(gw, 120)
        m1, m2 = rng.random((h, w)) < 0.2, rng.random((h, w)) < 0.2
        c1 = coverage_numpy(m1, gh, gw)
        np.testing.assert_allclose(travpro.metrics.coverage(m1, (gh, gw)), c1, rtol=0, atol=1e-15)
        for m, got, want in ((m1, pos, want_pos), (m2, neg, want_neg)):
            c = coverage_numpy(m, gh, gw)
            want.append((c * d).sum() / c.sum())
            got.append(travpro.metrics.region_score(d, m))
    np.testing.assert_allclose(pos, want_pos, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(neg, want_neg, rtol=1e-12, atol=1e-14)
    pos, neg = np.array(pos), np.array(neg)
    neg[:5] = pos[:5]  # ties are wrong
    acc = travpro.metrics.pairwise_accuracy(pos, neg)
    assert acc == np.mean(pos > neg)
    assert travpro.metrics.pairwise_accuracy(pos.astype(np.float32), neg.astype(np.float32)) == np.mean(
        pos.astype(np.float32) > neg.astype(np.float32)
    )
    assert travpro.metrics.region_score(np.ones((gh, gw), np.float32), np.zeros((30, 40), bool)) is None


def test_metric_errors():
    with pytest.raises(ValueError, match="shape"):
        travpro.metrics.pairwise_accuracy(np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError, match="float"):
        travpro.metrics.pairwise_accuracy(np.zeros(3, np.int32), np.zeros(3, np.int32))
    with pytest.raises(ValueError, match="no pairs"):
        travpro.metrics.pairwise_accuracy(np.zeros(0), np.zeros(0))
    with pytest.raises(ValueError, match="NaN"):
        travpro.metrics.pairwise_accuracy(np.array([np.nan]), np.array([0.0]))
    with pytest.raises(ValueError, match="bool"):
        travpro.metrics.coverage(np.zeros((4, 4), np.uint8), (2, 2))
    with pytest.raises(ValueError, match="grid"):
        travpro.metrics.coverage(np.zeros((4, 4), bool), (5, 2))
    with pytest.raises(ValueError, match="float32"):
        travpro.metrics.region_score(np.zeros((2, 2)), np.zeros((4, 4), bool))
    with pytest.raises(TypeError, match="numpy.ndarray"):
        travpro.metrics.auroc([1.0], [True])


def test_docstrings_and_stubs():
    import pathlib

    for obj in (travpro.Engine, travpro.Engine.infer, travpro.Engine.push, travpro.Teacher.run, travpro.metrics.auroc):
        assert obj.__doc__ and len(obj.__doc__) > 40, obj
    pkg = pathlib.Path(travpro.__file__).parent
    assert (pkg / "_travpro.pyi").is_file() and (pkg / "py.typed").is_file()
