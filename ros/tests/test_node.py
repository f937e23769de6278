"""The travpro ROS 2 node as a process over Fast DDS: its maps against `travpro score --batch 1`'s
files bit for bit, headers carried over, overload without a backlog, bad frames and parameters,
run-time site switches, a lost device and SIGINT."""

import io
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from PIL import Image as PILImage

from conftest import (
    CAMERA,
    ROOT,
    H,
    W,
    assert_clean_exit,
    cli,
    compressed_image,
    diag_values,
    index_of,
    raw_image,
    read_npy,
    smooth,
    write_png,
    write_safetensors,
)

# frames by name: (seed, how the test sends them)
RAW = ["rgb8", "bgr8", "rgba8_padded", "bgra8", "mono8"]


def jpeg_bytes(rgb):
    buf = io.BytesIO()
    PILImage.fromarray(rgb).save(buf, format="JPEG", quality=85)
    return buf.getvalue()


@pytest.fixture(scope="module")
def refs(tmp_path_factory):
    """Each test frame's RGB pixels written as the file the CLI scores (PNG; the JPEG's own bytes),
    and the CLI's maps and overlay of it: {name: (pixels, pi, d, overlay png bytes)}."""
    d = tmp_path_factory.mktemp("refs")
    inp, out = d / "in", d / "out"
    inp.mkdir()
    frames = {}
    for k, name in enumerate(RAW):
        rgb = smooth(H, W, 10 + k)
        if name == "mono8":
            rgb = np.repeat(rgb[..., 1:2], 3, axis=2)
        write_png(inp / f"{name}.png", rgb)
        frames[name] = rgb
    jpeg = jpeg_bytes(smooth(H, W, 20))
    (inp / "jpeg.jpg").write_bytes(jpeg)
    frames["jpeg"] = jpeg
    write_png(inp / "png.png", smooth(H, W, 21))
    frames["png"] = (inp / "png.png").read_bytes()
    cli("score", inp, "-o", out, "--save", "preference,nonground,png,features", "--batch", "1", "-q")
    r = {
        n: (
            px,
            read_npy(out / f"{n}.nonground.npy"),
            read_npy(out / f"{n}.preference.npy"),
            (out / f"{n}.png").read_bytes(),
        )
        for n, px in frames.items()
    }
    r["_dir"] = d
    r["_channels"] = np.load(out / "rgb8.features.npy").shape[-1]
    return r


def raw_message(i, name, rgb):
    """Frame i as the ROS image of encoding `name` with the pixels `rgb`."""
    if name == "rgb8":
        return raw_image(i, rgb, "rgb8")
    if name == "bgr8":
        return raw_image(i, np.ascontiguousarray(rgb[..., ::-1]), "bgr8")
    alpha = np.full(rgb.shape[:2] + (1,), 99, np.uint8)
    if name == "rgba8_padded":
        return raw_image(i, np.concatenate([rgb, alpha], axis=2), "rgba8", step=W * 4 + 12)
    if name == "bgra8":
        return raw_image(i, np.concatenate([rgb[..., ::-1], alpha], axis=2), "bgra8")
    return raw_image(i, np.ascontiguousarray(rgb[..., 0]), "mono8", step=W + 3)


def same(got, pi, d):
    assert got[0].tobytes() == pi.tobytes() and got[1].tobytes() == d.tobytes()


def test_maps_and_overlay_equal_cli(ros, refs):
    node = ros.start({"overlay": "true"})
    for i, name in enumerate(RAW):
        rgb, pi, d, _ = refs[name]
        same(ros.probe.score(raw_message(i, name, rgb)), pi, d)
    # the overlay of frame 0 (rgb8), as `score --save png` wrote it
    assert ros.probe.wait(lambda: any(index_of(m.header.stamp) == 0 for _, m in ros.probe.got["/travpro/overlay"]), 5)
    ov = next(m for _, m in ros.probe.got["/travpro/overlay"] if index_of(m.header.stamp) == 0)
    assert ov.format == "png" and ov.header.frame_id == "cam_optical_frame"
    assert bytes(ov.data) == refs["rgb8"][3]
    _, values = ros.probe.wait_diag(lambda s, v: int(v["frames scored"]) >= len(RAW))
    assert values["bad frames"] == "0" and float(values["latency p50 (ms)"]) > 0
    assert float(values["stamp age p50 (ms)"]) > 0
    # the node's share of the latency is what is left after its Engine time
    assert 0 < float(values["engine p50 (ms)"]) <= float(values["latency p50 (ms)"])
    assert float(values["node overhead p50 (ms)"]) >= 0
    assert_clean_exit(node)


