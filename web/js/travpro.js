// travpro in the browser: the student's maps of any RGBA frame, on WebGPU, from the same WGSL
// kernels and the same Rust engine as the native `travpro score` (travpro-core compiled to
// wasm32). This file is the API; travpro_wasm.js is wasm-bindgen's glue under it.
//
//   import init, { Engine } from "./travpro.js";
//   await init();
//   const engine = await Engine.create();
//   const maps = await engine.score(imageData.data, imageData.width, imageData.height);
import wasmInit, { createEngine } from "./travpro_wasm.js";

const WEBGPU_MISSING =
  "WebGPU is not available here (navigator.gpu is undefined): use Chrome or Edge 113+ " +
  "(on Linux with --enable-unsafe-webgpu --enable-features=Vulkan), Firefox 141+ on Windows " +
  "(elsewhere dom.webgpu.enabled in about:config) or Safari 26+, over https or localhost";

let loaded = null;

/** Fetches and instantiates travpro_bg.wasm (beside this file, or at `wasmUrl`); once. */
export default function init(wasmUrl) {
  if (!loaded) {
    const url = wasmUrl ?? new URL("./travpro_bg.wasm", import.meta.url);
    loaded = wasmInit({ module_or_path: url }).catch((e) => {
      loaded = null;
      throw new Error(`travpro: loading ${url} failed: ${e?.message ?? e}`);
    });
  }
  return loaded;
}

function bytesOf(what, v) {
  if (v instanceof Uint8Array || v instanceof Uint8ClampedArray) {
    return new Uint8Array(v.buffer, v.byteOffset, v.byteLength);
  }
  if (v instanceof ArrayBuffer) return new Uint8Array(v);
  throw new Error(`${what} must be a Uint8Array, Uint8ClampedArray or ArrayBuffer, not ${typeof v}`);
}

function side(what, v) {
  if (!Number.isInteger(v) || v < 0 || v > 0xffffffff) {
    throw new Error(`${what} must be a whole number of pixels, not ${v}`);
  }
  return v;
}

export class Engine {
  #raw;
  #queue = Promise.resolve();
  #info;

  constructor(raw, adapter) {
    if (!raw) throw new Error("use `await Engine.create(...)` to make an Engine");
    this.#raw = raw;
    this.#info = { adapter, rows: raw.rows, cols: raw.cols };
  }

  /**
   * The embedded demo model (no arguments) or a packed model's bytes (`travpro convert`'s
   * .safetensors) on the browser's WebGPU adapter. options.precision: "f32" (the default, as
   * `travpro score`), "f16" (needs the adapter's shader-f16) or "auto".
   */
  static async create(modelBytes, options = {}) {
    await init();
    if (typeof navigator === "undefined" || !navigator.gpu) throw new Error(WEBGPU_MISSING);
    const precision = options?.precision ?? "f32";
    if (!["f32", "f16", "auto"].includes(precision)) {
      throw new Error(`precision ${JSON.stringify(precision)}: expected "f32", "f16" or "auto"`);
    }
    const model = modelBytes == null ? undefined : bytesOf("the model", modelBytes);
    const raw = await createEngine(model, precision);
    // wgpu has no name for a browser's adapter: the browser's own description of it
    const info = raw.adapter ? null : (await navigator.gpu.requestAdapter())?.info;
    const name = raw.adapter || [info?.vendor, info?.architecture, info?.description].filter(Boolean).join(" ");
    return new Engine(raw, name || "WebGPU adapter");
  }

  /** The adapter's name. */
  get adapter() { return this.#info.adapter; }
  /** The output grid's rows and columns. */
  get rows() { return this.#info.rows; }
  get cols() { return this.#info.cols; }

  // one call at a time on an engine, in call order; a freed engine rejects every call
  #run(f) {
    const next = this.#queue.then(() => {
      if (!this.#raw) throw new Error("this Engine was freed");
      return f(this.#raw);
    });
    this.#queue = next.catch(() => {});
    return next;
  }

  /** π and d of an RGBA8 frame (ImageData.data): { rows, cols, preference, nonground }. */
  score(rgba, width, height) {
    return this.#run((raw) => raw.score(bytesOf("rgba", rgba), side("width", width), side("height", height)));
  }

  /** The overlay `travpro score --save png` draws, as ImageData (legend band below unless legend: false). */
  overlay(rgba, width, height, options = {}) {
    const legend = options?.legend ?? true;
    return this.#run(async (raw) => {
      const o = await raw.overlay(bytesOf("rgba", rgba), side("width", width), side("height", height), !!legend);
      return new ImageData(o.data, o.width, o.height);
    });
  }

  /** Activates a site adapter file's bytes (d′ = d + wᵀφ + b) for every later frame. */
  setSite(siteBytes) {
    return this.#run((raw) => raw.setSite(bytesOf("the site", siteBytes)));
  }

  /** Back to the model's own d. */
  clearSite() {
    if (!this.#raw) throw new Error("this Engine was freed");
    this.#raw.clearSite();
  }

  /** Every kernel the engine's device compiled: [{ name, wgsl, entry, constants }]. */
  kernels() {
    if (!this.#raw) throw new Error("this Engine was freed");
    return this.#raw.kernels();
  }

  /** Releases the model and its GPU buffers; later calls reject. */
  free() {
    const raw = this.#raw;
    this.#raw = null;
    if (raw) this.#queue.then(() => raw.free());
  }
}
