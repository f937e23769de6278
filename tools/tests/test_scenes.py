"""The procedural sample scenes of examples/images/ (tools/make_scenes.py) are reproducible: the script
writes them again, pixel for pixel and label id for label id, and they are the held-out scenes that the mini
generator's own command line writes (`python -m travpro_train.mini.dataset OUT --seed 0`), their label maps
marked so that `travpro score examples/images` skips them (tests/cli.rs checks the skip)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parents[2]
IMAGES = ROOT / "examples" / "images"
sys.path.insert(0, str(ROOT / "tools"))
import make_scenes as ms  # noqa: E402

ds = ms.ds  # travpro_train.mini.dataset, imported by make_scenes from train/


def pixels(path):
    with Image.open(path) as im:
        return im.mode, np.asarray(im)


def test_the_script_writes_the_committed_scenes_again(tmp_path):
    r = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "make_scenes.py"), str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    names = [ms.name(i) for i in ms.INDICES]
    assert sorted(p.name for p in IMAGES.glob("mini-*.png")) == sorted(n + ".png" for n in names)
    assert sorted(p.name for p in (IMAGES / "labels").iterdir()) == sorted(
        [n + ".png" for n in names] + ["classes.json"]
    )
    for n in names:
        for rel in (n + ".png", f"labels/{n}.png"):
            got_mode, got = pixels(tmp_path / rel)
            want_mode, want = pixels(IMAGES / rel)
            assert got_mode == want_mode, rel
            assert got.shape == want.shape, rel
            assert np.array_equal(got, want), f"{rel}: {np.count_nonzero(got != want)} values differ"
        assert want_mode == "L" and want.shape == ms.SIZE and want.dtype == np.uint8
        with Image.open(IMAGES / "labels" / (n + ".png")) as im:
            assert im.info["Software"].startswith("travpro")  # what travpro's walks skip
        assert pixels(IMAGES / (n + ".png"))[0] == "RGB"
    got = json.loads((tmp_path / "labels" / "classes.json").read_text())
    assert got == json.loads((IMAGES / "labels" / "classes.json").read_text())
    assert got == {str(k): v for k, v in ds.CLASSES.items()}


def test_they_are_the_generators_heldout_scenes(tmp_path):
    n = max(ms.INDICES) + 1
    r = subprocess.run(
        [sys.executable, "-m", "travpro_train.mini.dataset", str(tmp_path), "--seed", str(ms.SEED)]
        + ["--size", "x".join(map(str, ms.SIZE)), "--scenes", "0", "--closeups", "0"]
        + ["--heldout-scenes", str(n), "--heldout-closeups", "0"],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PYTHONPATH": str(ROOT / "train")},
    )
    assert r.returncode == 0, r.stderr
    held = tmp_path / ms.SPLIT
    for i in ms.INDICES:
        assert np.array_equal(pixels(held / f"scenes/{i:04d}.png")[1], pixels(IMAGES / f"{ms.name(i)}.png")[1])
        assert np.array_equal(pixels(held / f"labels/{i:04d}.png")[1], pixels(IMAGES / f"labels/{ms.name(i)}.png")[1])


def test_each_scene_shows_several_classes():
    """What they were chosen for: sky, an obstacle, a puddle and at least three ground classes each, and
    between them all four materials and all three conditions."""
    materials, conditions = set(), set()
    for i in ms.INDICES:
        ids = set(np.unique(pixels(IMAGES / f"labels/{ms.name(i)}.png")[1]).tolist())
        assert ids <= set(ds.CLASSES)
        ground = [ds.CLASSES[c] for c in ids if ds.CLASSES[c]["ground"]]
        assert {ds.SKY, ds.OBSTACLE} <= ids and len(ground) >= 3, ms.name(i)
        assert any(g["condition"] == "puddle" for g in ground), ms.name(i)
        materials |= {g["material"] for g in ground}
        conditions |= {g["condition"] for g in ground}
    assert materials == set(ds.MATERIALS) and conditions == set(ds.CONDITIONS)
