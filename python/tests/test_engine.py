"""travpro.Engine against the CLI (`travpro score` .npy files, bit for bit at f32), array layouts,
argument errors, streaming, sites and threads."""

import threading
import time

import numpy as np
import pytest

import travpro
from conftest import cli, read_npy, write_png, write_safetensors

# odd sizes: the GPU resizes them to the model's input; one at the input size is not resized
SIZES = [(61, 97), (128, 224), (130, 75)]  # (128, 224): the demo model's input


def frames(seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for h, w in SIZES]


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    """Frames written as PNGs and scored by the CLI (preference, nonground, features)."""
    d = tmp_path_factory.mktemp("cli")
    imgs = d / "in"
    imgs.mkdir()
    fs = frames()
    for i, f in enumerate(fs):
        write_png(imgs / f"f{i}.png", f)
    out = d / "out"
    # --batch 1: what Engine.infer computes (other batch sizes may tile the GEMMs differently)
    cli("score", imgs, "-o", out, "--save", "preference,nonground,features", "--batch", "1", "-q")
    ref = [
        tuple(read_npy(out / f"f{i}.{k}.npy") for k in ("nonground", "preference", "features")) for i in range(len(fs))
    ]
    return fs, ref, d


@pytest.fixture(scope="module")
def scored_batch(scored):
    """The same frames scored by the CLI in one batch of all of them, as infer_batch does."""
    fs, _, d = scored
    out = d / "out-batch"
    cli("score", d / "in", "-o", out, "--save", "preference,nonground", "--batch", str(len(fs)), "-q")
    return [tuple(read_npy(out / f"f{i}.{k}.npy") for k in ("nonground", "preference")) for i in range(len(fs))]


def test_infer_equals_cli_bit_for_bit(engine, scored):
    fs, ref, _ = scored
    for f, (pi_ref, d_ref, _) in zip(fs, ref):
        pi, d = engine.infer(f)
        assert pi.dtype == np.float32 and d.dtype == np.float32
        assert pi.shape == engine.grid == d.shape
        np.testing.assert_array_equal(pi, pi_ref)
        np.testing.assert_array_equal(d, d_ref)
        # bit for bit, not only equal as numbers
        assert pi.tobytes() == pi_ref.tobytes() and d.tobytes() == d_ref.tobytes()


def test_infer_batch_and_features_equal_cli(engine, scored, scored_batch):
    fs, ref, _ = scored
    out = engine.infer_batch(fs)
    assert len(out) == len(fs)
    for (pi, d), (pi_ref, d_ref) in zip(out, scored_batch):
        assert pi.tobytes() == pi_ref.tobytes() and d.tobytes() == d_ref.tobytes()
    for f, (_, _, phi_ref) in zip(fs, ref):
        phi = engine.features(f)
        assert phi.dtype == np.float32 and phi.shape == phi_ref.shape
        assert phi.shape[:2] == engine.grid
        assert phi.tobytes() == phi_ref.tobytes()
    # one [N, H, W, C] array
    same = np.stack([fs[1], fs[1][::-1]])
    a, b = engine.infer_batch(same)
    a2, b2 = engine.infer_batch([fs[1], np.ascontiguousarray(fs[1][::-1])])
    assert a[1].tobytes() == a2[1].tobytes() and b[1].tobytes() == b2[1].tobytes()
    assert a[1].tobytes() != b[1].tobytes()


def test_site_equals_cli_and_numpy(engine, scored, tmp_path):
    fs, ref, d = scored
    c = ref[0][2].shape[-1]
    rng = np.random.default_rng(3)
    w, b = rng.normal(size=(1, c)).astype(np.float32), np.array([0.25], np.float32)
    site = tmp_path / "site.safetensors"
    write_safetensors(site, {"residual.weight": w, "residual.bias": b})
    out = tmp_path / "out"
    cli("score", d / "in", "-o", out, "--save", "preference", "--adapter", site, "--batch", "1", "-q")
    e = travpro.Engine(site=site)
    for i, f in enumerate(fs):
        _, dp = e.infer(f)
        assert dp.tobytes() == read_npy(out / f"f{i}.preference.npy").tobytes()
        # d′ = d + wᵀφ + b, in float64
        want = ref[i][1].astype(np.float64) + ref[i][2].astype(np.float64) @ w[0].astype(np.float64) + 0.25
        np.testing.assert_allclose(dp, want, rtol=1e-5, atol=1e-5)
    # no site: d again, bit for bit; back to the (cached) site
    e.set_site(None)
    assert e.infer(fs[0])[1].tobytes() == ref[0][1].tobytes()
    e.set_site(str(site))
    assert e.infer(fs[0])[1].tobytes() == read_npy(out / "f0.preference.npy").tobytes()


def test_any_strides_and_orders(engine):
    rng = np.random.default_rng(5)
    base = rng.integers(0, 256, (2 * 61, 2 * 97 + 5, 3), dtype=np.uint8)
    f = np.ascontiguousarray(base[::2, : 2 * 97 : 2])
    want = engine.infer(f)

    def same(arr, order="rgb"):
        pi, d = engine.infer(arr, order=order)
        assert pi.tobytes() == want[0].tobytes() and d.tobytes() == want[1].tobytes()

    same(base[::2, : 2 * 97 : 2])  # column step: copied
    padded = np.zeros((61, 97 + 7, 3), np.uint8)
    padded[:, :97] = f
    same(padded[:, :97])  # padded rows: read in place with the row stride
    rows = np.zeros((122, 97, 3), np.uint8)
    rows[::2] = f
    same(rows[::2])  # row step: in place
    same(np.asfortranarray(f))
    same(f[::-1][::-1])  # negative strides
    same(f[..., ::-1], order="bgr")  # a BGR view with reversed channels
    same(np.ascontiguousarray(f[..., ::-1]), order="bgr")
    rgba = np.concatenate([f, rng.integers(0, 256, (61, 97, 1), dtype=np.uint8)], axis=2)
    same(rgba, order="rgba")  # alpha ignored
    same(rgba[..., :3])  # a view of the RGBA buffer's colours
    same(f[None][0])


