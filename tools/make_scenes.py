#!/usr/bin/env python3
"""Writes the three procedural sample scenes of examples/images/ and their label maps.

They are held-out scenes of the mini pipeline's generator (train/travpro_train/mini/dataset.py, seed 0,
128 × 224): the held-out domain (dusk light, its own palettes and sky) that the demo model
(weights/demo.safetensors, the student of examples/mini/run.sh) is evaluated on and never trained on, so its
maps on them are learned, unlike on the photos beside them. Scene NNNN here is the file
OUT/heldout/scenes/NNNN.png that `python -m travpro_train.mini.dataset OUT --seed 0` writes (run.sh's held-out
split is scenes 0 to 59), drawn by the generator's own `split_scene`:

    python tools/make_scenes.py [OUT]     # default examples/images/

    OUT/mini-heldout-NNNN.png             the scene (RGB), what the generator writes
    OUT/labels/mini-heldout-NNNN.png      its label map (8-bit class ids, the generator's labels/NNNN.png),
                                          with a `Software: travpro …` PNG text chunk, so that
                                          `travpro score examples/images` skips it like its own outputs
    OUT/labels/classes.json               class id → name (and material, condition, utility), the
                                          generator's classes.json

The indices were chosen by eye among scenes 0 to 59 for showing several classes (three materials, a
puddle, an obstacle) and demo maps that read well (sky red, the ground ordered as the classes' utilities);
they are not typical of the held-out figures (docs/src/workflows/mini.md has those). The same files come
back bit for bit with the CI venv's numpy and Pillow (.ci/requirements.txt); tools/tests/test_scenes.py
checks that.

Requires: numpy pillow
"""

import argparse
import json
import os
import sys

import numpy as np
from PIL import Image, PngImagePlugin

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "train"))
from travpro_train.mini import dataset as ds  # noqa: E402

SEED = 0
SPLIT = "heldout"
SIZE = (128, 224)  # h × w: the demo model's input
INDICES = (4, 16, 35)
# travpro's walks skip PNGs whose Software chunk starts with "travpro" (src/pipeline/inputs.rs, OVERLAY_MARK)
LABEL_MARK = ("Software", "travpro tools/make_scenes.py: label map of travpro_train.mini.dataset (class ids)")


def name(i: int) -> str:
    return f"mini-{SPLIT}-{i:04d}"


def label_png(lab: np.ndarray, path: str) -> None:
    info = PngImagePlugin.PngInfo()
    info.add_text(*LABEL_MARK)
    info.add_text("travpro", "label map")
    Image.fromarray(lab, mode="L").save(path, pnginfo=info)


def write(out: str) -> list[str]:
    os.makedirs(os.path.join(out, "labels"), exist_ok=True)
    written = []
    for i in INDICES:
        rgb, lab = ds.split_scene(SPLIT, i, SIZE, SEED)
        img, labels = os.path.join(out, name(i) + ".png"), os.path.join(out, "labels", name(i) + ".png")
        Image.fromarray(rgb).save(img)
        label_png(lab, labels)
        written += [img, labels]
    classes = os.path.join(out, "labels", "classes.json")
    with open(classes, "w") as f:
        json.dump({str(k): v for k, v in ds.CLASSES.items()}, f, indent=1)
        f.write("\n")
    return written + [classes]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", nargs="?", default=os.path.join(ROOT, "examples", "images"))
    a = ap.parse_args(argv)
    for p in write(a.out):
        print(os.path.relpath(p))
    return 0


if __name__ == "__main__":
    sys.exit(main())