def test_compressed_equal_cli_and_corrupt_jpeg_skipped(ros, refs):
    node = ros.start({"compressed": "true"}, topic=CAMERA + "/compressed")
    _, pi, d, _ = refs["jpeg"]
    same(ros.probe.score(compressed_image(0, refs["jpeg"][0], "jpeg")), pi, d)
    _, pi, d, _ = refs["png"]
    same(ros.probe.score(compressed_image(1, refs["png"][0], "png")), pi, d)
    ros.probe.cpub.publish(compressed_image(2, refs["jpeg"][0][:300], "jpeg"))  # truncated
    _, v = ros.probe.wait_diag(lambda s, v: v["bad frames (decode)"] != "0")
    assert v["bad frames (decode)"] == "1" and v["frames scored"] == "2"
    _, pi, d, _ = refs["jpeg"]
    same(ros.probe.score(compressed_image(3, refs["jpeg"][0], "jpeg")), pi, d)
    log = assert_clean_exit(node)
    assert log.count("bad frame (decode)") == 1, log


def test_bad_frames_skipped_counted_logged_once(ros, refs):
    node = ros.start()
    rgb, pi, d, _ = refs["rgb8"]
    good = raw_image(0, rgb, "rgb8")
    bad = {
        "encoding": raw_image(1, rgb, "yuv422"),
        "size": raw_image(2, rgb, "rgb8"),
        "step": raw_image(3, rgb, "rgb8", step=W * 3 - 1, data=bytes(good.data)),
        "data": raw_image(4, rgb, "rgb8", data=bytes(good.data)[:-1]),
    }
    bad["size"].width = 0
    sent = dict.fromkeys(bad, 0)
    i = 10
    for kind, msg in bad.items():
        for _ in range(2):  # twice: logged once, counted twice
            deadline = time.monotonic() + 10
            want = sent[kind] + 1
            while time.monotonic() < deadline:
                ros.probe.pub.publish(msg)
                sent[kind] += 1
                if ros.probe.wait(lambda k=kind, w=want: _bad_count(ros, k) >= w, 1.5):
                    break
        # the node goes on: the next good frame is scored
        good.header.stamp.sec = 1_000 + i
        same(ros.probe.score(good), pi, d)
        i += 1
    _, v = ros.probe.wait_diag(lambda s, v: int(v["frames scored"]) >= len(bad))
    for kind in bad:
        assert 2 <= int(v[f"bad frames ({kind})"]) <= sent[kind], (kind, v, sent)
    assert int(v["bad frames"]) == sum(int(v[f"bad frames ({k})"]) for k in bad)
    status, _ = diag_values(ros.probe.last_diagnostics())
    assert status.level == DiagnosticStatus.WARN
    log = assert_clean_exit(node)
    for kind in bad:
        assert log.count(f"bad frame ({kind})") == 1, (kind, log)
    assert "step 959 is shorter than a row of 320 rgb8 pixels (960 bytes)" in log


def _bad_count(ros, kind):
    d = ros.probe.last_diagnostics()
    return int(diag_values(d)[1][f"bad frames ({kind})"]) if d is not None else 0


