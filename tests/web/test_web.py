"""travpro in a real browser: web/dist (web/build.sh) served over HTTP to headless Chromium on
WebGPU (Dawn over SwiftShader), driven by selenium; every expected value comes from the native
`travpro` binary or from PyTorch (the parity fixtures), never from the web build. Frames go in as
RGBA decoded natively (PIL), never by the browser's own decoder. Nothing is skipped: no WebGPU,
no adapter or no web/dist fails the test. (.ci/web.sh)"""

import base64
import functools
import http.server
import json
import os
import struct
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.action_chains import ActionChains
from selenium.webdriver.common.by import By
from selenium.webdriver.support.ui import WebDriverWait

ROOT = Path(__file__).resolve().parents[2]
DIST = Path(os.environ.get("TRAVPRO_WEB_DIST", ROOT / "web/dist"))
BIN = os.environ.get("TRAVPRO_BIN", str(ROOT / "target/release/travpro"))
FIXTURES = ROOT / "tests/fixtures"
WAIT = 300
BOUND = 1e-4  # max |Δ| ≤ 1e-4 of the reference's std, as selftest and the CI parity gate
FLAGS = [
    "--headless=new",
    "--no-sandbox",
    "--enable-unsafe-webgpu",
    "--enable-features=Vulkan",
    "--use-webgpu-adapter=swiftshader",
    "--disable-dev-shm-usage",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--window-size=1280,900",
]


def run(*args):
    r = subprocess.run([BIN, *map(str, args)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return r


def rel_err(got, want):
    got, want = np.asarray(got, np.float64).ravel(), np.asarray(want, np.float64).ravel()
    assert got.shape == want.shape
    return float(np.abs(got - want).max() / max(want.std(), 1e-12))


def safetensors(path):
    b = Path(path).read_bytes()
    n = struct.unpack("<Q", b[:8])[0]
    head = json.loads(b[8 : 8 + n])
    out = {}
    for k, v in head.items():
        if k == "__metadata__":
            continue
        s, e = v["data_offsets"]
        out[k] = np.frombuffer(b[8 + n + s : 8 + n + e], np.float32).reshape(v["shape"])
    return out


def rgba_of(path):
    return np.asarray(Image.open(path).convert("RGBA"))


def b64(a):
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode()


@pytest.fixture(scope="module")
def server():
    assert (DIST / "travpro.js").is_file(), f"{DIST} has no travpro.js: run bash web/build.sh first"
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(DIST))
    handler.log_message = lambda *a: None
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    t = threading.Thread(target=httpd.serve_forever, daemon=True)
    t.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}"
    httpd.shutdown()


@pytest.fixture(scope="module")
def driver(tmp_path_factory):
    o = webdriver.ChromeOptions()
    o.binary_location = os.environ.get("CHROMIUM", "/usr/bin/chromium")
    for f in FLAGS + [f"--user-data-dir={tmp_path_factory.mktemp('profile')}"]:
        o.add_argument(f)
    o.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    d = webdriver.Chrome(service=Service(os.environ.get("CHROMEDRIVER", "/usr/bin/chromedriver")), options=o)
    d.set_script_timeout(WAIT)
    yield d
    d.quit()


@pytest.fixture(scope="module")
def page(driver, server):
    """The demo page, loaded (its Engine made); the API is imported beside it as `window.tp`."""
    driver.get(server + "/index.html")
    state = WebDriverWait(driver, WAIT).until(
        lambda d: d.find_element(By.ID, "status").get_attribute("data-state") in ("ready", "error")
        and d.find_element(By.ID, "status").get_attribute("data-state")
    )
    problem = driver.find_element(By.ID, "problem")
    assert state == "ready", f"{driver.find_element(By.ID, 'status').text} {problem.text}"
    ok = call(driver, "const m = await import('./travpro.js'); await m.default(); window.tp = m; return true;")
    assert ok is True
    return driver


def call(d, body, *args):
    """Runs the async function body `body` in the page (arguments as `args[i]`): its value, or
    {"error": message} when it throws."""
    script = (
        "const done = arguments[arguments.length - 1]; const args = Array.from(arguments).slice(0, -1);"
        f"(async () => {{ {body} }})().then(done, (e) => done({{error: String(e && e.message || e), "
        "isError: e instanceof Error}));"
    )
    return d.execute_async_script(script, *args)


