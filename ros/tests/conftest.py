"""The node under test runs as a real process (`python -m travpro_ros`) on a ROS domain of its own
(a random ROS_DOMAIN_ID per test, discovery on loopback only); a probe node in the test publishes
camera messages over Fast DDS and records what comes back. The references are the CLI's files
(python/tests/conftest.py's helpers: `travpro score --batch 1`)."""

import collections
import importlib.util
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import OccupancyGrid
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("travpro_test_helpers", ROOT / "python" / "tests" / "conftest.py")
helpers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(helpers)
cli, read_npy, write_png, write_safetensors = (
    helpers.cli,
    helpers.read_npy,
    helpers.write_png,
    helpers.write_safetensors,
)

CAMERA = "/cam/image_raw"
FRAME_ID = "cam_optical_frame"
W, H = 320, 180  # small frames: see docs/src/embedding/ros2.md on large messages over Fast DDS


def smooth(h, w, seed):
    """A photo-like frame (gradients plus noise; JPEG keeps something of it)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    base = np.stack([x * 255 / w, y * 255 / h, (x + y) * 127 / (w + h)], axis=-1)
    return np.clip(base + rng.normal(0, 25, (h, w, 3)), 0, 255).astype(np.uint8)


def stamp_of(i):
    """Frame i's header stamp: distinct per frame, so maps are matched to the frame they came from."""
    from builtin_interfaces.msg import Time

    return Time(sec=1_000 + i, nanosec=1_000 * i + 7)


def index_of(stamp):
    return stamp.sec - 1_000


def raw_image(i, pixels, encoding, step=None, data=None):
    h, w = pixels.shape[:2]
    msg = Image(height=h, width=w, encoding=encoding, is_bigendian=0)
    msg.header.stamp = stamp_of(i)
    msg.header.frame_id = FRAME_ID
    row = pixels.reshape(h, -1).shape[1]
    msg.step = row if step is None else step
    if data is None:
        buf = np.zeros((h, msg.step), np.uint8)
        buf[:, :row] = pixels.reshape(h, row)
        data = buf.tobytes()
    msg.data = data
    return msg


def compressed_image(i, data, fmt):
    msg = CompressedImage(format=fmt, data=data)
    msg.header.stamp = stamp_of(i)
    msg.header.frame_id = FRAME_ID
    return msg


def grid(msg):
    """A 32FC1 map image as float32 [h, w], after checking its layout."""
    assert msg.encoding == "32FC1" and msg.step == 4 * msg.width and msg.is_bigendian == 0, msg
    return np.frombuffer(bytes(msg.data), np.float32).reshape(msg.height, msg.width)


def diag_values(array_msg):
    (status,) = array_msg.status
    return status, {kv.key: kv.value for kv in status.values}


