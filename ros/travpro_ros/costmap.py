"""`~/costmap`: a frame's maps on the ground grid of the camera file, as nav_msgs/OccupancyGrid.

The projection is the library's (travpro.Projection, what `travpro score --camera` runs). Its pose,
grid and cost rule are the camera file's; its intrinsics are the latest `camera_info` message's
once one has arrived, else the file's. It is rebuilt only when the frame size or the intrinsics
change (per frame it is a gather).
"""

import array
import threading

import travpro


def info_key(info):
    """What of a CameraInfo the projection depends on, hashable."""
    return (
        info.width,
        info.height,
        info.distortion_model,
        tuple(float(v) for v in info.d),
        tuple(float(v) for v in info.k),
        tuple(float(v) for v in info.p),
    )


class Costmap:
    def __init__(self, camera_path, warn):
        self.path = camera_path
        self._warn = warn  # warn(message): the node's logger
        self._lock = threading.Lock()
        self._info = None
        self._key = None
        self._projection = None

    def check(self):
        """Reads and checks the camera file (TravproError with the reason)."""
        travpro.Projection(self.path, (640, 480))

    def set_info(self, msg):
        """The camera's latest CameraInfo (from the subscription's thread)."""
        with self._lock:
            self._info = msg

    def projection(self, width, height):
        with self._lock:
            info = self._info
        key = (width, height, None if info is None else info_key(info))
        if key != self._key:
            self._projection = self._build(width, height, info)
            self._key = key
            if self._projection.warning:
                self._warn(f"costmap for frames of {width}×{height}: {self._projection.warning}")
        return self._projection

    def _build(self, width, height, info):
        if info is not None:
            try:
                return travpro.Projection(self.path, (width, height), camera_info=info)
            except (travpro.TravproError, TypeError, ValueError) as e:
                # e.g. an uncalibrated camera's all-zero K: said once per message content
                self._warn(f"camera_info refused, the camera file's intrinsics used instead: {e}")
        return travpro.Projection(self.path, (width, height))

    def grid(self, header, width, height, pi, d):
        """The OccupancyGrid of a frame's maps: stamped as the image, in the file's base_frame."""
        from nav_msgs.msg import OccupancyGrid

        p = self.projection(width, height)
        _, _, cost = p.apply(pi, d)
        g = OccupancyGrid()
        g.header.stamp = header.stamp
        g.header.frame_id = p.base_frame
        g.info.map_load_time = header.stamp
        g.info.resolution = float(p.resolution)
        g.info.height, g.info.width = p.shape  # rows are y, columns x; row 0 at y_min
        g.info.origin.position.x, g.info.origin.position.y, g.info.origin.position.z = p.origin
        g.info.origin.orientation.w = 1.0
        g.data = array.array("b", cost.tobytes())
        return g
