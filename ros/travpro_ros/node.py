"""The `travpro` ROS 2 node: camera images in; the preference and non-ground maps (32FC1 images at
the grid size), optionally the overlay (PNG) and the costmap (OccupancyGrid), and /diagnostics out,
each with the image's stamp.

    python -m travpro_ros --ros-args -r image:=/cam/image_raw -p model:=travpro.safetensors

The ROS side (parameters, subscriptions, publishers, diagnostics) lives here; the GPU work is the
worker thread's (worker.py) and the message checks are frames.py's. Exit codes as the CLI's: 0 on
SIGINT, 1 when the GPU device is lost (a supervisor restarts the node), 2 for a bad parameter.
"""

import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from time import monotonic as now

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import OccupancyGrid
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from rclpy.signals import SignalHandlerOptions
from rclpy.time import Time
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header

import travpro

from .costmap import Costmap
from .frames import BAD_KINDS, BadFrame, image_array, map_image
from .worker import Frame, Slot, Stats, Worker, percentile

EXIT_DEVICE_LOST = 1
EXIT_BAD_PARAMETER = 2

PRECISIONS = ("f32", "f16", "auto")

# name: (default, description, settable while the node runs)
PARAMETERS = {
    "model": ("", "packed model file (travpro convert); empty: the embedded demo model", False),
    "site": ("", "site adapter file (d' = d + w.phi + b); empty: none. Settable at run time", True),
    "precision": ("f32", "GEMM precision: f32, f16 or auto", False),
    "gpu": (-1, "adapter number of `travpro info`; -1: WGPU_BACKEND / WGPU_ADAPTER_NAME decide", False),
    "compressed": (False, "subscribe image as sensor_msgs/CompressedImage (jpeg, png)", False),
    "overlay": (False, "publish ~/overlay (CompressedImage png, as `travpro score --save png`)", False),
    "camera": (
        "",
        "camera file (camera.toml) for ~/costmap (intrinsics from camera_info once heard); empty: none",
        False,
    ),
    "stream": (True, "pipeline frames with Engine.push/flush (the next frame uploads while one scores)", False),
}

# sensor data, keep last 1: a slow consumer drops old frames instead of queueing them
CAMERA_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=qos_profile_sensor_data.reliability,
    durability=qos_profile_sensor_data.durability,
)
# maps: reliable (RViz's and Foxglove's default subscriptions match it, and so do best-effort ones)
MAP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5, reliability=ReliabilityPolicy.RELIABLE)
# the costmap also transient local (a late subscriber gets the latest grid at once): matched by
# RViz's Map display and Nav2's static layer with their defaults, and by volatile subscribers
COSTMAP_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)


class ConfigError(Exception):
    """A bad parameter: the node exits with EXIT_BAD_PARAMETER and this message."""


@dataclass
class Config:
    model: str | None
    site: str | None
    precision: str
    gpu: int | None
    compressed: bool
    overlay: bool
    camera: str | None
    stream: bool


def read_config(node):
    """Declares the parameters and checks their values (ConfigError names the parameter)."""
    values = {}
    for name, (default, description, dynamic) in PARAMETERS.items():
        desc = ParameterDescriptor(description=description, read_only=not dynamic)
        try:
            values[name] = node.declare_parameter(name, default, desc).value
        except ParameterException as e:
            raise ConfigError(f"parameter {name}: {e}") from None
    if values["precision"] not in PRECISIONS:
        raise ConfigError(f"parameter precision: must be one of {', '.join(PRECISIONS)}, not {values['precision']!r}")
    if values["gpu"] < -1:
        raise ConfigError(f"parameter gpu: must be an adapter number or -1, not {values['gpu']}")
    for name in ("model", "site", "camera"):
        if values[name] and not Path(values[name]).is_file():
            raise ConfigError(f"parameter {name}: {values[name]}: no such file")
    if values["camera"]:
        try:
            Costmap(values["camera"], warn=None).check()
        except travpro.TravproError as e:
            raise ConfigError(f"parameter camera: {e}") from None
    return Config(
        model=values["model"] or None,
        site=values["site"] or None,
        precision=values["precision"],
        gpu=None if values["gpu"] == -1 else values["gpu"],
        compressed=values["compressed"],
        overlay=values["overlay"],
        camera=values["camera"] or None,
        stream=values["stream"],
    )


