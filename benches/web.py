"""The browser path's cost: travpro_bg.wasm's size (raw, gzip -9), load time (init + Engine.create
of the embedded demo model, fresh page each time) and the demo model's time per frame through
`engine.score` on Chromium's WebGPU (Dawn over SwiftShader), against native `travpro bench` on
SwiftShader's Vulkan driver (the same CPU rasteriser underneath) and on lavapipe, in one run.

    bash web/build.sh && TRAVPRO_SWIFTSHADER_ICD=.../vk_swiftshader_icd.json \\
        python benches/web.py [RUNS]      # prints a JSON report

Runs with the web test's tools (.ci/web.sh's venv: selenium, numpy, pillow).
"""

import gzip
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests/web"))
from test_web import BIN, DIST, FLAGS, ROOT, b64, call, rgba_of  # noqa: E402
from selenium import webdriver  # noqa: E402
from selenium.webdriver.chrome.service import Service  # noqa: E402

import http.server  # noqa: E402
import functools  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402

TIME_JS = """
const bytes = Uint8Array.from(atob(args[0]), (c) => c.charCodeAt(0));
const t0 = performance.now();
const m = await import('./travpro.js');
await m.default();
const t1 = performance.now();
const e = await m.Engine.create();
const t2 = performance.now();
const times = [];
for (let i = 0; i < args[3] + 3; i++) {
  const s = performance.now();
  await e.score(bytes, args[1], args[2]);
  if (i >= 3) times.push(performance.now() - s);
}
const adapter = e.adapter;
e.free();
return {init_ms: t1 - t0, create_ms: t2 - t1, times, adapter};
"""


def native(icd, runs):
    env = dict(os.environ)
    if icd:
        env["VK_ICD_FILENAMES"] = icd
    r = subprocess.run(
        [BIN, "bench", "--model", "demo", "--precision", "f32", "--batch", "1", "--iters", str(runs), "--json"],
        capture_output=True, text=True, env=env, check=True,
    )
    return json.loads(r.stdout)


def main():
    runs = int(sys.argv[1]) if len(sys.argv) > 1 else 30
    wasm = (DIST / "travpro_bg.wasm").read_bytes()
    report = {"wasm_bytes": len(wasm), "wasm_gzip_bytes": len(gzip.compress(wasm, 9))}
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(DIST))
    handler.log_message = lambda *a: None
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{httpd.server_address[1]}/package.json"
    o = webdriver.ChromeOptions()
    o.binary_location = os.environ.get("CHROMIUM", "/usr/bin/chromium")
    for f in FLAGS + [f"--user-data-dir={tempfile.mkdtemp()}"]:
        o.add_argument(f)
    d = webdriver.Chrome(service=Service(os.environ.get("CHROMEDRIVER", "/usr/bin/chromedriver")), options=o)
    d.set_script_timeout(600)
    frame = rgba_of(ROOT / "examples/images/mini-heldout-0035.png")
    h, w = frame.shape[:2]
    loads = []
    for _ in range(3):
        d.get(url)  # a fresh document each time: the module and the wasm instantiated anew
        r = call(d, TIME_JS, b64(frame), w, h, runs)
        assert "error" not in r, r
        loads.append(r)
    d.quit()
    httpd.shutdown()
    times = [t for r in loads for t in r["times"]]
    report["web"] = {
        "adapter": loads[0]["adapter"],
        "frame": f"{w}x{h}",
        "init_ms": [round(r["init_ms"], 1) for r in loads],
        "create_ms": [round(r["create_ms"], 1) for r in loads],
        "score_ms_p50": round(statistics.median(times), 2),
        "score_ms_p90": round(sorted(times)[int(0.9 * len(times))], 2),
        "frames": len(times),
    }
    icd = os.environ.get("TRAVPRO_SWIFTSHADER_ICD")
    report["native_swiftshader"] = native(icd, runs) if icd else None
    report["native_lavapipe"] = native(None, runs)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