SCORE_JS = """
const bytes = (s) => Uint8Array.from(atob(s), (c) => c.charCodeAt(0));
const model = args[3] ? bytes(args[3]) : undefined;
const key = args[3] ? 'model' + args[3].length : 'demo';
window.engines = window.engines || {};
const e = window.engines[key] || (window.engines[key] = await tp.Engine.create(model));
if (args[4]) await e.setSite(bytes(args[4])); else e.clearSite();
const m = await e.score(bytes(args[0]), args[1], args[2]);
return {rows: m.rows, cols: m.cols, d: Array.from(m.preference), pi: Array.from(m.nonground)};
"""


def web_maps(d, rgba, model=None, site=None):
    h, w = rgba.shape[:2]
    r = call(d, SCORE_JS, b64(rgba), w, h, model and b64(Path(model).read_bytes()), site and b64(Path(site).read_bytes()))
    assert "error" not in r, r
    return np.array(r["pi"], np.float32).reshape(r["rows"], r["cols"]), np.array(r["d"], np.float32).reshape(
        r["rows"], r["cols"]
    )


def native_maps(png, tmp, *extra):
    out = tmp / ("native-" + png.stem)
    run("score", png, "-o", out, "--save", "preference,nonground,png", *extra)
    return np.load(out / f"{png.stem}.nonground.npy"), np.load(out / f"{png.stem}.preference.npy"), out / f"{png.stem}.png"


def assert_overlay_matches(got, want, name):
    """The web overlay is `score --save png`'s picture: the same renderer over maps that agree to
    1e-4 of std across two drivers (Dawn on SwiftShader here, lavapipe natively), so a blended
    channel may sit one level apart where its exact value is at a rounding edge (0.4–1.3 % of
    channels on the demo scenes and odd frames); anything else (a shifted map, another colour rule, a missing or
    different legend) moves many levels or most pixels."""
    assert got.shape == want.shape, (name, got.shape, want.shape)
    diff = np.abs(got.astype(int) - want.astype(int))
    assert diff.max() <= 1 and (diff > 0).mean() < 0.03, (name, diff.max(), (diff > 0).mean())
    assert (got[..., 3] == 255).all()
    # the legend's colour bar and π ramp do not depend on the maps: the same bytes
    h = want.shape[0] - legend_rows(want.shape[1])
    bar = slice(h + 2 * unit(want.shape[1]), h + 8 * unit(want.shape[1]))
    assert (got[bar] == want[bar]).all(), name


