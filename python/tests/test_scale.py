"""python/examples/score_folder.py writes what `travpro score` writes, file for file and byte for
byte: through concurrent.futures with K/N shards (the split of `score --shard K/N`), and through
Ray Data (map_batches, one Engine per actor, num_gpus=0 on a CPU-only ray.init) where Ray is
installed."""

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import travpro
from conftest import ROOT, travpro_bin, write_png

sys.path.insert(0, str(ROOT / "python" / "examples"))
import score_folder  # noqa: E402


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("folder")
    rng = np.random.default_rng(21)
    for i, (h, w) in enumerate([(61, 97), (224, 224), (130, 75), (40, 300), (99, 99)]):
        sub = d / "in" / ("a" if i % 2 else "b/c")
        sub.mkdir(parents=True, exist_ok=True)
        write_png(sub / f"img{i}.png", rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
    (d / "in" / "broken.png").write_bytes(b"not an image")
    return d


def run_cli(*args):
    r = subprocess.run([str(travpro_bin()), *map(str, args)], capture_output=True, text=True)
    assert r.returncode == 1, r.stderr  # 1: some input failed (broken.png), the rest scored
    assert "broken.png" in r.stderr
    return r


def tree(d):
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(Path(d).rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def reference(folder):
    out = folder / "cli"
    run_cli("score", folder / "in", "-o", out, "--batch", "1", "-q")
    t = tree(out)
    assert len(t) == 5 * 3  # preference, nonground, png per good image
    return t


def check_rows(rows):
    bad = [r for r in rows if not r["ok"]]
    assert len(rows) == 6 and len(bad) == 1
    assert str(bad[0]["input"]).endswith("broken.png") and "broken.png" in bad[0]["error"]


def test_jobs_and_shards_match_the_cli(folder):
    jobs = travpro.jobs([folder / "in"], folder / "o")
    assert len(jobs) == 6
    assert all(str(s).startswith(str(folder / "o")) for _, s in jobs)
    union = []
    for k in range(3):
        out = folder / f"shard{k}"
        r = subprocess.run(
            [str(travpro_bin()), "score", str(folder / "in"), "-o", str(out), "--shard", f"{k}/3", "-q"],
            capture_output=True,
            text=True,
        )
        want = {p.relative_to(out).as_posix()[: -len(".preference.npy")] for p in out.rglob("*.preference.npy")}
        mine = travpro.jobs([folder / "in"], out, shard=(k, 3))
        got = {Path(s).relative_to(out).as_posix() for _, s in mine if not str(s).endswith("broken")}
        assert got == want, (k, r.stderr)
        union += [str(Path(s).relative_to(out)) for _, s in mine]
    assert sorted(union) == sorted(str(Path(s).relative_to(folder / "o")) for _, s in jobs)
    with pytest.raises(ValueError, match="shard"):
        travpro.jobs([folder / "in"], folder / "o", shard=(3, 3))
    with pytest.raises(travpro.TravproError, match="no such file"):
        travpro.jobs([folder / "missing"], folder / "o")


def test_futures_shards_write_what_score_writes(folder, reference):
    out = folder / "futures"
    rows = score_folder.score_futures([folder / "in"], out, workers=2, batch_size=1)
    check_rows(rows)
    assert tree(out) == reference


def test_read_image_and_write_outputs(folder, reference, engine):
    img = travpro.read_image(folder / "in" / "a" / "img1.png")
    assert img.dtype == np.uint8 and img.shape == (224, 224, 3)
    pi, d = engine.infer(img)
    stem = folder / "single" / "a" / "img1"
    travpro.write_outputs(stem, img, pi, d)
    for kind in (".preference.npy", ".nonground.npy", ".png"):
        assert Path(str(stem) + kind).read_bytes() == reference["a/img1" + kind]
    with pytest.raises(ValueError, match="features"):
        travpro.write_outputs(stem, img, pi, d, save="features")
    with pytest.raises(ValueError, match="save"):
        travpro.write_outputs(stem, img, pi, d, save="nothing")
    with pytest.raises(ValueError, match="shape"):
        travpro.write_outputs(stem, img, pi, d[:1])
    with pytest.raises(travpro.TravproError, match="broken.png"):
        travpro.read_image(folder / "in" / "broken.png")


@pytest.mark.skipif(
    importlib.util.find_spec("ray") is None and not os.environ.get("TRAVPRO_REQUIRE_RAY"),
    reason="Ray is not installed here (.ci/python.sh installs it and sets TRAVPRO_REQUIRE_RAY=1)",
)
def test_ray_data_writes_what_score_writes(folder, reference, monkeypatch):
    import ray  # with TRAVPRO_REQUIRE_RAY set, a missing Ray fails here

    # the actors import score_folder (and travpro) in their own processes
    path = [str(ROOT / "python" / "examples"), *filter(None, [os.environ.get("PYTHONPATH")])]
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(path))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        out = folder / "ray"
        rows = score_folder.score_ray([folder / "in"], out, actors=2, num_gpus=0, batch_size=1)
        check_rows(rows)
        assert tree(out) == reference
    finally:
        ray.shutdown()