class Probe:
    """The test's side of the graph: camera publishers, and subscribers recording every map,
    overlay and diagnostics message with its arrival time."""

    def __init__(self, context):
        self.node = Node("probe", context=context)
        self.pub = self.node.create_publisher(Image, CAMERA, qos_profile_sensor_data)
        self.cpub = self.node.create_publisher(CompressedImage, CAMERA + "/compressed", qos_profile_sensor_data)
        self.info_pub = self.node.create_publisher(CameraInfo, "/cam/camera_info", qos_profile_sensor_data)
        self.cv = threading.Condition()
        self.got = collections.defaultdict(list)
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        for topic, kind in (
            ("/travpro/preference", Image),
            ("/travpro/nonground", Image),
            ("/travpro/overlay", CompressedImage),
            ("/travpro/costmap", OccupancyGrid),
            ("/diagnostics", DiagnosticArray),
        ):
            self.node.create_subscription(kind, topic, lambda m, t=topic: self._record(t, m), reliable)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self):
        try:
            self.executor.spin()
        except Exception:  # the context shut down at teardown
            pass

    def _record(self, topic, msg):
        with self.cv:
            self.got[topic].append((time.monotonic(), msg))
            self.cv.notify_all()

    def wait(self, pred, timeout):
        """Waits until pred() holds (checked on every message and every 0.2 s)."""
        end = time.monotonic() + timeout
        with self.cv:
            while not pred():
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self.cv.wait(min(left, 0.2))
        return True

    def maps_of(self, i):
        """(pi, d, preference msg) of frame i, once both maps have arrived, else None."""
        with self.cv:
            pref = [m for _, m in self.got["/travpro/preference"] if index_of(m.header.stamp) == i]
            ng = [m for _, m in self.got["/travpro/nonground"] if index_of(m.header.stamp) == i]
        if not pref or not ng:
            return None
        return grid(ng[0]), grid(pref[0]), pref[0]

    def costmap_of(self, i, timeout=10):
        """Frame i's OccupancyGrid (waiting for it), else None."""

        def find():
            return next((m for _, m in self.got["/travpro/costmap"] if index_of(m.header.stamp) == i), None)

        self.wait(lambda: find() is not None, timeout)
        return find()

    def score(self, msg, timeout=30):
        """Publishes a camera message (again every second: best effort may lose one) until its
        maps come back; returns (pi, d), after checking the header was carried over."""
        i = index_of(msg.header.stamp)
        pub = self.cpub if isinstance(msg, CompressedImage) else self.pub
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            pub.publish(msg)
            if self.wait(lambda: self.maps_of(i) is not None, 1.0):
                pi, d, pref = self.maps_of(i)
                assert pref.header.frame_id == FRAME_ID
                assert (pref.header.stamp.sec, pref.header.stamp.nanosec) == (
                    msg.header.stamp.sec,
                    msg.header.stamp.nanosec,
                )
                return pi, d
        raise AssertionError(f"no maps for frame {i} within {timeout} s")

    def last_diagnostics(self):
        with self.cv:
            return self.got["/diagnostics"][-1][1] if self.got["/diagnostics"] else None

    def wait_diag(self, pred, timeout=10):
        """Waits for a /diagnostics message whose values satisfy pred; returns them."""
        found = {}

        def check():
            d = self.last_diagnostics()
            if d is None:
                return False
            status, values = diag_values(d)
            if pred(status, values):
                found["v"] = (status, values)
                return True
            return False

        assert self.wait(check, timeout), f"diagnostics never matched; last: {self.last_diagnostics()}"
        return found["v"]

    def close(self):
        self.executor.shutdown(timeout_sec=1)
        self.node.destroy_node()


class NodeProcess:
    """`python -m travpro_ros` with parameters, its log in a file."""

    def __init__(self, env, log, params, topic=CAMERA, extra_env=None, remap=None):
        args = [sys.executable, "-m", "travpro_ros", "--ros-args", "-r", f"image:={topic}"]
        for k, v in (remap or {}).items():
            args += ["-r", f"{k}:={v}"]
        for k, v in params.items():
            args += ["-p", f"{k}:={v}"]
        self.log_path = log
        self.log_file = open(log, "w")
        self.proc = subprocess.Popen(
            args, env=dict(env, **(extra_env or {})), stdout=self.log_file, stderr=subprocess.STDOUT, cwd=ROOT
        )

    def log(self):
        self.log_file.flush()
        return Path(self.log_path).read_text()

    def rss_kib(self):
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        raise AssertionError("no VmRSS")

    def wait_ready(self, probe, timeout=60):
        """Until the node has subscribed to the camera topic (the probe sees it)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise AssertionError(f"the node exited with {self.proc.returncode}:\n{self.log()}")
            if probe.pub.get_subscription_count() + probe.cpub.get_subscription_count() > 0 and "scoring" in self.log():
                return
            time.sleep(0.1)
        raise AssertionError(f"the node did not come up in {timeout} s:\n{self.log()}")

    def interrupt(self, timeout=20):
        """SIGINT, as Ctrl-C: returns the exit code and the log."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"the node did not exit within {timeout} s of SIGINT:\n{self.log()}") from None
        return self.proc.returncode, self.log()

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.log_file.close()


class Ros:
    """One test's ROS world: its domain, the probe, and the nodes it started."""

    def __init__(self, tmp_path):
        self.domain = random.randint(1, 232)
        self.tmp = tmp_path
        self.env = dict(
            os.environ, ROS_DOMAIN_ID=str(self.domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1"
        )
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        self.context = Context()
        rclpy.init(context=self.context, domain_id=self.domain)
        self.probe = Probe(self.context)
        self.nodes = []

    def start(self, params=None, ready=True, **kw):
        n = NodeProcess(self.env, self.tmp / f"node{len(self.nodes)}.log", params or {}, **kw)
        self.nodes.append(n)
        if ready:
            n.wait_ready(self.probe)
        return n

    def close(self):
        for n in self.nodes:
            n.kill()
        self.probe.close()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture
def ros(tmp_path):
    r = Ros(tmp_path)
    try:
        yield r
    finally:
        r.close()


def assert_clean_exit(node):
    """SIGINT → exit 0, no traceback in the log."""
    code, log = node.interrupt()
    assert code == 0, f"exit {code}:\n{log}"
    assert "Traceback" not in log, log
    return log