def unit(width):
    return max(width // 256, 1)


def legend_rows(width):
    return 16 * unit(width)


def odd_frames(tmp):
    """PNG frames of odd sizes cut and scaled from a sample scene (PIL, natively)."""
    src = Image.open(ROOT / "examples/images/mini-heldout-0004.png").convert("RGB")
    out = []
    for w, h in [(333, 517), (640, 200), (97, 61)]:
        p = tmp / f"odd-{w}x{h}.png"
        src.resize((w, h), Image.Resampling.BILINEAR).save(p)
        out.append(p)
    return out


def converted(tmp, name):
    """A parity fixture packed by the native `travpro convert` (LoRA merged where it has one)."""
    f = FIXTURES / name
    model = tmp / f"{name}.safetensors"
    if not model.exists():
        args = ["convert", "--backbone", f / "backbone", "--heads", f / "heads.safetensors", "-o", model]
        if (f / "lora").is_dir():
            args += ["--lora", f / "lora"]
        run(*args)
    return model


def test_every_kernel_the_web_build_creates_compiles_in_tint(page, tmp_path):
    # the demo model and the two parity fixtures (other head dims, registers, a gated MLP, LoRA)
    models = [None] + [b64(converted(tmp_path, n).read_bytes()) for n in ["a_hd48_reg4", "c_hd24_reg1_gated"]]
    r = call(
        page,
        """
        const bytes = (s) => Uint8Array.from(atob(s), (c) => c.charCodeAt(0));
        const kernels = new Map();
        for (const m of args[0]) {
          const e = await tp.Engine.create(m ? bytes(m) : undefined);
          await e.score(new Uint8Array(4 * 64 * 48).fill(128), 64, 48);
          for (const k of e.kernels()) kernels.set(k.name, k);
          e.free();
        }
        const adapter = await navigator.gpu.requestAdapter();
        const device = await adapter.requestDevice();
        const bad = [];
        for (const k of kernels.values()) {
          const module = device.createShaderModule({label: k.name, code: k.wgsl});
          const info = await module.getCompilationInfo();
          for (const m of info.messages) bad.push(`${k.name}: ${m.type}: ${m.message}`);
          device.pushErrorScope('validation');
          device.createComputePipeline({layout: 'auto', compute: {module, entryPoint: k.entry, constants: k.constants}});
          const err = await device.popErrorScope();
          if (err) bad.push(`${k.name}: pipeline: ${err.message}`);
        }
        return {names: [...kernels.keys()], bad};
        """,
        models,
    )
    assert "error" not in r, r
    names = r["names"]
    assert len(names) >= 8, names
    assert any(n.startswith("linear") for n in names) and any("attention" in n for n in names), names
    assert r["bad"] == [], "\n".join(r["bad"])


def test_maps_equal_the_native_binary(page, tmp_path):
    frames = [ROOT / "examples/images" / f for f in ["mini-heldout-0035.png", "grass.png", "gravel.png"]]
    frames += odd_frames(tmp_path)
    for png in frames:
        pi_n, d_n, _ = native_maps(png, tmp_path)
        pi_w, d_w = web_maps(page, rgba_of(png))
        assert pi_w.shape == pi_n.shape
        assert rel_err(pi_w, pi_n) <= BOUND and rel_err(d_w, d_n) <= BOUND, (png.name, rel_err(pi_w, pi_n), rel_err(d_w, d_n))


def test_overlay_equals_score_save_png(page, tmp_path):
    for png in [ROOT / "examples/images/mini-heldout-0016.png", odd_frames(tmp_path)[0]]:
        _, _, overlay = native_maps(png, tmp_path)
        want = np.asarray(Image.open(overlay).convert("RGBA"))
        rgba = rgba_of(png)
        h, w = rgba.shape[:2]
        r = call(
            page,
            """
            const bytes = Uint8Array.from(atob(args[0]), (c) => c.charCodeAt(0));
            window.engines = window.engines || {};
const e = window.engines.demo || (window.engines.demo = await tp.Engine.create());
            e.clearSite();
            const img = await e.overlay(bytes, args[1], args[2], {legend: true});
            let s = ''; for (let i = 0; i < img.data.length; i += 8192) s += String.fromCharCode(...img.data.subarray(i, i + 8192));
            return {w: img.width, h: img.height, kind: img.constructor.name, data: btoa(s)};
            """,
            b64(rgba),
            w,
            h,
        )
        assert "error" not in r, r
        assert r["kind"] == "ImageData"
        got = np.frombuffer(base64.b64decode(r["data"]), np.uint8).reshape(r["h"], r["w"], 4)
        assert got.shape == want.shape
        assert_overlay_matches(got, want, png.name)


def test_the_parity_fixtures_pass_through_the_web_engine(page, tmp_path):
    for name in ["a_hd48_reg4", "c_hd24_reg1_gated"]:
        f = FIXTURES / name
        model = converted(tmp_path, name)
        want = safetensors(f / "expected.safetensors")
        for i in range(2):
            pi, d = web_maps(page, rgba_of(f / f"img{i}.png"), model=model)
            assert rel_err(pi, want["nonground"][i]) <= BOUND, (name, i, rel_err(pi, want["nonground"][i]))
            assert rel_err(d, want["preference"][i]) <= BOUND, (name, i, rel_err(d, want["preference"][i]))
            if name == "a_hd48_reg4":
                _, d_site = web_maps(page, rgba_of(f / f"img{i}.png"), model=model, site=f / "site.safetensors")
                assert rel_err(d_site, want["preference_site"][i]) <= BOUND


def test_a_site_adapter_gives_score_adapter_maps(page, tmp_path):
    f = FIXTURES / "a_hd48_reg4"
    model = converted(tmp_path, "a_hd48_reg4")
    png = f / "img1.png"
    out = tmp_path / "site-out"
    run("score", png, "-o", out, "--model", model, "--adapter", f / "site.safetensors", "--save", "preference,nonground")
    pi_w, d_w = web_maps(page, rgba_of(png), model=model, site=f / "site.safetensors")
    assert rel_err(d_w, np.load(out / "img1.preference.npy")) <= BOUND
    assert rel_err(pi_w, np.load(out / "img1.nonground.npy")) <= BOUND
    # and clearSite is the model's own d again
    _, d_plain = web_maps(page, rgba_of(png), model=model)
    run("score", png, "-o", tmp_path / "plain", "--model", model, "--save", "preference")
    assert rel_err(d_plain, np.load(tmp_path / "plain/img1.preference.npy")) <= BOUND


BAD_JS = """
window.engines = window.engines || {};
const e = window.engines.demo || (window.engines.demo = await tp.Engine.create());
const attempt = async (f) => { try { await f(); return 'resolved'; } catch (x) { return (x instanceof Error ? '' : 'NOT AN Error: ') + x.message; } };
const px = new Uint8Array(4 * 8 * 8);
const out = {};
out.length = await attempt(() => e.score(px, 8, 9));
out.zero = await attempt(() => e.score(new Uint8Array(0), 0, 8));
out.huge = await attempt(() => e.score(new Uint8Array(4 * 20000), 20000, 1));
out.fractional = await attempt(() => e.score(px, 8.5, 8));
out.notBytes = await attempt(() => e.score([1, 2, 3], 1, 1));
out.model = await attempt(() => tp.Engine.create(new Uint8Array([1, 2, 3, 4, 5, 6, 7, 8, 9])));
out.truncated = await attempt(() => tp.Engine.create(new Uint8Array(64)));
out.precision = await attempt(() => tp.Engine.create(undefined, {precision: 'f8'}));
out.f16 = await attempt(() => tp.Engine.create(undefined, {precision: 'f16'}));
out.site = await attempt(() => e.setSite(new Uint8Array([0, 1, 2])));
out.afterBadSite = await attempt(() => e.score(px, 8, 8));
const g = await tp.Engine.create();
g.free();
out.freed = await attempt(() => g.score(px, 8, 8));
out.freedSite = await attempt(() => g.setSite(new Uint8Array(8)));
out.f16Offered = (await navigator.gpu.requestAdapter()).features.has('shader-f16');
return out;
"""


def test_every_bad_input_is_a_rejected_error_that_says_what_is_wrong(page):
    r = call(page, BAD_JS)
    assert "error" not in r, r
    assert "rgba has 256 bytes, but a 8×9 RGBA frame has 4·8·9 = 288" in r["length"]
    assert "frame is 0×8: no pixels" in r["zero"]
    assert "at most" in r["huge"] and "pixels a side" in r["huge"]
    assert "width must be a whole number of pixels" in r["fractional"]
    assert "rgba must be a Uint8Array" in r["notBytes"]
    assert r["model"].startswith("the model bytes") or "model bytes" in r["model"], r["model"]
    assert "model bytes" in r["truncated"], r["truncated"]
    assert 'precision "f8"' in r["precision"]
    assert r["f16Offered"] is False  # SwiftShader's WebGPU: no shader-f16 (notes/webgpu.md)
    assert "f16 needs the SHADER_F16 feature" in r["f16"], r["f16"]
    assert "site bytes" in r["site"], r["site"]
    assert r["afterBadSite"] == "resolved"
    assert r["freed"] == "this Engine was freed" and r["freedSite"] == "this Engine was freed"
    for k, v in r.items():
        assert not str(v).startswith("NOT AN Error"), (k, v)


def test_native_model_checks_say_the_same_in_the_browser(page, tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(bytes([1, 2, 3, 4, 5, 6, 7, 8, 9]))
    r = subprocess.run([BIN, "score", ROOT / "examples/images/grass.png", "--model", bad, "-o", tmp_path / "o"], capture_output=True, text=True)
    assert r.returncode != 0
    web = call(page, BAD_JS)["model"]
    # the loader's own words: the native message names the file, the web one "the model bytes"
    native = r.stderr.strip().splitlines()[-1]
    tail = native.split(f"{bad}: ", 1)[1]
    assert tail and web == f"the model bytes: {tail}", (native, web)


def bare_browser(tmp_path, flags):
    o = webdriver.ChromeOptions()
    o.binary_location = os.environ.get("CHROMIUM", "/usr/bin/chromium")
    for f in ["--headless=new", "--no-sandbox", "--disable-dev-shm-usage", f"--user-data-dir={tmp_path}", *flags]:
        o.add_argument(f)
    d = webdriver.Chrome(service=Service(os.environ.get("CHROMEDRIVER", "/usr/bin/chromedriver")), options=o)
    d.set_script_timeout(WAIT)
    return d


def problem_shown(d, url):
    d.get(url)
    WebDriverWait(d, WAIT).until(lambda d: d.find_element(By.ID, "status").get_attribute("data-state") == "error")
    return d.find_element(By.ID, "problem").text


def test_no_webgpu_gives_a_message_not_a_blank_page(server, tmp_path):
    # a browser without navigator.gpu (as Firefox on Linux, or an insecure origin)
    d = bare_browser(tmp_path / "a", FLAGS[2:5])
    try:
        d.execute_cdp_cmd(
            "Page.addScriptToEvaluateOnNewDocument",
            {"source": "Object.defineProperty(Navigator.prototype, 'gpu', {get: () => undefined});"},
        )
        text = problem_shown(d, server + "/index.html")
        assert "no WebGPU" in text and "--enable-unsafe-webgpu" in text, text
        r = call(d, "const m = await import('./travpro.js'); return await m.Engine.create();")
        assert r["isError"] and "WebGPU is not available" in r["error"] and "Chrome or Edge" in r["error"], r
    finally:
        d.quit()
    # navigator.gpu but no adapter: Chromium on Linux without the WebGPU flags
    d = bare_browser(tmp_path / "b", [])
    try:
        text = problem_shown(d, server + "/index.html")
        assert "no WebGPU adapter" in text and "--enable-unsafe-webgpu" in text, text
    finally:
        d.quit()


def test_the_demo_page_end_to_end(page, tmp_path):
    d = page
    sample = "mini-heldout-0004"
    d.find_element(By.CSS_SELECTOR, f'button[data-sample="{sample}"]').click()
    WebDriverWait(d, WAIT).until(
        lambda d: d.execute_script("return window.travproPage.shown") == sample
        and d.find_element(By.ID, "status").get_attribute("data-state") == "ready"
    )
    assert "ms" in d.find_element(By.ID, "status").text
    assert "swiftshader" in d.find_element(By.ID, "about").text.lower(), d.find_element(By.ID, "about").text
    png = ROOT / "examples/images" / f"{sample}.png"
    pi_n, d_n, overlay = native_maps(png, tmp_path)
    want = np.asarray(Image.open(overlay).convert("RGBA"))
    shown = d.execute_script(
        """const c = document.getElementById('view'); const x = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let s = ''; for (let i = 0; i < x.length; i += 8192) s += String.fromCharCode(...x.subarray(i, i + 8192));
        return [c.width, c.height, btoa(s)];"""
    )
    got = np.frombuffer(base64.b64decode(shown[2]), np.uint8).reshape(shown[1], shown[0], 4)
    assert got.shape == want.shape
    assert_overlay_matches(got, want, sample)
    # the cursor readout: the cell under the pointer and its d and π, as the .npy holds them
    canvas = d.find_element(By.ID, "view")
    box = d.execute_script("const r = arguments[0].getBoundingClientRect(); return [r.width, r.height];", canvas)
    h, w = rgba_of(png).shape[:2]
    rows, cols = d_n.shape
    for fx, fy in [(0.2, 0.3), (0.75, 0.8), (0.5, 0.1)]:
        # offsets from the element's centre (selenium 4)
        ActionChains(d).move_to_element_with_offset(canvas, int((fx - 0.5) * box[0]), int((fy * h / got.shape[0] - 0.5) * box[1])).perform()
        ro = d.find_element(By.ID, "readout")
        row, col = int(ro.get_attribute("data-row")), int(ro.get_attribute("data-col"))
        assert 0 <= row < rows and 0 <= col < cols
        assert abs(float(ro.get_attribute("data-d")) - d_n[row, col]) <= BOUND * d_n.std() + 1e-6
        assert abs(float(ro.get_attribute("data-pi")) - pi_n[row, col]) <= BOUND * pi_n.std() + 1e-6
        assert f"d = {d_n[row, col]:.3f}"[:-1] in ro.text