@pytest.mark.parametrize(
    "arr, order, what",
    [
        (np.zeros((8, 8, 3), np.float32), "rgb", "uint8"),
        (np.zeros((8, 8, 3), np.uint16), "rgb", "uint8"),
        (np.zeros((8, 8, 3), np.int8), "rgb", "uint8"),
        (np.zeros((8, 8), np.uint8), "rgb", "shape"),
        (np.zeros((2, 8, 8, 3), np.uint8), "rgb", "shape"),
        (np.zeros((8, 8, 4), np.uint8), "rgb", "shape"),
        (np.zeros((8, 8, 3), np.uint8), "rgba", "shape"),
        (np.zeros((0, 8, 3), np.uint8), "rgb", "pixels"),
        (np.zeros((8, 0, 3), np.uint8), "rgb", "pixels"),
        (np.zeros((8, 8, 3), np.uint8), "yuv", "order"),
    ],
)
def test_wrong_frames_raise_value_error(engine, arr, order, what):
    with pytest.raises(ValueError, match=what):
        engine.infer(arr, order=order)
    with pytest.raises(ValueError, match=what):
        engine.push(arr, order=order)
    assert engine.in_flight == 0


def test_wrong_inputs_elsewhere(engine):
    with pytest.raises(TypeError, match="numpy.ndarray"):
        engine.infer([[[0, 0, 0]]])
    with pytest.raises(ValueError, match=r"frames\[1\] must be uint8"):
        engine.infer_batch([np.zeros((8, 8, 3), np.uint8), np.zeros((8, 8, 3), np.float64)])
    with pytest.raises(ValueError, match="N, H, W, C"):
        engine.infer_batch(np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="precision"):
        travpro.Engine(precision="f8")


def test_engine_errors_carry_the_engines_message(engine, tmp_path):
    missing = tmp_path / "no-model.safetensors"
    with pytest.raises(travpro.TravproError, match="no-model.safetensors") as e:
        travpro.Engine(model=missing)
    assert isinstance(e.value, RuntimeError)
    with pytest.raises(travpro.TravproError, match="no-site.safetensors"):
        engine.set_site(tmp_path / "no-site.safetensors")
    bad = tmp_path / "site.safetensors"
    write_safetensors(bad, {"residual.weight": np.zeros((1, 3), np.float32), "residual.bias": np.zeros(1, np.float32)})
    with pytest.raises(travpro.TravproError, match=r"expected \[1, \d+\]"):
        engine.set_site(bad)
    # the engine still works, with no site
    engine.set_site(None)
    engine.infer(np.zeros((8, 8, 3), np.uint8))


def test_push_flush_stream(engine):
    fs = frames(9)
    want = [engine.infer(f) for f in fs]
    assert engine.flush() is None
    got = [engine.push(f) for f in fs]
    assert got[0] is None and engine.in_flight == 1
    got = got[1:] + [engine.flush()]
    assert engine.flush() is None and engine.in_flight == 0
    for (pi, d), (wp, wd) in zip(got, want):
        assert pi.tobytes() == wp.tobytes() and d.tobytes() == wd.tobytes()
    # the array may be reused as soon as push returns
    buf = fs[0].copy()
    assert engine.push(buf) is None
    buf[:] = 0
    pi, d = engine.flush()
    assert d.tobytes() == want[0][1].tobytes()


def test_two_threads_two_engines():
    fs = frames(11) * 2
    engines = [travpro.Engine(), travpro.Engine()]
    want = [engines[0].infer(f)[1] for f in fs]
    results, errors = {}, []

    def work(i):
        try:
            results[i] = [engines[i].infer(f)[1] for f in (fs if i == 0 else fs[::-1])]
        except Exception as e:  # reported below
            errors.append(e)

    ts = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert not errors
    for g, w in zip(results[0], want):
        assert g.tobytes() == w.tobytes()
    for g, w in zip(results[1], want[::-1]):
        assert g.tobytes() == w.tobytes()


def test_gil_released_during_gpu_work(engine):
    """While one thread waits for the GPU, another keeps running Python: no pause as long as the
    call (a held GIL would stop this thread for the whole call)."""
    fs = frames(13) * 4
    engine.infer_batch(fs)  # warm: pipelines built
    stamps, done, spans = [], threading.Event(), []

    def work():
        t0 = time.perf_counter()
        engine.infer_batch(fs)
        spans.append(time.perf_counter() - t0)
        done.set()

    t = threading.Thread(target=work)
    t.start()
    while not done.is_set():
        stamps.append(time.perf_counter())
    t.join()
    gaps = np.diff(stamps)
    assert spans[0] > 0.2, f"the call took {spans[0]:.3f} s: too short to tell"
    assert gaps.max() < 0.5 * spans[0], f"main thread paused {gaps.max():.3f} s of a {spans[0]:.3f} s call"


def test_gpu_argument(engine):
    # adapter 0 of `travpro info` (the only one under lavapipe): the same maps as the default
    f = frames(15)[0]
    want = engine.infer(f)
    got = travpro.Engine(gpu=0).infer(f)
    assert got[0].tobytes() == want[0].tobytes() and got[1].tobytes() == want[1].tobytes()
    with pytest.raises(travpro.TravproError, match="99"):
        travpro.Engine(gpu=99)
    with pytest.raises(OverflowError):
        travpro.Engine(gpu=-1)
