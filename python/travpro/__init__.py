"""travpro: TravPro terrain-preference inference on any GPU (wgpu + WGSL), from Python.

>>> import numpy as np, travpro
>>> engine = travpro.Engine()                      # the embedded demo model, f32
>>> pi, d = engine.infer(np.zeros((480, 640, 3), np.uint8))
>>> pi.shape == engine.grid
True

Frames are uint8 arrays [H, W, 3] ("rgb", "bgr"), [H, W, 4] ("rgba", "bgra") or [H, W] ("mono"),
any size and strides; maps are float32 [grid_h, grid_w]. Wrong dtypes or shapes raise ValueError;
errors from the engine (model or site files, the GPU) raise travpro.TravproError with the engine's
message, and travpro.DeviceLostError (a subclass) once the GPU device is lost.
"""

from . import metrics
from ._travpro import (
    DeviceLostError,
    Engine,
    Projection,
    Teacher,
    TravproError,
    decode_image,
    jobs,
    overlay_png,
    read_image,
    write_outputs,
)

__all__ = [
    "DeviceLostError",
    "Engine",
    "Projection",
    "Teacher",
    "TravproError",
    "decode_image",
    "jobs",
    "metrics",
    "overlay_png",
    "read_image",
    "write_outputs",
]
