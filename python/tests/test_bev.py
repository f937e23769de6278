"""The ground projection (`travpro.Projection`, `score --camera`) against OpenCV: every cell's pixel
equals cv2.projectPoints / cv2.fisheye.projectPoints, unknown exactly where OpenCV's point falls
behind the camera, beyond the range or off the frame; scenes ray-cast through OpenCV's inverse
(undistortPoints) come back onto the ground as their layout; the CLI, Python and the cost rule
(numpy) agree bit for bit."""

import math

import cv2
import numpy as np
import pytest

import travpro
from conftest import cli, write_png

# (name, calibration size, K, D)
CAMERAS = {
    "none": ((1280, 720), (900.0, 910.0, 640.5, 359.0), []),
    "plumb_bob": ((1280, 720), (900.0, 880.0, 630.0, 370.0), [-0.1, 0.01, 0.001, -0.002, 0.0005]),
    "rational_polynomial": (
        (1280, 720),
        (700.0, 710.0, 650.0, 355.0),
        [0.2, -0.05, 0.001, 0.0015, 0.002, 0.25, -0.04, 0.003],
    ),
    "equidistant": ((800, 800), (280.0, 281.0, 401.0, 398.0), [0.05, -0.01, 0.002, -0.0004]),
}


def quaternion(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return [*(axis * math.sin(angle / 2)), math.cos(angle / 2)]


def rotation_of(q):
    """The rotation matrix of quaternion x y z w, through OpenCV's Rodrigues (axis-angle)."""
    x, y, z, w = q
    angle = 2 * math.acos(max(-1.0, min(1.0, w)))
    s = math.sin(angle / 2)
    axis = np.array([x, y, z]) / s if s > 1e-12 else np.array([1.0, 0.0, 0.0])
    r, _ = cv2.Rodrigues(axis * angle)
    return r


def looking_forward(pitch_down, yaw=0.0):
    """The optical frame (z forward, x right, y down) of a camera looking along base x, pitched
    down and yawed left by the given angles, as a quaternion x y z w."""
    base_from_optical = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    pitch, _ = cv2.Rodrigues(np.array([0.0, pitch_down, 0.0]))
    yaw_r, _ = cv2.Rodrigues(np.array([0.0, 0.0, yaw]))
    r = yaw_r @ pitch @ base_from_optical
    # matrix → quaternion (Shepperd), checked against Rodrigues below
    w = math.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    if w > 1e-6:
        q = [(r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w), w]
    else:
        x = math.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2
        q = [x, (r[0, 1] + r[1, 0]) / (4 * x), (r[0, 2] + r[2, 0]) / (4 * x), (r[2, 1] - r[1, 2]) / (4 * x)]
    assert np.allclose(rotation_of(q), r, atol=1e-9)
    return q


def write_camera(path, model, translation, rotation, grid, cost=(0.5, "[-2.0, 2.0]"), rectified=False):
    (w, h), (fx, fy, cx, cy), d = CAMERAS[model]
    (res, x, y, z, max_range) = grid
    path.write_text(
        f"""base_frame = "base_link"
width = {w}
height = {h}
k = [{fx!r}, 0.0, {cx!r}, 0.0, {fy!r}, {cy!r}, 0.0, 0.0, 1.0]
distortion_model = "{model}"
d = [{", ".join(repr(float(v)) for v in d)}]
translation = [{", ".join(repr(float(v)) for v in translation)}]
rotation = [{", ".join(repr(float(v)) for v in rotation)}]
rectified = {"true" if rectified else "false"}

[grid]
resolution = {res!r}
x = [{x[0]!r}, {x[1]!r}]
y = [{y[0]!r}, {y[1]!r}]
ground_z = {z!r}
max_range = {max_range!r}

[cost]
nonground = {cost[0]!r}
scale = {cost[1]}
"""
    )
    return path


def cell_centres(grid):
    res, x, y, z, _ = grid
    cols = math.ceil((x[1] - x[0]) / res - 1e-9)
    rows = math.ceil((y[1] - y[0]) / res - 1e-9)
    cx = x[0] + (np.arange(cols) + 0.5) * res
    cy = y[0] + (np.arange(rows) + 0.5) * res
    yy, xx = np.meshgrid(cy, cx, indexing="ij")
    return np.stack([xx, yy, np.full_like(xx, z)], axis=-1)  # [rows, cols, 3]: row r is y


def opencv_pixels(model, translation, rotation, grid, frame):
    """Each cell's (u', v') in a frame of `frame` = (W, H) pixels by OpenCV, NaN where unseen."""
    (cw, ch), (fx, fy, cx, cy), d = CAMERAS[model]
    pts = cell_centres(grid)
    rows, cols, _ = pts.shape
    r = rotation_of(rotation)
    t = np.asarray(translation, float)
    # world (base) → camera: X_c = Rᵀ (X_b − t)
    rvec, _ = cv2.Rodrigues(r.T)
    tvec = -r.T @ t
    k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], float)
    obj = pts.reshape(-1, 1, 3).astype(np.float64)
    if model == "equidistant":
        uv, _ = cv2.fisheye.projectPoints(obj, rvec, tvec, k, np.array(d, float))
    else:
        uv, _ = cv2.projectPoints(obj, rvec, tvec, k, np.array(d, float) if d else None)
    uv = uv.reshape(rows, cols, 2)
    cam = (pts.reshape(-1, 3) - t) @ r  # rows are Rᵀ (p − t)
    z = cam[:, 2].reshape(rows, cols)
    rng = np.linalg.norm(cam, axis=1).reshape(rows, cols)
    w, h = frame
    u = (uv[..., 0] + 0.5) * (w / cw) - 0.5
    v = (uv[..., 1] + 0.5) * (h / ch) - 0.5
    seen = (z > 0) & (rng <= grid[4]) & (u + 0.5 >= 0) & (u + 0.5 < w) & (v + 0.5 >= 0) & (v + 0.5 < h)
    out = np.stack([u, v], axis=-1)
    out[~seen] = np.nan
    # cells within 1e-6 px of the frame's edge could go either way: tell the caller
    edge = (np.minimum.reduce([np.abs(u + 0.5), np.abs(u + 0.5 - w), np.abs(v + 0.5), np.abs(v + 0.5 - h)]) < 1e-6) | (
        np.abs(rng - grid[4]) < 1e-9
    )
    return out, edge