def test_overload_drops_old_frames(ros, refs):
    """200 frames at 50 Hz to a node that scores a few per second: every frame is either scored or
    counted as dropped, the maps come in frame order and end with one of the last frames sent
    (no backlog: nothing arrives from older frames after the burst), and the node's memory stays
    flat after the warm-up."""
    node = ros.start()
    rgb, pi, d, _ = refs["rgb8"]
    # warm-up: both stream slots' buffers exist
    for i in range(2):
        same(ros.probe.score(raw_image(i, rgb, "rgb8")), pi, d)
    rng = np.random.default_rng(0)
    msgs = [raw_image(10 + k, rng.integers(0, 256, (H, W, 3), dtype=np.uint8), "rgb8") for k in range(200)]
    base = node.rss_kib()
    rss = [base]
    t0 = time.monotonic()
    for k, m in enumerate(msgs):
        time.sleep(max(0.0, t0 + k / 50 - time.monotonic()))
        ros.probe.pub.publish(m)
        if k % 10 == 0:
            rss.append(node.rss_kib())
    burst = time.monotonic() - t0
    t_last = time.monotonic()
    # quiet: no map for 3 s
    ros.probe.wait(lambda: time.monotonic() - ros.probe.got["/travpro/preference"][-1][0] > 3, 30)
    rss.append(node.rss_kib())
    got = [(t, index_of(m.header.stamp)) for t, m in ros.probe.got["/travpro/preference"]]
    burst_maps = [(t, i) for t, i in got if i >= 10]
    idx = [i for _, i in burst_maps]
    assert idx == sorted(set(idx)), "maps out of frame order or repeated"
    assert idx[-1] >= 10 + 197, f"the last maps are of frame {idx[-1] - 10} of 200"
    late = [i - 10 for t, i in burst_maps if t > t_last + 0.5]
    assert len(late) <= 2, f"maps of {late} arrived more than 0.5 s after the last frame: a backlog"
    _, v = ros.probe.wait_diag(lambda s, v: int(v["frames scored"]) == 2 + len(idx))
    n_in, scored, dropped = int(v["frames in"]), int(v["frames scored"]), int(v["frames dropped"])
    assert scored + dropped == n_in, v
    # frames the middleware replaced in the node's depth-1 reader before a callback ran never
    # reach the node: not "in", not "dropped" (that counts the node's own slot)
    assert 2 + 100 <= n_in <= 2 + 200, v
    assert dropped >= 100 and scored < 100, v
    growth = (max(rss) - base) / 1024
    print(
        f"\noverload: 200 frames in {burst:.2f} s; node received {n_in - 2}, scored {scored - 2}, "
        f"dropped {dropped}; last maps of frame {idx[-1] - 10}; RSS {base / 1024:.1f} MiB, "
        f"max growth {growth:.1f} MiB (the frames sent are {200 * H * W * 3 / 2**20:.1f} MiB); "
        f"latency p50 {v['latency p50 (ms)']} ms"
    )
    assert growth < 16, f"RSS grew by {growth:.1f} MiB: {rss}"

    # SIGINT while frames stream in and the worker is busy: a clean exit
    stop = threading.Event()

    def stream():
        k = 0
        while not stop.is_set():
            ros.probe.pub.publish(msgs[k % 200])
            k += 1
            time.sleep(0.02)

    t = threading.Thread(target=stream)
    t.start()
    time.sleep(1.0)
    try:
        assert_clean_exit(node)
    finally:
        stop.set()
        t.join()


