"""export → `travpro convert` → `travpro score` equals the trained student's PyTorch forward (π, d, φ) to
1e-4 of the reference's std, on images already at the model size. Needs the travpro binary (TRAVPRO_BIN,
default ../target/release/travpro from train/) and a wgpu adapter (lavapipe in CI)."""

import filecmp
import json
import os
import subprocess

import numpy as np
import pytest
import torch
from safetensors import safe_open

from conftest import GRID, SIZE
from travpro_train.cli import main
from travpro_train.export import load_run
from travpro_train.images import pixels

TRAIN = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.environ.get("TRAVPRO_BIN", os.path.join(TRAIN, "..", "target", "release", "travpro"))


def travpro(*args):
    assert os.path.isfile(BIN), f"no travpro binary at {BIN} (cargo build --release, or set TRAVPRO_BIN)"
    r = subprocess.run([BIN, *args], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"travpro {' '.join(args)}: exit {r.returncode}\n{r.stdout}\n{r.stderr}"
    return r


@pytest.fixture(scope="module")
def trained(dataset, backbone, tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    # a large LoRA lr so that B moves far from its zero init and the merge is really tested
    assert (
        main(
            [
                "student",
                "--data",
                dataset,
                "-o",
                str(run),
                "--backbone",
                backbone,
                "--grid",
                "3x4",
                "--size",
                "64x96",
                "--steps",
                "8",
                "--cdim",
                "16",
                "--lora-rank",
                "4",
                "--lora-alpha",
                "8",
                "--lr-lora",
                "5e-2",
                "--lr-heads",
                "1e-2",
                "-q",
            ]
        )
        == 0
    )
    out = tmp_path_factory.mktemp("export")
    assert main(["export", str(run), "-o", str(out), "--force"]) == 0
    return run, out


def test_export_layout(trained, backbone):
    run, out = trained
    # the backbone is an untouched copy of --backbone
    for f in os.listdir(backbone):
        assert filecmp.cmp(os.path.join(backbone, f), out / "backbone" / f, shallow=False), f
    cfg = json.loads((out / "lora" / "adapter_config.json").read_text())
    assert cfg["peft_type"] == "LORA" and cfg["r"] == 4 and cfg["lora_alpha"] == 8
    assert sorted(cfg["target_modules"]) == ["k_proj", "o_proj", "q_proj", "v_proj"]
    with safe_open(out / "lora" / "adapter_model.safetensors", "pt") as f:
        keys = list(f.keys())
        assert len(keys) == 2 * 4 * 2 and all(".lora_A.weight" in k or ".lora_B.weight" in k for k in keys)
        assert not any("base_layer" in k for k in keys)
        b = max(f.get_tensor(k).abs().max().item() for k in keys if "lora_B" in k)
        assert b > 1e-2  # B trained away from zero
    with safe_open(out / "heads.safetensors", "pt") as f:
        assert f.metadata() == {"grid_h": "3", "grid_w": "4", "image_h": "64", "image_w": "96"}
        shapes = {k: list(f.get_slice(k).get_shape()) for k in f.keys()}
    assert shapes == {
        "proj.weight": [16, 48],
        "proj.bias": [16],
        "nonground.weight": [1, 16],
        "nonground.bias": [1],
        "preference.weight": [1, 16],
        "preference.bias": [1],
    }
    info = json.loads((out / "export.json").read_text())
    assert info["step"] == 8 and info["grid"] == [3, 4] and info["backbone"] == os.path.abspath(backbone)
    # an existing non-empty DIR is not overwritten without --force
    assert main(["export", str(run), "-o", str(out)]) == 2


def test_travpro_score_of_the_converted_student_equals_pytorch(trained, dataset, tmp_path):
    run, out = trained
    model_file = tmp_path / "student.safetensors"
    travpro(
        "convert",
        "--backbone",
        str(out / "backbone"),
        "--lora",
        str(out / "lora"),
        "--heads",
        str(out / "heads.safetensors"),
        "-o",
        str(model_file),
    )
    root = os.path.dirname(dataset)
    imgs = [os.path.join(root, "img", f) for f in ("s0.png", "s3.png", "c1.png")]  # already 64 × 96
    travpro(
        "score",
        "--model",
        str(model_file),
        "-o",
        str(tmp_path / "maps"),
        "--save",
        "preference,nonground,features",
        "-q",
        *imgs,
    )
    model, cfg, _ = load_run(str(run))
    model = model.double()
    x = torch.stack([pixels(p, SIZE) for p in imgs]).double()
    with torch.no_grad():
        logits, d, phi = model(x)
        with model.net.disable_adapter():
            _, d0, _ = model(x)
    ref = {"nonground": torch.sigmoid(logits).numpy(), "preference": d.numpy(), "features": phi.numpy()}
    # the LoRA delta moves d by far more than the tolerance: a merge bug cannot hide
    assert np.abs(d.numpy() - d0.numpy()).max() > 100 * 1e-4 * ref["preference"].std()
    for i, p in enumerate(imgs):
        stem = os.path.splitext(os.path.basename(p))[0]
        for kind, want in ref.items():
            got = np.load(tmp_path / "maps" / f"{stem}.{kind}.npy")
            assert got.shape == want[i].shape == (GRID + ((16,) if kind == "features" else ()))
            tol = 1e-4 * want.std()
            err = np.abs(got - want[i]).max()
            print(f"{stem} {kind}: max err {err:.3g}, std {want.std():.3g}")
            assert err <= tol, f"{stem} {kind}: max |travpro − PyTorch| = {err:.3g} > {tol:.3g}"
