"""The costmap of a bag: intrinsics from the camera's CameraInfo and the extrinsic from /tf_static
(written here by the reference writer, mcap-ros2-support) replace a deliberately wrong camera
file's, giving bit for bit the costmap `score --camera` gives the same pixels as a PNG with a camera
file holding the right numbers; the OccupancyGrid in --mcap-out read back field by field by the
reference reader; a malformed CameraInfo is an error naming its topic and log time, before anything
is written."""

import os
import struct
import subprocess
import zlib
from pathlib import Path

import numpy as np
from mcap_ros2.reader import read_ros2_messages
from mcap_ros2.writer import Writer

ROOT = Path(__file__).resolve().parents[2]
BIN = os.environ.get("TRAVPRO_BIN", str(ROOT / "target" / "release" / "travpro"))

SEP = "=" * 80 + "\n"
TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
IMAGE = (
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
    "uint32 step\nuint8[] data\n" + SEP + HEADER + SEP + TIME
)
CAMERA_INFO = (
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
    "float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n"
    "sensor_msgs/RegionOfInterest roi\n" + SEP + HEADER + SEP + TIME + SEP
    + "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\n"
    "uint32 width\nbool do_rectify\n"
)
TF = (
    "geometry_msgs/TransformStamped[] transforms\n" + SEP
    + "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\n"
    "geometry_msgs/Transform transform\n" + SEP + HEADER + SEP + TIME + SEP
    + "MSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\n"
    "geometry_msgs/Quaternion rotation\n" + SEP + "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\n"
    "float64 z\n" + SEP + "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
)

K = [900.0, 0.0, 640.0, 0.0, 900.0, 360.0, 0.0, 0.0, 1.0]
D = [-0.1, 0.01, 0.0, 0.0, 0.0]
Q = [-0.5792, 0.5792, -0.4056, 0.4056]  # forward, 20° down
T = [0.3, 0.0, 1.2]
W, H = 320, 180
STAMP = (1_700_000_100, 250_000_000)
T0 = 1_700_000_000 * 10**9

CAMERA = """base_frame = "base_link"
width = {w}
height = {h}
k = {k}
distortion_model = "{model}"
d = {d}
translation = {t}
rotation = {q}

[grid]
resolution = 0.1
x = [0.0, 12.0]
y = [-6.0, 6.0]
ground_z = 0.0
max_range = 15.0

[cost]
nonground = 0.5
scale = [-2.0, 2.0]
"""


def camera_file(path, w, h, k, model, d, t, q):
    path.write_text(CAMERA.format(w=w, h=h, k=k, model=model, d=d, t=t, q=q))
    return path


def picture():
    y, x = np.mgrid[0:H, 0:W]
    img = np.stack([x % 256, (y * 3) % 256, ((x + y) * 2) % 256], axis=-1).astype(np.uint8)
    img[120:, :, 1] = 170  # a green foreground
    img[60:90, 100:160] = [200, 40, 40]
    return img


def write_png(path, rgb):
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(rgb.shape[0]))

    def chunk(kind, data):
        c = struct.pack(">I", len(data)) + kind + data
        return c + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", rgb.shape[1], rgb.shape[0], 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def header(frame, stamp=(0, 0)):
    return {"stamp": {"sec": stamp[0], "nanosec": stamp[1]}, "frame_id": frame}


