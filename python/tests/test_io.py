"""What a ROS node needs from the bindings: image bytes decoded in memory (against PIL), the
overlay as PNG bytes (against the CLI's file), bgra and mono frames (against the CLI's maps of the
same pixels) and DeviceLostError for a lost device."""

import io
import os
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

import travpro
from conftest import ROOT, cli, read_npy, write_png, write_safetensors


def smooth(h, w, seed):
    """A photo-like frame (smooth gradients plus noise), so JPEG has something to keep."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    base = np.stack([x * 255 / w, y * 255 / h, (x + y) * 127 / (w + h)], axis=-1)
    return np.clip(base + rng.normal(0, 20, (h, w, 3)), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def cli_maps(tmp_path_factory):
    """A colour frame and a gray one, as PNGs scored by the CLI (--batch 1, with the overlay)."""
    d = tmp_path_factory.mktemp("io")
    (d / "in").mkdir()
    rgb = smooth(90, 160, 1)
    gray = smooth(90, 160, 2)[..., 1]
    write_png(d / "in" / "rgb.png", rgb)
    write_png(d / "in" / "gray.png", np.repeat(gray[..., None], 3, axis=2))
    out = d / "out"
    cli("score", d / "in", "-o", out, "--save", "preference,nonground,png", "--batch", "1", "-q")

    def maps(stem):
        return read_npy(out / f"{stem}.nonground.npy"), read_npy(out / f"{stem}.preference.npy")

    return {"rgb": (rgb, maps("rgb")), "gray": (gray, maps("gray")), "out": out}


def same_maps(got, want):
    assert got[0].tobytes() == want[0].tobytes() and got[1].tobytes() == want[1].tobytes()


def test_decode_image_equals_pil(tmp_path):
    rgb = smooth(45, 70, 3)
    png = tmp_path / "a.png"
    write_png(png, rgb)
    np.testing.assert_array_equal(travpro.decode_image(png.read_bytes()), rgb)
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=80)
    jpeg = buf.getvalue()
    want = np.asarray(Image.open(io.BytesIO(jpeg)).convert("RGB"))
    assert not np.array_equal(want, rgb)  # lossy: the decoder is what is compared
    for data in (jpeg, bytearray(jpeg), np.frombuffer(jpeg, np.uint8)):
        got = travpro.decode_image(data)
        assert got.dtype == np.uint8 and got.shape == (45, 70, 3)
        np.testing.assert_array_equal(got, want)


def test_decode_image_errors():
    with pytest.raises(travpro.TravproError, match="not a PNG or JPEG") as e:
        travpro.decode_image(b"GIF89a....")
    assert not isinstance(e.value, travpro.DeviceLostError)
    buf = io.BytesIO()
    Image.fromarray(smooth(45, 70, 4)).save(buf, format="JPEG")
    with pytest.raises(travpro.TravproError, match="cannot decode"):
        travpro.decode_image(buf.getvalue()[:200])  # a truncated JPEG
    with pytest.raises(TypeError, match="bytes"):
        travpro.decode_image([1, 2, 3])
    with pytest.raises(ValueError, match="1-D uint8"):
        travpro.decode_image(np.zeros((2, 2), np.uint8))


def test_overlay_png_equals_cli_file(engine, cli_maps):
    rgb, (pi, d) = cli_maps["rgb"]
    want = (cli_maps["out"] / "rgb.png").read_bytes()
    assert travpro.overlay_png(rgb, pi, d) == want
    # the same picture from BGR pixels (a bgr8 camera)
    assert travpro.overlay_png(np.ascontiguousarray(rgb[..., ::-1]), pi, d, order="bgr") == want
    with pytest.raises(ValueError, match="one \\[grid_h, grid_w\\] shape"):
        travpro.overlay_png(rgb, pi, d[:1])


def test_bgra_and_mono_equal_cli(engine, cli_maps):
    rgb, want = cli_maps["rgb"]
    h, w, _ = rgb.shape
    alpha = np.random.default_rng(5).integers(0, 256, (h, w, 1), dtype=np.uint8)
    bgra = np.concatenate([rgb[..., ::-1], alpha], axis=2)
    same_maps(engine.infer(bgra, order="bgra"), want)
    # a padded row (ROS step > width · 4) read through a view
    padded = np.zeros((h, w + 3, 4), np.uint8)
    padded[:, :w] = bgra
    same_maps(engine.infer(padded[:, :w], order="bgra"), want)
    same_maps(engine.infer_batch([bgra], order="bgra")[0], want)
    assert engine.push(bgra, order="bgra") is None
    same_maps(engine.flush(), want)
    gray, gwant = cli_maps["gray"]
    same_maps(engine.infer(gray, order="mono"), gwant)
    same_maps(engine.infer(gray[..., None], order="mono"), gwant)
    gpad = np.zeros((h, w + 5), np.uint8)
    gpad[:, :w] = gray
    same_maps(engine.infer(gpad[:, :w], order="mono"), gwant)
    with pytest.raises(ValueError, match=r"\[H, W\] or \[H, W, 1\]"):
        engine.infer(rgb, order="mono")
    with pytest.raises(ValueError, match=r"\[H, W, 4\]"):
        engine.infer(rgb, order="bgra")


LOSE = """
import numpy as np, travpro
e = travpro.Engine()
f = np.zeros((32, 32, 3), np.uint8)
e.infer(f)
try:
    e.infer(f)
except travpro.DeviceLostError as x:
    assert isinstance(x, travpro.TravproError), type(x).__mro__
    print("lost:", x)
else:
    raise SystemExit("no DeviceLostError")
try:
    e.infer(f)
except travpro.DeviceLostError:
    print("still lost")
"""


def test_device_lost_error():
    env = dict(os.environ, TRAVPRO_TEST_LOSE_DEVICE="2")
    r = subprocess.run([sys.executable, "-c", LOSE], capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "lost: " in r.stdout and "device lost" in r.stdout.lower() and "still lost" in r.stdout, r.stdout


def test_set_site_reads_a_rewritten_file_again(engine, cli_maps, tmp_path):
    """A site file rewritten in place (a studio re-fit) is read again by set_site(same path)."""
    rgb, _ = cli_maps["rgb"]
    write_png(tmp_path / "rgb.png", rgb)
    c = engine.features(rgb).shape[-1]
    site, want = tmp_path / "site.safetensors", []
    for k in range(2):
        w = np.random.default_rng(k).normal(size=(1, c)).astype(np.float32)
        write_safetensors(tmp_path / f"site{k}.safetensors", {"residual.weight": w, "residual.bias": [0.1 * k]})
        out = tmp_path / f"out{k}"
        cli(
            "score",
            tmp_path / "rgb.png",
            "-o",
            out,
            "--save",
            "preference",
            "--adapter",
            tmp_path / f"site{k}.safetensors",
            "--batch",
            "1",
            "-q",
        )
        want.append(read_npy(out / "rgb.preference.npy"))
    e = travpro.Engine()
    site.write_bytes((tmp_path / "site0.safetensors").read_bytes())
    e.set_site(site)
    assert e.infer(rgb)[1].tobytes() == want[0].tobytes()
    site.write_bytes((tmp_path / "site1.safetensors").read_bytes())
    st = site.stat()
    os.utime(site, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))  # a later mtime, whatever the clock's grain
    e.set_site(site)
    assert e.infer(rgb)[1].tobytes() == want[1].tobytes()
