"""ROS image messages to the arrays travpro.Engine takes, checked; nothing here touches the GPU.

A raw `sensor_msgs/Image` becomes a strided view over its data (no copy: `step` is the row
stride); a `CompressedImage` is decoded by travpro.decode_image (the CLI's decoder). A frame that
cannot be read raises BadFrame with a kind, which the node counts and logs once per kind.
"""

import sys

import numpy as np

import travpro

# ROS encoding → (the Engine's order, channels)
ENCODINGS = {
    "rgb8": ("rgb", 3),
    "bgr8": ("bgr", 3),
    "rgba8": ("rgba", 4),
    "bgra8": ("bgra", 4),
    "mono8": ("mono", 1),
}

# the kinds of bad frames, in the order /diagnostics lists them
BAD_KINDS = ("encoding", "size", "step", "data", "decode")


class BadFrame(Exception):
    """A frame that is skipped: `kind` is one of BAD_KINDS, the message says why."""

    def __init__(self, kind, message):
        super().__init__(message)
        self.kind = kind


def image_array(msg):
    """(array, order) for a sensor_msgs/Image: a view [H, W, C] ([H, W] for mono8) with the
    message's row step, or BadFrame."""
    enc = msg.encoding.lower()
    if enc not in ENCODINGS:
        raise BadFrame("encoding", f"encoding {msg.encoding!r} is not supported (travpro reads {', '.join(ENCODINGS)})")
    order, ch = ENCODINGS[enc]
    w, h, step = msg.width, msg.height, msg.step
    if w == 0 or h == 0:
        raise BadFrame("size", f"image of {w}×{h} pixels")
    row = w * ch
    if step < row:
        raise BadFrame("step", f"step {step} is shorter than a row of {w} {enc} pixels ({row} bytes)")
    need = step * (h - 1) + row
    data = np.frombuffer(msg.data, np.uint8)
    if data.size < need:
        raise BadFrame("data", f"{data.size} bytes of pixel data, {need} needed for {w}×{h} at step {step}")
    if order == "mono":
        return np.lib.stride_tricks.as_strided(data, (h, w), (step, 1), writeable=False), order
    return np.lib.stride_tricks.as_strided(data, (h, w, ch), (step, ch, 1), writeable=False), order


def compressed_array(msg):
    """(array, "rgb") for a sensor_msgs/CompressedImage holding a JPEG or PNG, or BadFrame."""
    data = np.frombuffer(msg.data, np.uint8)
    if data.size == 0:
        raise BadFrame("size", "an empty CompressedImage")
    try:
        return travpro.decode_image(data), "rgb"
    except travpro.TravproError as e:
        raise BadFrame("decode", f"{msg.format or 'compressed'} image: {e}") from None


def map_image(header, grid_map):
    """A float32 [grid_h, grid_w] map as a 32FC1 sensor_msgs/Image with `header`."""
    from sensor_msgs.msg import Image

    a = np.ascontiguousarray(grid_map, dtype=np.float32)
    h, w = a.shape
    return Image(
        header=header,
        height=h,
        width=w,
        encoding="32FC1",
        is_bigendian=int(sys.byteorder == "big"),
        step=4 * w,
        data=a.tobytes(),
    )
