// The demo page: a sample or a dropped photo through the embedded demo model; the overlay of
// `travpro score --save png`, d and π under the cursor, the adapter and the time per frame.
import init, { Engine } from "./travpro.js";

const SAMPLES = [
  ["mini-heldout-0035", "mini scene: asphalt, grass, puddles"],
  ["mini-heldout-0004", "mini scene: wet asphalt, gravel, soil"],
  ["mini-heldout-0016", "mini scene: gravel, grass, a box"],
  ["grass", "photo: grass"],
  ["gravel", "photo: gravel"],
];
const $ = (id) => document.getElementById(id);
const page = { engine: null, maps: null, width: 0, height: 0, ms: null, shown: null };
window.travproPage = page;

function fail(message) {
  $("problem").textContent = message;
  $("problem").hidden = false;
  $("status").dataset.state = "error";
  $("status").textContent = "Not running.";
}

// pixels exactly as stored (no colour conversion, no premultiplied alpha)
async function rgbaOf(blob) {
  const bitmap = await createImageBitmap(blob, { colorSpaceConversion: "none", premultiplyAlpha: "none" });
  const canvas = new OffscreenCanvas(bitmap.width, bitmap.height);
  const ctx = canvas.getContext("2d", { willReadFrequently: true });
  ctx.drawImage(bitmap, 0, 0);
  return ctx.getImageData(0, 0, bitmap.width, bitmap.height);
}

async function show(name, blob) {
  $("status").dataset.state = "busy";
  $("status").textContent = `Scoring ${name}…`;
  try {
    const img = await rgbaOf(blob);
    const t0 = performance.now();
    const maps = await page.engine.score(img.data, img.width, img.height);
    page.ms = performance.now() - t0;
    const overlay = await page.engine.overlay(img.data, img.width, img.height, { legend: true });
    Object.assign(page, { maps, width: img.width, height: img.height, shown: name });
    const canvas = $("view");
    canvas.width = overlay.width;
    canvas.height = overlay.height;
    canvas.getContext("2d").putImageData(overlay, 0, 0);
    // small frames (the mini scenes are 224 wide) drawn larger, pixels kept square
    const zoom = Math.max(1, Math.min(3, Math.floor(720 / overlay.width)));
    canvas.style.width = `${overlay.width * zoom}px`;
    $("status").textContent = `${name}: ${img.width}×${img.height} → ${maps.rows}×${maps.cols} cells in ${page.ms.toFixed(1)} ms`;
    $("status").dataset.state = "ready";
  } catch (e) {
    $("status").dataset.state = "error";
    $("status").textContent = `${name}: ${e.message}`;
  }
}

function readout(ev) {
  if (!page.maps) return;
  const canvas = $("view");
  const r = canvas.getBoundingClientRect();
  const x = ((ev.clientX - r.left) * canvas.width) / r.width;
  const y = ((ev.clientY - r.top) * canvas.height) / r.height;
  const out = $("readout");
  if (x < 0 || y < 0 || x >= page.width || y >= page.height) {
    out.textContent = "Over the legend: d runs from the image's lowest (left) to its highest; π from 0 to 1.";
    delete out.dataset.d;
    return;
  }
  const { rows, cols } = page.maps;
  const row = Math.min(rows - 1, Math.floor((y * rows) / page.height));
  const col = Math.min(cols - 1, Math.floor((x * cols) / page.width));
  const i = row * cols + col;
  const d = page.maps.preference[i];
  const pi = page.maps.nonground[i];
  Object.assign(out.dataset, { row, col, d, pi });
  out.textContent = `pixel (${Math.floor(x)}, ${Math.floor(y)}) → cell (${row}, ${col}): d = ${d.toFixed(3)}, π = ${pi.toFixed(3)}`;
}

async function main() {
  if (!navigator.gpu) {
    fail(
      "This browser has no WebGPU, so travpro cannot run here. Use Chrome or Edge 113+ (on Linux start it with " +
        "--enable-unsafe-webgpu --enable-features=Vulkan), Firefox 141+ on Windows, or Safari 26+; " +
        "open the page over http://localhost or https.",
    );
    return;
  }
  try {
    await init();
    const t0 = performance.now();
    page.engine = await Engine.create();
    page.loadMs = performance.now() - t0;
  } catch (e) {
    fail(`travpro could not start: ${e.message}`);
    return;
  }
  $("about").textContent = `Adapter: ${page.engine.adapter}. Model: the embedded demo model (a tiny student of the mini pipeline, ` +
    `${page.engine.rows}×${page.engine.cols} cells), loaded in ${page.loadMs.toFixed(0)} ms.`;
  for (const [file, label] of SAMPLES) {
    const b = document.createElement("button");
    b.textContent = label;
    b.dataset.sample = file;
    b.onclick = async () => {
      for (const o of $("samples").children) o.setAttribute("aria-pressed", String(o === b));
      const res = await fetch(`./samples/${file}.png`);
      await show(file, await res.blob());
    };
    $("samples").append(b);
  }
  $("file").onchange = (e) => e.target.files[0] && show(e.target.files[0].name, e.target.files[0]);
  const drop = $("drop");
  drop.ondragover = (e) => { e.preventDefault(); drop.classList.add("over"); };
  drop.ondragleave = () => drop.classList.remove("over");
  drop.ondrop = (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    const f = e.dataTransfer.files[0];
    if (f) show(f.name, f);
  };
  $("view").onmousemove = readout;
  $("status").dataset.state = "idle";
  $("status").textContent = "Pick a sample or drop a photo.";
  $("samples").firstChild.click();
}

main();
