"""travpro's --mcap-out read back by the reference reader (mcap + mcap-ros2-support).

Runs the travpro binary (TRAVPRO_BIN, default target/release/travpro) on the fixture bag and checks
every written message as a ROS 2 tool would decode it: schema names, encodings, stamps, frame ids
and the map values against the .npy files score wrote beside them.
"""
import json
import os
import subprocess
from pathlib import Path

import numpy as np
from mcap_ros2.reader import read_ros2_messages

ROOT = Path(__file__).resolve().parents[2]
BAGS = ROOT / "tests" / "fixtures" / "bags"
BIN = os.environ.get("TRAVPRO_BIN", str(ROOT / "target" / "release" / "travpro"))


def test_mcap_out_reads_back_in_python(tmp_path):
    out, written = tmp_path / "out", tmp_path / "maps.mcap"
    r = subprocess.run(
        [BIN, "score", "-q", "-o", str(out), "--mcap-out", str(written), str(BAGS / "drive.mcap")],
        check=False, capture_output=True, text=True,
    )
    assert r.returncode == 1, r.stderr  # the yuv422 message fails alone
    expected = json.loads((BAGS / "expected.json").read_text())["frames"]
    got = {}
    for m in read_ros2_messages(str(written)):
        got.setdefault(m.channel.topic, []).append(m)
    assert sum(len(v) for v in got.values()) == 3 * len(expected)
    seen = {}
    for f in sorted(expected, key=lambda f: f["log_time_ns"]):
        key = (f["topic"], f["stamp_ns"])
        n = seen.get(key, 0)
        seen[key] = n + 1
        stem = out / "drive" / f["topic"].replace("/", "_") / (
            str(f["stamp_ns"]) + (f"-{n}" if n else ""))
        for name in ["preference", "nonground"]:
            msgs = [m for m in got[f"{f['topic']}/travpro/{name}"]
                    if m.log_time_ns == f["log_time_ns"]
                    and m.ros_msg.header.stamp.sec * 10**9 + m.ros_msg.header.stamp.nanosec
                    == f["stamp_ns"]]
            assert len(msgs) == 1
            m = msgs[0]
            assert m.schema.name == "sensor_msgs/msg/Image"
            assert m.channel.message_encoding == "cdr"
            img = m.ros_msg
            assert img.header.frame_id == f["frame_id"]
            assert (img.encoding, img.is_bigendian) == ("32FC1", 0)
            want = np.load(f"{stem}.{name}.npy")
            assert (img.height, img.width, img.step) == (*want.shape, want.shape[1] * 4)
            values = np.frombuffer(bytes(img.data), dtype="<f4").reshape(want.shape)
            assert np.array_equal(values, want)
        ov = [m for m in got[f"{f['topic']}/travpro/overlay"] if m.log_time_ns == f["log_time_ns"]
              and m.ros_msg.header.stamp.sec * 10**9 + m.ros_msg.header.stamp.nanosec
              == f["stamp_ns"]]
        assert len(ov) == 1
        assert ov[0].schema.name == "sensor_msgs/msg/CompressedImage"
        assert ov[0].ros_msg.format == "png"
        assert bytes(ov[0].ros_msg.data) == Path(f"{stem}.png").read_bytes()
