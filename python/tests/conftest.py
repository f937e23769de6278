"""Shared helpers: files written with the standard library and numpy only (PNG, safetensors), and
the CLI binary (TRAVPRO_BIN, default target/release/travpro) as the reference for the maps."""

import json
import os
import struct
import subprocess
import zlib
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
os.environ.setdefault("WGPU_BACKEND", "vulkan")


def write_png(path, rgb):
    """An 8-bit RGB PNG of `rgb` [H, W, 3] (filter 0 rows, zlib), readable by any decoder."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))

    def chunk(kind, data):
        c = struct.pack(">I", len(data)) + kind + data
        return c + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    Path(path).write_bytes(
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")
    )


def write_safetensors(path, tensors, metadata=None):
    """A safetensors file of float32 tensors (name -> array), per the format's spec."""
    header, blobs, offset = {}, [], 0
    for name, a in tensors.items():
        a = np.ascontiguousarray(a, dtype="<f4")
        b = a.tobytes()
        header[name] = {"dtype": "F32", "shape": list(a.shape), "data_offsets": [offset, offset + len(b)]}
        blobs.append(b)
        offset += len(b)
    if metadata:
        header["__metadata__"] = metadata
    h = json.dumps(header).encode()
    h += b" " * (-len(h) % 8)
    Path(path).write_bytes(struct.pack("<Q", len(h)) + h + b"".join(blobs))


def travpro_bin():
    b = Path(os.environ.get("TRAVPRO_BIN", ROOT / "target" / "release" / "travpro"))
    if not b.is_file():
        pytest.fail(f"the travpro CLI is not built at {b} (cargo build --release, or set TRAVPRO_BIN)")
    return b


def cli(*args):
    r = subprocess.run([str(travpro_bin()), *map(str, args)], capture_output=True, text=True)
    assert r.returncode == 0, f"travpro {' '.join(map(str, args))} failed:\n{r.stderr}"
    return r


def read_npy(path):
    a = np.load(path)
    assert a.dtype == np.float32
    return a


@pytest.fixture(scope="session")
def engine():
    import travpro

    return travpro.Engine()