def open_engine(config):
    """One Engine for the node's life, with the site active (ConfigError names the parameter)."""
    try:
        engine = travpro.Engine(model=config.model, precision=config.precision, gpu=config.gpu)
    except (travpro.TravproError, ValueError) as e:
        what = "model" if config.model else "gpu" if config.gpu is not None else "model/gpu"
        raise ConfigError(f"parameter {what}: {e}") from None
    if config.site:
        try:
            engine.set_site(config.site)
        except travpro.TravproError as e:
            raise ConfigError(f"parameter site: {e}") from None
    return engine


class TravproNode(Node):
    def __init__(self):
        super().__init__("travpro")
        self.config = read_config(self)
        self.engine = open_engine(self.config)
        self.site = self.config.site
        self.exit_code = None
        self.lost = None  # why the device was lost
        self.stats = Stats()
        self.slot = Slot()
        self.costmap = Costmap(self.config.camera, self.get_logger().warning) if self.config.camera else None
        self._make_publishers()
        self._make_subscriptions()
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.create_timer(1.0, self._diagnostics)
        self.worker = Worker(
            self.engine,
            self.slot,
            self.stats,
            self.config.stream,
            publish=self._publish,
            bad=self._bad,
            error=self._error,
            lost=self._lost,
            crash=self._crash,
        )
        self.worker.start()
        self.get_logger().info(
            f"scoring {'compressed ' if self.config.compressed else ''}frames from "
            f"{self.resolve_topic_name('image')} on {self.engine.adapter} "
            f"(grid {self.engine.grid[0]}×{self.engine.grid[1]}, site {self.site or 'none'}, "
            f"stream {'on' if self.config.stream else 'off'})"
        )

    def _make_publishers(self):
        self.pub_preference = self.create_publisher(Image, "~/preference", MAP_QOS)
        self.pub_nonground = self.create_publisher(Image, "~/nonground", MAP_QOS)
        self.pub_overlay = self.create_publisher(CompressedImage, "~/overlay", MAP_QOS) if self.config.overlay else None
        self.pub_costmap = self.create_publisher(OccupancyGrid, "~/costmap", COSTMAP_QOS) if self.costmap else None
        self.pub_diagnostics = self.create_publisher(DiagnosticArray, "/diagnostics", 10)

    def _make_subscriptions(self):
        # a group of their own: a site switch (which waits for the GPU) never holds frames back
        group = MutuallyExclusiveCallbackGroup()
        if self.config.compressed:
            self.create_subscription(CompressedImage, "image", self._on_compressed, CAMERA_QOS, callback_group=group)
        else:
            self.create_subscription(Image, "image", self._on_image, CAMERA_QOS, callback_group=group)
        if self.costmap is not None:
            self.create_subscription(CameraInfo, "camera_info", self.costmap.set_info, CAMERA_QOS, callback_group=group)

    # -- callbacks (executor threads): never wait for the GPU ------------------------------------

    def _on_image(self, msg):
        received = now()
        try:
            array, order = image_array(msg)
        except BadFrame as e:
            self.stats.count_in(False)
            self._bad(e.kind, str(e))
            return
        self._hand_off(Frame(header=msg.header, received=received, array=array, order=order))

    def _on_compressed(self, msg):
        self._hand_off(Frame(header=msg.header, received=now(), compressed=msg))

    def _hand_off(self, frame):
        self.stats.count_in(self.slot.put(frame))

    def _on_set_parameters(self, params):
        for p in params:
            if p.name != "site":
                continue
            path = p.value or None
            try:
                self.engine.set_site(path)
            except travpro.TravproError as e:
                self.get_logger().error(f"site {p.value!r} refused, {self.site or 'none'} kept: {e}")
                return SetParametersResult(successful=False, reason=f"site: {e}")
            self.site = path
            self.get_logger().info(f"site {path or 'none'} from the next frame on")
        return SetParametersResult(successful=True)

    # -- the worker's reports (worker thread) ----------------------------------------------------

    def _publish(self, frame, pi, d):
        h = frame.header
        self.pub_preference.publish(map_image(h, d))
        self.pub_nonground.publish(map_image(h, pi))
        if self.pub_overlay is not None:
            png = travpro.overlay_png(frame.array, pi, d, frame.order)
            self.pub_overlay.publish(CompressedImage(header=h, format="png", data=png))
        if self.pub_costmap is not None:
            height, width = frame.array.shape[:2]
            self.pub_costmap.publish(self.costmap.grid(h, width, height, pi, d))
        stamp = Time.from_msg(h.stamp)
        age = (self.get_clock().now() - stamp).nanoseconds / 1e9 if stamp.nanoseconds else None
        self.stats.count_scored(now() - frame.received, frame.returned - frame.submitted, age)

    def _bad(self, kind, message):
        if self.stats.count_bad(kind):
            self.get_logger().warning(
                f"bad frame ({kind}), skipped: {message}; more of this kind are counted on /diagnostics"
            )

    def _error(self, message):
        n = self.stats.count_error()
        self.get_logger().error(f"scoring failed ({n} so far), frame skipped: {message}")

    def _lost(self, message):
        self.lost = message
        self.get_logger().fatal(f"{message}: exiting (the Engine cannot recover; restart the node)")
        self._diagnostics()
        # the node exits next: let /diagnostics reach its subscribers first
        self.pub_diagnostics.wait_for_all_acked(Duration(seconds=2))
        self.exit_code = EXIT_DEVICE_LOST

    def _crash(self, exc):
        self.get_logger().fatal(f"the GPU worker stopped: {exc!r}")
        self.exit_code = EXIT_DEVICE_LOST

    # -- /diagnostics, once a second -------------------------------------------------------------

    def _diagnostics(self):
        s = self.stats.snapshot()
        bad = sum(s["bad"].values())

        def ms(v):
            return "" if v is None else f"{v * 1e3:.1f}"

        values = {
            "adapter": self.engine.adapter,
            "site": self.site or "none",
            "stream": str(self.config.stream).lower(),
            "frames in": s["frames_in"],
            "frames scored": s["scored"],
            "frames dropped": s["dropped"],
            "bad frames": bad,
            **{f"bad frames ({k})": s["bad"][k] for k in BAD_KINDS},
            "errors": s["errors"],
            "latency p50 (ms)": ms(percentile(s["latency"], 50)),
            "latency p90 (ms)": ms(percentile(s["latency"], 90)),
            "engine p50 (ms)": ms(percentile(s["engine"], 50)),
            "node overhead p50 (ms)": ms(percentile(s["overhead"], 50)),
            "stamp age p50 (ms)": ms(percentile(s["age"], 50)),
            "stamp age p90 (ms)": ms(percentile(s["age"], 90)),
        }
        if self.lost:
            level, message = DiagnosticStatus.ERROR, self.lost
        elif bad or s["errors"]:
            level, message = DiagnosticStatus.WARN, f"{bad} bad frames, {s['errors']} errors"
        else:
            level, message = DiagnosticStatus.OK, f"{s['scored']} frames scored"
        status = DiagnosticStatus(
            level=level,
            name=f"{self.get_name()}: maps",
            message=message,
            hardware_id=self.engine.adapter,
            values=[KeyValue(key=k, value=str(v)) for k, v in values.items()],
        )
        self.pub_diagnostics.publish(DiagnosticArray(header=self._header_now(), status=[status]))

    def _header_now(self):
        return Header(stamp=self.get_clock().now().to_msg())

    def close(self):
        self.worker.stop()
        self.worker.join(timeout=10)


def main(argv=None):
    # SIGINT/SIGTERM are handled here, not by rclpy (whose handler shuts the context down at once,
    # under the worker's feet): the loop ends, the worker stops, then the node and the context go
    rclpy.init(args=sys.argv if argv is None else argv, signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        node = TravproNode()
    except ConfigError as e:
        print(f"travpro_ros: {e}", file=sys.stderr)
        rclpy.try_shutdown()
        return EXIT_BAD_PARAMETER
    executor = MultiThreadedExecutor(num_threads=2)
    executor.add_node(node)
    try:
        while not stop.is_set() and node.exit_code is None:
            executor.spin_once(timeout_sec=0.1)
    except ExternalShutdownException:
        pass
    finally:
        node.close()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    if node.exit_code is None:
        node.get_logger().info("stopped")
    return node.exit_code or 0
