/** Fetches and instantiates travpro_bg.wasm (beside travpro.js, or at `wasmUrl`); once. */
export default function init(wasmUrl?: string | URL): Promise<unknown>;

export type Precision = "f32" | "f16" | "auto";

export interface Maps {
  /** grid rows and columns */
  rows: number;
  cols: number;
  /** d (d′ with a site), rows·cols, row-major, as `travpro score`'s .preference.npy */
  preference: Float32Array;
  /** π, rows·cols, row-major, as .nonground.npy */
  nonground: Float32Array;
}

export interface KernelModule {
  name: string;
  wgsl: string;
  entry: string;
  constants: Record<string, number>;
}

export class Engine {
  private constructor();
  /** The embedded demo model, or a packed model's bytes; precision "f32" by default. */
  static create(modelBytes?: Uint8Array | ArrayBuffer | null, options?: { precision?: Precision }): Promise<Engine>;
  readonly adapter: string;
  readonly rows: number;
  readonly cols: number;
  /** RGBA8 bytes as in ImageData.data, any size. */
  score(rgba: Uint8Array | Uint8ClampedArray, width: number, height: number): Promise<Maps>;
  /** The pixels of `travpro score --save png` (legend band below unless legend is false). */
  overlay(rgba: Uint8Array | Uint8ClampedArray, width: number, height: number, options?: { legend?: boolean }): Promise<ImageData>;
  setSite(siteBytes: Uint8Array | ArrayBuffer): Promise<void>;
  clearSite(): void;
  kernels(): KernelModule[];
  free(): void;
}
