"""The ROS 2 node's overhead over Engine.push alone: 1280×720 rgb8 frames, the demo model.

    PYTHONPATH=<wheel>:<ros site-packages>:ros:ros/tests python benches/ros_node_latency.py [N]

(the environment of .ci/ros.sh). First Engine.push + Engine.flush in this process (what the node's
worker does for a frame when no other waits), then the node as a process fed over Fast DDS
(ros/config/fastdds_large_frames.xml) at a rate the GPU keeps up with; the node's own /diagnostics
give its latency from a message's receipt to the publish of its maps (p50, p90) and the age of the
header stamp at publish, and, per frame, its own Engine time (push to maps) and the rest (the node's
overhead: hand-off, slot, conversion, publishing), measured in the same process at the same moment,
so a loaded machine's noise does not land in the difference. Prints a Markdown table.
"""

import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(
    ROOT / "ros" / "config" / "fastdds_large_frames.xml"
)
sys.path.insert(0, str(ROOT / "ros" / "tests"))

import travpro  # noqa: E402
from conftest import Ros, assert_clean_exit, diag_values, raw_image  # noqa: E402

W, H = 1280, 720


def pct(v, p):
    v = sorted(v)
    return v[min(len(v) - 1, round(p / 100 * (len(v) - 1)))]


def engine_alone(frame, n, period):
    """Engine.push + flush per frame, paced as the node's frames are (an idle GPU between frames)."""
    e = travpro.Engine()
    for _ in range(3):
        e.push(frame)
        e.flush()
    t = []
    for _ in range(n):
        t0 = time.perf_counter()
        e.push(frame)
        e.flush()
        t.append(time.perf_counter() - t0)
        time.sleep(max(0.0, period - t[-1]))
    return e.adapter, t


def node_latency(frame, n, period):
    with tempfile.TemporaryDirectory() as d:
        ros = Ros(Path(d))
        try:
            node = ros.start()
            msgs = [
                raw_image(k, frame, "rgb8") for k in range(3 + n)
            ]  # 3 to warm up, as the Engine
            t0 = time.monotonic()
            for k, m in enumerate(msgs):
                time.sleep(max(0.0, t0 + k * period - time.monotonic()))
                m.header.stamp = (
                    ros.probe.node.get_clock().now().to_msg()
                )  # a camera's stamp
                ros.probe.pub.publish(m)
            ros.probe.wait(
                lambda: len(ros.probe.got["/travpro/preference"]) >= len(msgs), 30
            )
            time.sleep(1.5)  # the next /diagnostics covers every frame
            _, v = diag_values(ros.probe.last_diagnostics())
            assert_clean_exit(node)
            return v
        finally:
            ros.close()


def main():
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 20
    frame = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    period = 1.0  # well above the GPU time on lavapipe: no frame waits for another
    adapter, t = engine_alone(frame, n, period)
    p50 = pct(t, 50)
    v = node_latency(frame, n, period)
    node50, node90 = v["latency p50 (ms)"], v["latency p90 (ms)"]
    print(
        f"adapter: {adapter}; {n} frames of {W}×{H} rgb8 each; node: frames in {v['frames in']},"
    )
    print(
        f"scored {v['frames scored']}, dropped {v['frames dropped']} (3 warm-up frames included); one frame a second\n"
    )
    print("| measured | p50 (ms) | p90 (ms) |")
    print("|---|---|---|")
    print(
        f"| Engine.push + flush, in process | {p50 * 1e3:.1f} | {pct(t, 90) * 1e3:.1f} |"
    )
    print(f"| node: receipt → publish (/diagnostics) | {node50} | {node90} |")
    print(f"| node: its Engine push → maps (/diagnostics) | {v['engine p50 (ms)']} | |")
    print(
        f"| node: overhead, per frame (receipt → publish − its Engine time) | {v['node overhead p50 (ms)']} | |"
    )
    print(
        f"| node: header stamp age at publish | {v['stamp age p50 (ms)']} | {v['stamp age p90 (ms)']} |"
    )


if __name__ == "__main__":
    main()
