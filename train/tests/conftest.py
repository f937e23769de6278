"""Shared test data: a tiny random DINOv3 backbone and a small manifest (no download)."""

import json
import os

import numpy as np
import pytest
import torch
from PIL import Image

from travpro_train.random_init import randomize

SIZE = (64, 96)  # the model's input (H, W): a 4 × 6 patch grid
GRID = (3, 4)  # divides neither 4 nor 6


def make_backbone(path, seed=3):
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    cfg = DINOv3ViTConfig(
        hidden_size=48,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=96,
        patch_size=16,
        num_register_tokens=4,
        image_size=list(SIZE),
        rope_theta=100.0,
    )
    model = DINOv3ViTModel(cfg).eval()
    randomize(model, torch.Generator().manual_seed(seed))
    model.save_pretrained(path, safe_serialization=True)
    return path


def scene(rng, h, w, sky_rows):
    """A picture with a smooth 'sky' band on top and a noisy textured ground below (uint8 [h, w, 3])."""
    img = np.empty((h, w, 3), np.uint8)
    img[:sky_rows] = (rng.integers(90, 140), rng.integers(150, 200), 230)
    base = rng.integers(40, 200, size=3)
    img[sky_rows:] = np.clip(base + rng.normal(0, 25, size=(h - sky_rows, w, 3)), 0, 255).astype(np.uint8)
    return img


def make_dataset(root, n_scenes=6, n_close=4, seed=0, size=SIZE, grid=GRID):
    """Scenes (mask = a sky band), close-ups, teacher maps, whole-image pairs; returns the manifest path."""
    rng = np.random.default_rng(seed)
    os.makedirs(os.path.join(root, "img"), exist_ok=True)
    os.makedirs(os.path.join(root, "maps"), exist_ok=True)
    lines = []
    h, w = size
    for i in range(n_scenes):
        sky = int(rng.integers(10, 40))
        Image.fromarray(scene(rng, h, w, sky)).save(os.path.join(root, "img", f"s{i}.png"))
        m = np.zeros((h, w), np.uint8)
        m[:sky] = 255
        Image.fromarray(m).save(os.path.join(root, "img", f"s{i}.mask.png"))
        np.save(os.path.join(root, "maps", f"s{i}.teacher.npy"), rng.normal(size=grid).astype(np.float32))
        lines.append({"image": f"img/s{i}.png", "nonground": f"img/s{i}.mask.png", "teacher": f"maps/s{i}.teacher.npy"})
    for i in range(n_close):
        Image.fromarray(scene(rng, h, w, 0)).save(os.path.join(root, "img", f"c{i}.png"))
        np.save(os.path.join(root, "maps", f"c{i}.teacher.npy"), rng.normal(size=grid).astype(np.float32))
        lines.append({"image": f"img/c{i}.png", "closeup": True, "teacher": f"maps/c{i}.teacher.npy"})
    for i in range(n_close - 1):
        lines.append({"pos": {"image": f"img/c{i}.png"}, "neg": {"image": f"img/c{i + 1}.png"}, "relation": "c>c"})
    path = os.path.join(root, "manifest.jsonl")
    with open(path, "w") as f:
        for ln in lines:
            f.write(json.dumps(ln) + "\n")
    return path


@pytest.fixture(scope="session")
def backbone(tmp_path_factory):
    return make_backbone(str(tmp_path_factory.mktemp("backbone")))


@pytest.fixture(scope="session")
def dataset(tmp_path_factory):
    return make_dataset(str(tmp_path_factory.mktemp("data")))