@pytest.mark.parametrize("model", list(CAMERAS))
def test_projection_equals_opencv_on_random_cameras(model, tmp_path):
    rng = np.random.default_rng(sum(map(ord, model)))
    checked = 0
    for trial in range(4):
        translation = [rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3), rng.uniform(0.6, 2.0)]
        pitch = rng.uniform(0.1, 0.6) if model != "equidistant" else rng.uniform(0.3, 1.2)
        rotation = looking_forward(pitch, rng.uniform(-0.4, 0.4))
        res = float(rng.choice([0.05, 0.1, 0.13]))
        x0, y0 = rng.uniform(-2, 1), rng.uniform(-7, -3)
        grid = (res, (x0, x0 + rng.uniform(6, 12)), (y0, y0 + rng.uniform(6, 12)), rng.uniform(-0.2, 0.2), 14.0)
        (cw, ch), _, _ = CAMERAS[model]
        frame = [(cw, ch), (cw // 2, ch // 2), (333, 517), (641, 199)][trial]
        cam = write_camera(tmp_path / f"{model}{trial}.toml", model, translation, rotation, grid)
        p = travpro.Projection(cam, frame)
        got = p.pixels()
        want, edge = opencv_pixels(model, translation, rotation, grid, frame)
        assert got.shape == want.shape
        seen_got, seen_want = ~np.isnan(got[..., 0]), ~np.isnan(want[..., 0])
        differ = (seen_got != seen_want) & ~edge
        assert not differ.any(), f"{model} trial {trial}: seen differs at {np.argwhere(differ)[:5]}"
        both = seen_got & seen_want
        assert both.sum() > 500, f"{model} trial {trial}: only {both.sum()} cells seen"
        err = np.abs(got[both].astype(np.float64) - want[both]).max()
        # (u', v') are kept as float32: 1e-3 px is 4 ulp at 2,000 px
        assert err <= 1e-3, f"{model} trial {trial}: max |Δ| {err} px"
        assert p.seen_cells == int(seen_got.sum())
        checked += int(both.sum())
    print(f"{model}: {checked} cells within 1e-3 px of OpenCV")


# a metric layout on the ground: stripes across x, one non-ground patch
STRIPES = [(0.0, 2.5, -1.0), (2.5, 5.0, 1.5), (5.0, 7.5, 0.5), (7.5, 100.0, -0.5)]
PATCH = ((3.0, 4.6), (0.4, 2.0))  # x, y extent: π = 1 there


def layout(x, y):
    """d and π of ground points (arrays)."""
    d = np.full(np.shape(x), np.nan)
    for lo, hi, v in STRIPES:
        d[(x >= lo) & (x < hi)] = v
    pi = ((x >= PATCH[0][0]) & (x < PATCH[0][1]) & (y >= PATCH[1][0]) & (y < PATCH[1][1])).astype(float)
    return d, pi


def render_maps(model, translation, rotation, frame, grid_shape):
    """π and d at a map grid of `grid_shape` for frames of `frame` pixels: each map cell's pixel
    (the upsample's convention, inverted) ray-cast through OpenCV's undistortion onto z = 0."""
    (cw, ch), (fx, fy, cx, cy), d = CAMERAS[model]
    gh, gw = grid_shape
    w, h = frame
    # map cell i sits where the overlay's bilinear reads it exactly: pixel (i + ½)·H/gh − ½
    v = (np.arange(gh) + 0.5) * h / gh - 0.5
    u = (np.arange(gw) + 0.5) * w / gw - 0.5
    vv, uu = np.meshgrid(v, u, indexing="ij")
    # frame → calibration pixels
    pu = (uu + 0.5) * cw / w - 0.5
    pv = (vv + 0.5) * ch / h - 0.5
    k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], float)
    src = np.stack([pu, pv], axis=-1).reshape(-1, 1, 2).astype(np.float64)
    if model == "equidistant":
        n = cv2.fisheye.undistortPoints(src, k, np.array(d, float))
    else:
        n = cv2.undistortPoints(src, k, np.array(d, float) if d else None)
    n = n.reshape(-1, 2)
    rays = np.concatenate([n, np.ones((len(n), 1))], axis=1) @ rotation_of(rotation).T
    t = np.asarray(translation, float)
    lam = -t[2] / rays[:, 2]
    hit = lam > 0
    gx = np.where(hit, t[0] + lam * rays[:, 0], np.nan)
    gy = np.where(hit, t[1] + lam * rays[:, 1], np.nan)
    dd, pi = layout(gx, gy)
    dd[~hit] = 3.0  # sky: never on the ground
    pi[~hit] = 1.0
    return pi.reshape(gh, gw).astype(np.float32), dd.reshape(gh, gw).astype(np.float32)