def write_bag(path, d=D):
    img = picture()
    with open(path, "wb") as f:
        w = Writer(f)
        image = w.register_msgdef("sensor_msgs/msg/Image", IMAGE)
        info = w.register_msgdef("sensor_msgs/msg/CameraInfo", CAMERA_INFO)
        tf = w.register_msgdef("tf2_msgs/msg/TFMessage", TF)
        # base_link → cam_mount (translation) → cam_optical (rotation): the file's pose in two hops
        transforms = [
            {
                "header": header("base_link"),
                "child_frame_id": "cam_mount",
                "transform": {
                    "translation": dict(zip("xyz", T)),
                    "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                },
            },
            {
                "header": header("cam_mount"),
                "child_frame_id": "cam_optical",
                "transform": {"translation": {"x": 0.0, "y": 0.0, "z": 0.0}, "rotation": dict(zip("xyzw", Q))},
            },
        ]
        w.write_message("/tf_static", tf, {"transforms": transforms}, log_time=T0, publish_time=T0)
        ci = {
            "header": header("cam_optical", STAMP),
            "height": 720,
            "width": 1280,
            "distortion_model": "plumb_bob",
            "d": d,
            "k": K,
            "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
            "p": [900.0, 0, 640.0, 0, 0, 900.0, 360.0, 0, 0, 0, 1.0, 0],
            "binning_x": 0,
            "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
        }
        w.write_message("/cam/camera_info", info, ci, log_time=T0 + 10**8, publish_time=T0 + 10**8)
        msg = {
            "header": header("cam_optical", STAMP),
            "height": H,
            "width": W,
            "encoding": "rgb8",
            "is_bigendian": 0,
            "step": W * 3,
            "data": img.tobytes(),
        }
        w.write_message("/cam/image_raw", image, msg, log_time=T0 + 2 * 10**8, publish_time=T0 + 2 * 10**8)
        w.finish()
    return img


def run(*args):
    return subprocess.run([BIN, *map(str, args)], capture_output=True, text=True, check=False)


def test_bag_geometry_gives_the_files_costmap_and_reads_back(tmp_path):
    img = write_bag(tmp_path / "drive.mcap")
    write_png(tmp_path / "frame.png", img)
    right = camera_file(tmp_path / "right.toml", 1280, 720, K, "plumb_bob", D, T, Q)
    # wrong everywhere the bag speaks: intrinsics and pose
    wrong = camera_file(
        tmp_path / "wrong.toml", 640, 480, [500.0, 0, 320.0, 0, 500.0, 240.0, 0, 0, 1.0], "none", [], [0.0, 0.0, 2.5], [0.0, 0.0, 0.0, 1.0]
    )
    save = "preference,nonground,bev,costmap"
    r = run("score", "-q", "--batch", "1", "--camera", right, "--save", save, "-o", tmp_path / "png", tmp_path / "frame.png")
    assert r.returncode == 0, r.stderr
    out, bag_out = tmp_path / "bag", tmp_path / "maps.mcap"
    r = run("score", "-q", "--batch", "1", "--camera", wrong, "--save", save, "-o", out, "--mcap-out", bag_out, tmp_path / "drive.mcap")
    assert r.returncode == 0, r.stderr
    assert "/cam/image_raw: intrinsics from /cam/camera_info (CameraInfo), extrinsic from /tf_static (base_link → cam_optical)" in r.stdout, r.stdout
    stamp_ns = STAMP[0] * 10**9 + STAMP[1]
    stem = out / "drive" / "_cam_image_raw" / str(stamp_ns)
    # the maps of the same pixels are the same, so the costmaps must be
    assert np.array_equal(np.load(f"{stem}.preference.npy"), np.load(tmp_path / "png" / "frame.preference.npy"))
    cost = np.load(f"{stem}.costmap.npy")
    assert np.array_equal(cost, np.load(tmp_path / "png" / "frame.costmap.npy"))
    for kind in ["bev.preference", "bev.nonground"]:
        assert np.array_equal(np.load(f"{stem}.{kind}.npy"), np.load(tmp_path / "png" / f"frame.{kind}.npy"), equal_nan=True)
    assert (cost == -1).any() and (cost >= 1).any()

    grids = [m for m in read_ros2_messages(str(bag_out)) if m.channel.topic == "/cam/image_raw/travpro/costmap"]
    assert len(grids) == 1
    m = grids[0]
    assert m.schema.name == "nav_msgs/msg/OccupancyGrid" and m.channel.message_encoding == "cdr"
    g = m.ros_msg
    assert (g.header.stamp.sec, g.header.stamp.nanosec) == STAMP
    assert g.header.frame_id == "base_link"
    assert (g.info.map_load_time.sec, g.info.map_load_time.nanosec) == STAMP
    assert np.float32(g.info.resolution) == np.float32(0.1)
    assert (g.info.width, g.info.height) == (120, 120)
    o = g.info.origin
    assert (o.position.x, o.position.y, o.position.z) == (0.0, -6.0, 0.0)
    assert (o.orientation.x, o.orientation.y, o.orientation.z, o.orientation.w) == (0.0, 0.0, 0.0, 1.0)
    data = np.array(g.data, dtype=np.int64).astype(np.int8)
    assert np.array_equal(data.reshape(120, 120), cost)
    assert m.log_time_ns == T0 + 2 * 10**8


def test_a_malformed_camera_info_is_named_and_nothing_is_written(tmp_path):
    write_bag(tmp_path / "drive.mcap", d=[-0.1, 0.01, 0.0])
    cam = camera_file(tmp_path / "cam.toml", 1280, 720, K, "plumb_bob", D, T, Q)
    out = tmp_path / "out"
    r = run("score", "-q", "--camera", cam, "--save", "costmap", "-o", out, tmp_path / "drive.mcap")
    assert r.returncode == 2, r.stderr
    assert "/cam/camera_info CameraInfo at log time 1700000000100000000 ns" in r.stderr, r.stderr
    assert "needs 5 coefficients" in r.stderr, r.stderr
    assert not out.exists() or not any(out.rglob("*"))