CAMERA_FILE = """base_frame = "base_link"
width = 1280
height = 720
k = [{f}, 0.0, 640.0, 0.0, {f}, 360.0, 0.0, 0.0, 1.0]
distortion_model = "{model}"
d = [{d}]
translation = [0.3, 0.0, 1.2]
rotation = [-0.5792, 0.5792, -0.4056, 0.4056]
rectified = false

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


def camera_info(f, model, d):
    from sensor_msgs.msg import CameraInfo

    return CameraInfo(
        width=1280,
        height=720,
        distortion_model=model,
        d=list(d),
        k=[f, 0.0, 640.0, 0.0, f, 360.0, 0.0, 0.0, 1.0],
        p=[f, 0.0, 640.0, 0.0, 0.0, f, 360.0, 0.0, 0.0, 0.0, 1.0, 0.0],
    )


def test_costmap_equals_cli_with_the_file_then_with_camera_info(ros, refs, tmp_path):
    """Before camera_info arrives the node projects with the camera file's intrinsics (file A: a
    700 px pinhole); after, with the message's (plumb_bob, 900 px), which `score --camera` reads
    from file B holding the same numbers."""
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text(CAMERA_FILE.format(f=700.0, model="none", d=""))
    d_b = [-0.1, 0.01, 0.0, 0.0, 0.0]
    b.write_text(CAMERA_FILE.format(f=900.0, model="plumb_bob", d=", ".join(map(str, d_b))))
    png = refs["_dir"] / "in" / "rgb8.png"
    want = {}
    for name, cam in (("a", a), ("b", b)):
        out = tmp_path / f"cli-{name}"
        cli("score", "--camera", cam, "--save", "costmap", "--batch", "1", "-o", out, "-q", png)
        want[name] = np.load(out / "rgb8.costmap.npy")
        assert want[name].dtype == np.int8 and want[name].shape == (120, 120)
    assert not np.array_equal(want["a"], want["b"])
    rgb, pi, d, _ = refs["rgb8"]
    node = ros.start({"camera": a}, remap={"camera_info": "/cam/camera_info"})

    def costmap(i):
        same(ros.probe.score(raw_image(i, rgb, "rgb8")), pi, d)
        g = ros.probe.costmap_of(i)
        assert g is not None, f"no costmap for frame {i}"
        # its info, from the camera file's numbers
        assert g.header.frame_id == "base_link" and (g.header.stamp.sec, g.header.stamp.nanosec) == (
            1_000 + i,
            1_000 * i + 7,
        )
        assert (g.info.width, g.info.height) == (120, 120) and g.info.resolution == np.float32(0.1)
        o = g.info.origin
        assert (o.position.x, o.position.y, o.position.z, o.orientation.w) == (0.0, -6.0, 0.0, 1.0)
        return np.array(g.data, dtype=np.int8).reshape(g.info.height, g.info.width)

    assert np.array_equal(costmap(0), want["a"])
    info = camera_info(900.0, "plumb_bob", d_b)
    for i in range(1, 11):  # best effort: camera_info again until the node has it
        ros.probe.info_pub.publish(info)
        got = costmap(i)
        if np.array_equal(got, want["b"]):
            break
        assert np.array_equal(got, want["a"])
    else:
        raise AssertionError("the node never used camera_info")
    assert np.array_equal(costmap(20), want["b"])
    assert_clean_exit(node)


def set_site(probe, path):
    """The node's site parameter through its set_parameters service: (successful, reason)."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    client = probe.node.create_client(SetParameters, "/travpro/set_parameters")
    assert client.wait_for_service(timeout_sec=10)
    req = SetParameters.Request(parameters=[Parameter("site", Parameter.Type.STRING, str(path)).to_parameter_msg()])
    fut = client.call_async(req)
    end = time.monotonic() + 30
    while not fut.done() and time.monotonic() < end:
        time.sleep(0.02)
    assert fut.done(), "set_parameters timed out"
    probe.node.destroy_client(client)
    (res,) = fut.result().results
    return res.successful, res.reason


def test_site_set_at_run_time(ros, refs, tmp_path):
    rng = np.random.default_rng(3)
    c = refs["_channels"]
    site = tmp_path / "site.safetensors"
    write_safetensors(site, {"residual.weight": rng.normal(size=(1, c)).astype(np.float32), "residual.bias": [0.25]})
    bad = tmp_path / "bad.safetensors"
    write_safetensors(bad, {"residual.weight": np.zeros((1, 3), np.float32), "residual.bias": [0.0]})
    out = tmp_path / "adapted"
    cli(
        "score",
        refs["_dir"] / "in" / "rgb8.png",
        "-o",
        out,
        "--save",
        "preference,nonground",
        "--adapter",
        site,
        "--batch",
        "1",
        "-q",
    )
    adapted = read_npy(out / "rgb8.preference.npy"), read_npy(out / "rgb8.nonground.npy")
    rgb, pi, d, _ = refs["rgb8"]
    node = ros.start({"stream": "false"})
    same(ros.probe.score(raw_image(0, rgb, "rgb8")), pi, d)
    assert set_site(ros.probe, site) == (True, "")
    got = ros.probe.score(raw_image(1, rgb, "rgb8"))
    assert got[1].tobytes() == adapted[0].tobytes() and got[0].tobytes() == adapted[1].tobytes()
    assert got[1].tobytes() != d.tobytes()
    ok, reason = set_site(ros.probe, bad)
    assert not ok and "expected [1," in reason, reason
    ok, reason = set_site(ros.probe, tmp_path / "missing.safetensors")
    assert not ok and "missing.safetensors" in reason, reason
    # the old site is kept
    got = ros.probe.score(raw_image(2, rgb, "rgb8"))
    assert got[1].tobytes() == adapted[0].tobytes()
    _, v = ros.probe.wait_diag(lambda s, v: v["frames scored"] == "3")
    assert v["site"] == str(site) and v["stream"] == "false"
    # back to no site
    assert set_site(ros.probe, "") == (True, "")
    same(ros.probe.score(raw_image(3, rgb, "rgb8")), pi, d)
    # the studio re-fits the site into the same file: set again, the new adapter is used
    refit = tmp_path / "refit.safetensors"
    write_safetensors(refit, {"residual.weight": rng.normal(size=(1, c)).astype(np.float32), "residual.bias": [-0.5]})
    out2 = tmp_path / "refit-out"
    cli(
        "score",
        refs["_dir"] / "in" / "rgb8.png",
        "-o",
        out2,
        "--save",
        "preference",
        "--adapter",
        refit,
        "--batch",
        "1",
        "-q",
    )
    site.write_bytes(refit.read_bytes())
    st = site.stat()
    os.utime(site, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))  # a later mtime, whatever the clock's grain
    assert set_site(ros.probe, site) == (True, "")
    got = ros.probe.score(raw_image(4, rgb, "rgb8"))
    assert got[1].tobytes() == read_npy(out2 / "rgb8.preference.npy").tobytes()
    log = assert_clean_exit(node)
    assert "refused" in log and str(bad) in log