def bilinear_taps(uv, frame, grid_shape):
    """The four map cells the upsample's bilinear reads at each (u', v'), as flat indices."""
    (w, h), (gh, gw) = frame, grid_shape

    def src(a, n, size):
        s = np.maximum((a + 0.5) * n / size - 0.5, 0)
        i0 = np.minimum(np.floor(s).astype(int), n - 1)
        return i0, np.minimum(i0 + 1, n - 1)

    y0, y1 = src(uv[..., 1], gh, h)
    x0, x1 = src(uv[..., 0], gw, w)
    return np.stack([y0 * gw + x0, y0 * gw + x1, y1 * gw + x0, y1 * gw + x1], axis=-1)


@pytest.mark.parametrize(
    "model,translation,pitch,frame",
    [("plumb_bob", [0.3, 0.0, 1.2], 0.35, (640, 360)), ("equidistant", [0.2, 0.1, 1.0], 0.7, (400, 400))],
)
def test_rendered_scene_comes_back_as_its_layout(model, translation, pitch, frame, tmp_path):
    rotation = looking_forward(pitch)
    grid = (0.1, (0.0, 10.0), (-4.0, 4.0), 0.0, 12.0)
    cam = write_camera(tmp_path / "cam.toml", model, translation, rotation, grid, cost=(0.5, "[-1.0, 1.5]"))
    grid_shape = (frame[1] // 2, frame[0] // 2)  # fine maps: 2 px a cell
    pi, d = render_maps(model, translation, rotation, frame, grid_shape)
    bev_pi, bev_d, cost = travpro.Projection(cam, frame).apply(pi, d)
    uv, _ = opencv_pixels(model, translation, rotation, grid, frame)
    seen = ~np.isnan(uv[..., 0])
    # unknown exactly where OpenCV's camera does not see
    assert np.array_equal(np.isnan(bev_d), ~seen)
    assert np.array_equal(cost == -1, ~seen)
    # the cells whose footprint lies in one class, away from the map's own class edges
    res = grid[0]
    centres = cell_centres(grid)
    corners = [centres[..., :2] + np.array([sx, sy]) * res / 2 for sx in (-1, 1) for sy in (-1, 1)]
    d_c, pi_c = layout(centres[..., 0], centres[..., 1])
    one_class = np.ones(seen.shape, bool)
    for c in corners:
        dk, pk = layout(c[..., 0], c[..., 1])
        one_class &= (dk == d_c) & (pk == pi_c)
    taps = bilinear_taps(np.nan_to_num(uv), frame, grid_shape)
    taps_agree = (d.reshape(-1)[taps] == d.reshape(-1)[taps[..., :1]]).all(-1) & (
        pi.reshape(-1)[taps] == pi.reshape(-1)[taps[..., :1]]
    ).all(-1)
    interior = seen & one_class & taps_agree & (d.reshape(-1)[taps[..., 0]] == d_c)
    boundary = seen & ~interior
    assert interior.sum() > 0.7 * seen.sum(), f"{interior.sum()} interior of {seen.sum()} seen"
    assert np.array_equal(bev_d[interior], d_c[interior].astype(np.float32))
    assert np.array_equal(bev_pi[interior], pi_c[interior].astype(np.float32))
    # the cost of interior cells by the rule, in numpy
    want = np.where(pi_c >= 0.5, 100, 1 + np.floor(98 * np.clip((1.5 - d_c) / 2.5, 0, 1) + 0.5))
    assert np.array_equal(cost[interior], want[interior].astype(np.int8))
    # the patch is lethal and the stripes graded, as laid out
    assert (cost[interior & (pi_c == 1)] == 100).all() and (interior & (pi_c == 1)).sum() > 20
    print(f"{model}: {interior.sum()} interior cells equal the layout, {boundary.sum()} boundary cells excepted")


def numpy_cost(bev_pi, bev_d, nonground, lo, hi):
    t = np.clip((hi - bev_d.astype(np.float64)) / (hi - lo), 0, 1)
    c = np.where(bev_pi >= nonground, 100, 1 + np.floor(98 * t + 0.5))
    return np.where(np.isnan(bev_d), -1, c).astype(np.int8)


def test_cli_python_and_numpy_agree(tmp_path):
    rng = np.random.default_rng(7)
    img = rng.integers(0, 255, (360, 640, 3), dtype=np.uint8)
    img[200:, :, 1] = 180  # a greener bottom half: some variety in the maps
    write_png(tmp_path / "frame.png", img)
    grid = (0.1, (0.0, 12.0), (-6.0, 6.0), 0.0, 15.0)
    rotation = looking_forward(math.radians(20))
    for scale, lo_hi in [("[-2.0, 2.0]", (-2.0, 2.0)), ('"per-image"', None)]:
        cam = write_camera(tmp_path / "cam.toml", "plumb_bob", [0.3, 0.0, 1.2], rotation, grid, cost=(0.5, scale))
        out = tmp_path / f"out{lo_hi is None}"
        cli("score", "--camera", cam, "--save", "preference,nonground,bev,costmap", "-o", out, tmp_path / "frame.png")
        pi, d = np.load(out / "frame.nonground.npy"), np.load(out / "frame.preference.npy")
        bev_pi, bev_d, cost = travpro.Projection(cam, (640, 360)).apply(pi, d)
        cli_cost = np.load(out / "frame.costmap.npy")
        assert cli_cost.dtype == np.int8 and cli_cost.shape == (120, 120)
        assert np.array_equal(cost, cli_cost)
        assert np.array_equal(bev_pi, np.load(out / "frame.bev.nonground.npy"), equal_nan=True)
        assert np.array_equal(bev_d, np.load(out / "frame.bev.preference.npy"), equal_nan=True)
        lo, hi = lo_hi or (np.nanmin(bev_d), np.nanmax(bev_d))
        assert np.array_equal(cli_cost, numpy_cost(bev_pi, bev_d, 0.5, lo, hi))
        assert (cli_cost == -1).any() and (cli_cost > 0).any()
        png = (out / "frame.costmap.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and b"travpro" in png


def test_camera_info_replaces_the_files_intrinsics(tmp_path):
    grid = (0.1, (0.0, 8.0), (-4.0, 4.0), 0.0, 10.0)
    rotation = looking_forward(0.4)
    a = write_camera(tmp_path / "a.toml", "plumb_bob", [0.0, 0.0, 1.0], rotation, grid)
    b = write_camera(tmp_path / "b.toml", "none", [0.0, 0.0, 1.0], rotation, grid)
    (w, h), (fx, fy, cx, cy), d = CAMERAS["plumb_bob"]
    info = {
        "width": w,
        "height": h,
        "distortion_model": "plumb_bob",
        "d": d,
        "k": [fx, 0, cx, 0, fy, cy, 0, 0, 1],
        "p": [fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0],
    }
    want = travpro.Projection(a, (640, 360)).pixels()
    got = travpro.Projection(b, (640, 360), camera_info=info).pixels()
    assert np.array_equal(got, want, equal_nan=True)
    with pytest.raises(travpro.TravproError, match="needs 5 coefficients"):
        travpro.Projection(b, (640, 360), camera_info={**info, "d": [0.1]})
