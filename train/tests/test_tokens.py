"""travpro-train tokens on a tiny random Qwen3-VL (no download): the tokens equal the model's own deepstack
merger / block outputs for layer ℓ, in grid order, at two sizes, from a full VLM save and a vision-only save."""

import json
import math
import os

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors import safe_open

from travpro_train.cli import main

VISION = dict(
    depth=3,
    hidden_size=32,
    intermediate_size=64,
    num_heads=2,
    patch_size=16,
    spatial_merge_size=2,
    temporal_patch_size=2,
    out_hidden_size=40,
    num_position_embeddings=16,
    deepstack_visual_indexes=[0, 1],
)
TEXT = dict(
    vocab_size=64,
    hidden_size=40,
    intermediate_size=64,
    num_hidden_layers=1,
    num_attention_heads=2,
    num_key_value_heads=1,
    head_dim=20,
    rope_parameters={"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [4, 3, 3]},
)
MEAN, STD = [0.4, 0.5, 0.6], [0.2, 0.25, 0.3]


def randomize(module, gen):
    with torch.no_grad():
        for name, p in module.named_parameters():
            if "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.2 * torch.randn(p.shape, generator=gen))
            elif name.endswith("bias"):
                p.copy_(0.1 * torch.randn(p.shape, generator=gen))
            elif p.dim() >= 2 and "pos_embed" not in name:
                p.copy_(torch.randn(p.shape, generator=gen) / math.sqrt(int(np.prod(p.shape[1:]))))
            else:
                p.copy_(0.5 * torch.randn(p.shape, generator=gen))


def save_vlm(path, local=False):
    """A full Qwen3-VL save (the tower under model.visual.) with random weights. local: attention output and
    position embedding zeroed, so each merged token depends only on its own 2 × 2 patches."""
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

    m = Qwen3VLForConditionalGeneration(Qwen3VLConfig(vision_config=VISION, text_config=TEXT))
    randomize(m.model.visual, torch.Generator().manual_seed(4))
    if local:
        with torch.no_grad():
            m.model.visual.pos_embed.weight.zero_()
            for b in m.model.visual.blocks:
                b.attn.proj.weight.zero_()
                b.attn.proj.bias.zero_()
    m.save_pretrained(path)
    with open(os.path.join(path, "preprocessor_config.json"), "w") as f:
        json.dump({"image_mean": MEAN, "image_std": STD, "patch_size": 16, "merge_size": 2}, f)
    return m.model.visual.eval()


@pytest.fixture(scope="module")
def vlm(tmp_path_factory):
    d = tmp_path_factory.mktemp("vlm")
    visual = save_vlm(str(d / "full"))
    visual.save_pretrained(str(d / "vision"))  # a vision-only save: no preprocessor config → Qwen's 0.5/0.5
    return d, visual


def reference(visual, img, mean, std):
    """The model's own outputs on the Qwen processor's pixel_values (PIL backend, no resize): per deepstack
    index the merger output, and per block its output hidden states (forward hooks)."""
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    proc = Qwen2VLImageProcessorPil(
        patch_size=16, temporal_patch_size=2, merge_size=2, image_mean=mean, image_std=std, do_resize=False
    )
    inp = proc(images=[img], return_tensors="pt")
    blocks = {}
    hooks = [
        b.register_forward_hook(lambda mod, a, out, i=i: blocks.__setitem__(i, out))
        for i, b in enumerate(visual.blocks)
    ]
    with torch.no_grad():
        out = visual(hidden_states=inp["pixel_values"], grid_thw=inp["image_grid_thw"])
    for h in hooks:
        h.remove()
    _, gh, gw = inp["image_grid_thw"][0].tolist()
    return out.deepstack_features, blocks, (gh // 2, gw // 2)


def tokens_of(path):
    with safe_open(path, "pt") as f:
        assert list(f.keys()) == ["tokens"]
        return f.get_tensor("tokens")


def random_image(shape, seed):
    return Image.fromarray(np.random.default_rng(seed).integers(0, 256, size=(*shape, 3), dtype=np.uint8))


@pytest.mark.parametrize("save", ["full", "vision"])
@pytest.mark.parametrize("hw", [(64, 96), (96, 128)])
def test_tokens_equal_the_models_outputs(vlm, tmp_path, save, hw):
    d, visual = vlm
    mean, std = (MEAN, STD) if save == "full" else ([0.5] * 3, [0.5] * 3)
    img = random_image(hw, 1)
    os.makedirs(tmp_path / "in")
    img.save(tmp_path / "in" / "x.png")
    size = f"{hw[0]}x{hw[1]}"
    deep, blocks, (h, w) = reference(visual, img, mean, std)
    for layer, readout in [(1, "deepstack"), (2, "deepstack"), (2, "hidden"), (3, "hidden")]:
        out = tmp_path / f"out{layer}{readout}"
        assert (
            main(
                [
                    "tokens",
                    "--vlm",
                    str(d / save),
                    "--layer",
                    str(layer),
                    "--readout",
                    readout,
                    "--size",
                    size,
                    "-q",
                    "-o",
                    str(out),
                    str(tmp_path / "in"),
                ]
            )
            == 0
        )
        got = tokens_of(out / "x.safetensors")
        if readout == "deepstack":
            want = deep[VISION["deepstack_visual_indexes"].index(layer - 1)].reshape(h, w, 40)
        else:
            want = blocks[layer - 1].reshape(h, w, 4 * 32)  # each 2 × 2 group of block ℓ−1's output, concatenated
        assert got.shape == want.shape == (hw[0] // 32, hw[1] // 32, want.shape[-1])
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("hw", [(64, 128), (128, 64)])
def test_grid_order_with_an_image_whose_quadrants_differ(tmp_path, hw):
    """With attention outputs and position embeddings zeroed a merged token depends only on its own patches: a
    quadrant image must give each quadrant's cells the token of an image of that quadrant's colour alone."""
    visual = save_vlm(str(tmp_path / "vlm"), local=True)
    colours = [(250, 10, 10), (10, 250, 10), (10, 10, 250), (200, 200, 30)]
    H, W = hw
    a = np.zeros((H, W, 3), np.uint8)
    quads = [
        (slice(0, H // 2), slice(0, W // 2)),
        (slice(0, H // 2), slice(W // 2, W)),
        (slice(H // 2, H), slice(0, W // 2)),
        (slice(H // 2, H), slice(W // 2, W)),
    ]
    for q, c in zip(quads, colours, strict=True):
        a[q] = c
    os.makedirs(tmp_path / "in")
    Image.fromarray(a).save(tmp_path / "in" / "quad.png")
    for i, c in enumerate(colours):
        Image.fromarray(np.full((H, W, 3), c, np.uint8)).save(tmp_path / "in" / f"flat{i}.png")
    assert (
        main(
            [
                "tokens",
                "--vlm",
                str(tmp_path / "vlm"),
                "--layer",
                "2",
                "--size",
                f"{H}x{W}",
                "-q",
                "-o",
                str(tmp_path / "out"),
                str(tmp_path / "in"),
            ]
        )
        == 0
    )
    t = tokens_of(tmp_path / "out" / "quad.safetensors")
    h, w = H // 32, W // 32
    assert t.shape == (h, w, 40)
    flat = [tokens_of(tmp_path / "out" / f"flat{i}.safetensors")[0, 0] for i in range(4)]
    assert min(float((flat[i] - flat[j]).abs().max()) for i in range(4) for j in range(i)) > 1e-2
    cells = [
        (slice(0, h // 2), slice(0, w // 2)),
        (slice(0, h // 2), slice(w // 2, w)),
        (slice(h // 2, h), slice(0, w // 2)),
        (slice(h // 2, h), slice(w // 2, w)),
    ]
    for q, f in zip(cells, flat, strict=True):
        torch.testing.assert_close(t[q], f.expand_as(t[q]), rtol=1e-5, atol=1e-5)
    del visual


def test_resize_is_pil_bicubic_and_outputs_mirror_the_inputs(vlm, tmp_path):
    d, visual = vlm
    img = random_image((50, 70), 2)
    os.makedirs(tmp_path / "in" / "a")
    img.save(tmp_path / "in" / "a" / "y.jpg.png")
    img.save(tmp_path / "single.png")
    assert (
        main(
            [
                "tokens",
                "--vlm",
                str(d / "full"),
                "--layer",
                "2",
                "--size",
                "64x96",
                "--batch",
                "2",
                "-q",
                "-o",
                str(tmp_path / "out"),
                str(tmp_path / "in"),
                str(tmp_path / "single.png"),
            ]
        )
        == 0
    )
    deep, _, (h, w) = reference(visual, img.resize((96, 64), Image.BICUBIC), MEAN, STD)
    for p in ("a/y.jpg.safetensors", "single.safetensors"):
        torch.testing.assert_close(tokens_of(tmp_path / "out" / p), deep[1].reshape(h, w, 40), rtol=1e-5, atol=1e-5)
    # --skip-existing leaves finished outputs alone
    before = os.stat(tmp_path / "out" / "single.safetensors").st_mtime_ns
    assert (
        main(
            [
                "tokens",
                "--vlm",
                str(d / "full"),
                "--layer",
                "2",
                "--size",
                "64x96",
                "--skip-existing",
                "-q",
                "-o",
                str(tmp_path / "out"),
                str(tmp_path / "single.png"),
            ]
        )
        == 0
    )
    assert os.stat(tmp_path / "out" / "single.safetensors").st_mtime_ns == before


def test_bad_options_are_refused(vlm, tmp_path, capsys):
    d, _ = vlm
    random_image((64, 64), 3).save(tmp_path / "z.png")
    base = ["tokens", "--vlm", str(d / "full"), "-q", "-o", str(tmp_path / "out")]
    assert main([*base, "--layer", "3", "--size", "64x64", str(tmp_path / "z.png")]) == 2
    assert "deepstack_visual_indexes [0, 1]: layers 1, 2" in capsys.readouterr().err
    assert main([*base, "--layer", "2", "--size", "48x64", str(tmp_path / "z.png")]) == 2
    assert "multiples of patch × merge = 32" in capsys.readouterr().err
    assert main([*base, "--layer", "4", "--readout", "hidden", "--size", "64x64", str(tmp_path / "z.png")]) == 2
    assert "layers 1..3" in capsys.readouterr().err
    assert main(["tokens", "--vlm", str(tmp_path), "-q", "-o", str(tmp_path / "out"), str(tmp_path / "z.png")]) == 2
    assert "no config.json" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_f16_tokens_are_stored_as_f16(vlm, tmp_path):
    d, _ = vlm
    random_image((64, 96), 5).save(tmp_path / "x.png")
    for dt in ("f16", "f32"):
        assert (
            main(
                [
                    "tokens",
                    "--vlm",
                    str(d / "full"),
                    "--layer",
                    "2",
                    "--size",
                    "64x96",
                    "--dtype",
                    dt,
                    "-q",
                    "-o",
                    str(tmp_path / dt),
                    str(tmp_path / "x.png"),
                ]
            )
            == 0
        )
    a, b = tokens_of(tmp_path / "f32" / "x.safetensors"), tokens_of(tmp_path / "f16" / "x.safetensors")
    assert a.dtype == torch.float32 and b.dtype == torch.float16
    assert float((a - b.float()).abs().max()) <= 1e-2 * float(a.abs().max())


def test_travpro_teacher_reads_the_tokens(vlm, tmp_path):
    """The files feed `travpro teacher` unchanged: its d̂ equals the README's formula computed in numpy."""
    import subprocess

    from safetensors.numpy import save_file
    from test_export import BIN

    d, _ = vlm
    os.makedirs(tmp_path / "in" / "sub")
    random_image((64, 96), 6).save(tmp_path / "in" / "sub" / "x.png")
    assert (
        main(
            [
                "tokens",
                "--vlm",
                str(d / "full"),
                "--layer",
                "2",
                "--size",
                "64x96",
                "-q",
                "-o",
                str(tmp_path / "tok"),
                str(tmp_path / "in"),
            ]
        )
        == 0
    )
    z = tokens_of(tmp_path / "tok" / "sub" / "x.safetensors").double().numpy()  # [2, 3, 40]
    rng = np.random.default_rng(0)
    bank = {
        "bank": rng.normal(size=(5, 40)).astype(np.float32),
        "token_mean": z.mean((0, 1)).astype(np.float32),
        "token_std": (z.std((0, 1)) + 0.1).astype(np.float32),
        "scores": rng.normal(size=5).astype(np.float32),
        "log_tau": np.array([-1.0], np.float32),
        "map_mean": np.array([0.2], np.float32),
        "map_std": np.array([1.5], np.float32),
    }
    save_file(bank, str(tmp_path / "bank.safetensors"))
    assert os.path.isfile(BIN), f"no travpro binary at {BIN}"
    r = subprocess.run(
        [
            BIN,
            "teacher",
            "--bank",
            str(tmp_path / "bank.safetensors"),
            "-o",
            str(tmp_path / "maps"),
            str(tmp_path / "tok"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    b = {k: v.astype(np.float64) for k, v in bank.items()}
    x = (z - b["token_mean"]) / b["token_std"]
    x /= np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)
    logit = x @ b["bank"].T / np.exp(b["log_tau"][0])
    alpha = np.exp(logit - logit.max(-1, keepdims=True))
    alpha /= alpha.sum(-1, keepdims=True)
    want = (alpha @ b["scores"] - b["map_mean"][0]) / b["map_std"][0]
    got = np.load(tmp_path / "maps" / "sub" / "x.teacher.npy")
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