@pytest.mark.parametrize(
    "params, message",
    [
        (["precision:=f8"], "parameter precision: must be one of f32, f16, auto, not 'f8'"),
        (["model:=/no/such/model.safetensors"], "parameter model: /no/such/model.safetensors: no such file"),
        (["model:=GARBAGE"], "parameter model: "),
        (["site:=BADSITE"], "parameter site: "),
        (["gpu:=abc"], "parameter gpu: "),
        (["gpu:=99"], "parameter gpu: "),
        (["camera:=/no/camera.toml"], "parameter camera: /no/camera.toml: no such file"),
        (["camera:=BADCAMERA"], "parameter camera: "),
    ],
)
def test_bad_parameter_exits_2_with_its_message(ros, params, message, tmp_path):
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"not a model")
    badcamera = tmp_path / "camera.toml"
    badcamera.write_text(CAMERA_FILE.format(f=900.0, model="none", d="") + "colour = 1\n")
    badsite = tmp_path / "site.safetensors"
    write_safetensors(badsite, {"residual.weight": np.zeros((1, 3), np.float32), "residual.bias": [0.0]})
    args = [sys.executable, "-m", "travpro_ros", "--ros-args"]
    for p in params:
        p = p.replace("GARBAGE", str(garbage)).replace("BADSITE", str(badsite)).replace("BADCAMERA", str(badcamera))
        args += ["-p", p]
    r = subprocess.run(args, env=ros.env, capture_output=True, text=True, timeout=60, cwd=ROOT)
    out = r.stdout + r.stderr
    assert r.returncode == 2, out
    assert message in out and "Traceback" not in out, out


def test_device_lost_exits_1_and_reports_it(ros, refs):
    # the device is destroyed before the third GPU submit (the library's test hook)
    node = ros.start(extra_env={"TRAVPRO_TEST_LOSE_DEVICE": "3"})
    rgb, pi, d, _ = refs["rgb8"]
    same(ros.probe.score(raw_image(0, rgb, "rgb8")), pi, d)
    end = time.monotonic() + 30
    i = 1
    while node.proc.poll() is None and time.monotonic() < end:
        ros.probe.pub.publish(raw_image(i, rgb, "rgb8"))
        i += 1
        time.sleep(0.2)
    assert node.proc.wait(10) == 1, node.log()
    log = node.log()
    assert "GPU device lost" in log and "Traceback" not in log, log
    assert ros.probe.wait(
        lambda: any(diag_values(m)[0].level == DiagnosticStatus.ERROR for _, m in ros.probe.got["/diagnostics"]), 5
    )
    status = next(
        diag_values(m)[0] for _, m in ros.probe.got["/diagnostics"] if diag_values(m)[0].level == DiagnosticStatus.ERROR
    )
    assert "GPU device lost" in status.message
