#!/usr/bin/env python3
"""Writes the ROS 2 bag (MCAP) fixtures of tests/bags.rs with the reference writer.

The truth is the `mcap` + `mcap-ros2-support` packages (the writer Foxglove and rosbag2's MCAP
plugin share the format with): sensor_msgs/msg/Image and CompressedImage messages in CDR, in
zstd-compressed chunks. Beside each bagged frame the same pixels are written as a PNG (raw
topics) or the same bytes as a .jpg/.png file (compressed topics), so the test can check that a
bagged frame scores bit for bit like the image file.

    python tools/make_bag_fixtures.py        # writes tests/fixtures/bags/

Requires: mcap mcap-ros2-support numpy pillow
"""
import io
import json
import os

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.writer import Writer
from PIL import Image

OUT = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "bags")

TIME = "int32 sec\nuint32 nanosec\n"
HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
SEP = "=" * 80 + "\n"
IMAGE = (
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
    "uint32 step\nuint8[] data\n" + SEP + "MSG: std_msgs/Header\n" + HEADER + SEP
    + "MSG: builtin_interfaces/Time\n" + TIME
)
COMPRESSED = (
    "std_msgs/Header header\nstring format\nuint8[] data\n" + SEP + "MSG: std_msgs/Header\n"
    + HEADER + SEP + "MSG: builtin_interfaces/Time\n" + TIME
)
STRING = "string data\n"

W, H = 48, 32
T0 = 1_700_000_000  # the bag's first log time, seconds


def scene(seed):
    """A small structured picture (gradients, a bar, noise): resizing and the model see detail."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:H, 0:W]
    img = np.stack([x * 5 + seed * 20, y * 7, (x + y) * 3], axis=-1) % 256
    img[H // 3 : H // 2, :, :] = rng.integers(0, 256, size=3)
    img = img + rng.integers(0, 40, size=img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def header(sec, nsec, frame):
    return {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": frame}


def write_bag(path, messages, chunk_size=1024 * 1024):
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size)
        schemas = {
            "sensor_msgs/msg/Image": w.register_msgdef("sensor_msgs/msg/Image", IMAGE),
            "sensor_msgs/msg/CompressedImage": w.register_msgdef(
                "sensor_msgs/msg/CompressedImage", COMPRESSED
            ),
            "std_msgs/msg/String": w.register_msgdef("std_msgs/msg/String", STRING),
        }
        for topic, kind, msg, log_ns in messages:
            w.write_message(topic, schemas[kind], msg, log_time=log_ns, publish_time=log_ns)
        w.finish()


def raw(pixels, encoding, sec, nsec, frame):
    if encoding == "rgb8":
        data, step = pixels, W * 3
    elif encoding == "bgr8":
        data, step = pixels[:, :, ::-1], W * 3
    elif encoding == "rgba8":
        data = np.concatenate([pixels, np.full((H, W, 1), 200, np.uint8)], axis=-1)
        step = W * 4
    elif encoding == "mono8":
        data, step = pixels[:, :, 0], W
    else:  # an encoding travpro does not read: the bytes do not matter
        data, step = pixels[:, :, :2], W * 2
    # padded rows (step > width·channels) as some drivers send them
    step_padded = step + 4
    rows = np.zeros((H, step_padded), np.uint8)
    rows[:, :step] = np.ascontiguousarray(data).reshape(H, step)
    return {
        "header": header(sec, nsec, frame),
        "height": H,
        "width": W,
        "encoding": encoding,
        "is_bigendian": 0,
        "step": step_padded,
        "data": rows.tobytes(),
    }


def main():
    os.makedirs(os.path.join(OUT, "frames"), exist_ok=True)
    messages, expected = [], []

    def add(topic, kind, msg, log_s, frame_file=None, stamp=None):
        messages.append((topic, kind, msg, int(log_s * 1e9)))
        if frame_file is not None:
            expected.append({"topic": topic, "stamp_ns": stamp, "frame": frame_file,
                             "frame_id": msg["header"]["frame_id"], "log_time_ns": int(log_s * 1e9)})

    for i, enc in enumerate(["rgb8", "bgr8", "rgb8", "rgba8", "mono8"]):
        px = scene(i)
        sec, nsec = T0 + i, 250_000_000 + i
        name = f"raw_{i}.png"
        if enc == "mono8":
            px = np.repeat(px[:, :, :1], 3, axis=-1)
        Image.fromarray(px).save(os.path.join(OUT, "frames", name))
        topic = "/cam/image_raw" if enc in ("rgb8", "bgr8") else f"/cam/{enc}"
        add(topic, "sensor_msgs/msg/Image", raw(px, enc, sec, nsec, "camera"), i + 0.1 + T0,
            name, sec * 10**9 + nsec)
    # a second message with the same stamp on one topic: gets -1
    px = scene(9)
    Image.fromarray(px).save(os.path.join(OUT, "frames", "raw_dup.png"))
    add("/cam/image_raw", "sensor_msgs/msg/Image", raw(px, "rgb8", T0 + 2, 250_000_002, "camera"),
        T0 + 2.5, "raw_dup.png", (T0 + 2) * 10**9 + 250_000_002)
    # an unknown encoding: an error for that message, the rest go on
    add("/cam/image_raw", "sensor_msgs/msg/Image", raw(scene(5), "yuv422", T0 + 6, 0, "camera"),
        T0 + 6.1)
    # compressed: jpeg and png
    for i, fmt in enumerate(["jpeg", "png", "jpeg"]):
        px = scene(20 + i)
        buf = io.BytesIO()
        Image.fromarray(px).save(buf, format="JPEG" if fmt == "jpeg" else "PNG", quality=90)
        ext = "jpg" if fmt == "jpeg" else "png"
        name = f"compressed_{i}.{ext}"
        with open(os.path.join(OUT, "frames", name), "wb") as f:
            f.write(buf.getvalue())
        sec, nsec = T0 + i, 500_000_000
        msg = {"header": header(sec, nsec, "camera_optical"),
               "format": "rgb8; jpeg compressed bgr8" if fmt == "jpeg" else "png",
               "data": buf.getvalue()}
        add("/cam/compressed", "sensor_msgs/msg/CompressedImage", msg, T0 + i + 0.6, name,
            sec * 10**9 + nsec)
    add("/odom", "std_msgs/msg/String", {"data": "not an image"}, T0 + 0.05)
    messages.sort(key=lambda m: m[3])
    # one message per chunk (tiny chunks), so that one corrupt chunk costs one message
    write_bag(os.path.join(OUT, "drive.mcap"), messages, chunk_size=1024)
    write_bag(os.path.join(OUT, "no_images.mcap"),
              [("/odom", "std_msgs/msg/String", {"data": "x"}, T0 * 10**9)])

    with open(os.path.join(OUT, "drive.mcap"), "rb") as f:
        data = f.read()
    # truncated: the summary and the last messages are gone
    with open(os.path.join(OUT, "truncated.mcap"), "wb") as f:
        f.write(data[: len(data) * 2 // 3])
    # corrupt: the compressed bytes of the chunk holding the 3rd message are flipped
    with open(os.path.join(OUT, "drive.mcap"), "rb") as f:
        summary = make_reader(f).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    victim = chunks[2]
    bad = bytearray(data)
    mid = victim.chunk_start_offset + victim.chunk_length // 2
    for k in range(mid - 8, mid + 8):
        bad[k] ^= 0xA5
    with open(os.path.join(OUT, "corrupt.mcap"), "wb") as f:
        f.write(bytes(bad))
    lost = [m for m in messages if victim.message_start_time <= m[3] <= victim.message_end_time]
    with open(os.path.join(OUT, "expected.json"), "w") as f:
        json.dump({"frames": expected, "bag_start_ns": messages[0][3],
                   "corrupt_lost_log_times": [m[3] for m in lost],
                   "truncated_bytes": len(data) * 2 // 3}, f, indent=1)
    print(f"wrote {OUT}: {len(messages)} messages, {len(chunks)} chunks")


if __name__ == "__main__":
    main()
