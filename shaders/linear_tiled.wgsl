{{ENABLE}}
// y = epilogue(x · wᵀ + bias): x [M, K] row-major f32, w [N, K] row-major (f32, or f16 in the
// f16 variant), register-blocked. This file is a template: src/ops/linear.rs (`tiled_source`)
// fills in every {{…}} for one tile shape (BM × BN outputs per workgroup, BK deep, TM × TN per
// thread), one precision and one load path:
//   vec4 path (K % 4 == 0 and N % 4 == 0): x, w, bias, gamma, y are bound as arrays of vec4;
//   scalar path (anything else): as arrays of scalars.
// The A (activation) and B (weight) tiles are staged in workgroup memory as [BK][BM / 4] and
// [BK][BN / 4] vec4s (four consecutive rows / columns per vec4): f32, or f16 in the f16 variant
// (activations converted on staging, clamped to ±65504); the next tile is fetched into
// registers while the current one is multiplied. The product runs on the staged values
// widened to f32 (f16 × f16 is exact in f32) into TM × TN / 4 named vec4<f32> accumulators
// (arrays would spill). Thread (tx, ty) owns rows (j·TY + ty)·4 + 0..3 and columns
// (c·TX + tx)·4 + 0..3 of the tile: consecutive threads read consecutive vec4s of a staged row.
//
// Every global access is guarded against M, N, K explicitly (the module is compiled without
// runtime bounds checks; the host checks the buffer sizes against the shape).
//
// Output rows may be scattered: row r is written to (r / rows_per_group) * group_stride
// + group_offset + r % rows_per_group (the patch embedding writes behind CLS and registers).
//
// EPI: 0 = bias, 1 = bias + GELU, 2 = y += gamma ⊙ (acc + bias) (LayerScale + residual),
//      3 = bias + SiLU.

struct Params {
    M: u32,
    N: u32,
    K: u32,
    rows_per_group: u32,
    group_stride: u32,
    group_offset: u32,
    _pad0: u32,
    _pad1: u32,
}

override EPI: u32 = 0u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<{{XT}}>;
@group(0) @binding(2) var<storage, read> w: array<{{WT}}>;
@group(0) @binding(3) var<storage, read> bias: array<{{YT}}>;
@group(0) @binding(4) var<storage, read> gamma: array<{{YT}}>;
@group(0) @binding(5) var<storage, read_write> y: array<{{YT}}>;

const BM: u32 = {{BM}}u;
const BN: u32 = {{BN}}u;
const BK: u32 = {{BK}}u;

var<workgroup> As: array<{{ST}}, {{AS_LEN}}>;
var<workgroup> Bs: array<{{ST}}, {{BS_LEN}}>;

fn out_row(r: u32) -> u32 {
    return (r / p.rows_per_group) * p.group_stride + p.group_offset + r % p.rows_per_group;
}

fn gelu4(v: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(gelu(v.x), gelu(v.y), gelu(v.z), gelu(v.w));
}

fn silu4(v: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(silu(v.x), silu(v.y), silu(v.z), silu(v.w));
}

// Output row r, columns c .. c + 3.
{{STORE_FN}}

@compute @workgroup_size({{TX}}, {{TY}})
fn main(@builtin(workgroup_id) wg: vec3<u32>,
        @builtin(local_invocation_id) lid: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let row0 = wg.y * BM;
    let col0 = wg.x * BN;
{{ACC}}
    // this thread's staging slots and their prefetch registers
{{DECL}}
    let tiles = (p.K + BK - 1u) / BK;
{{FETCH0}}
    for (var t = 0u; t < tiles; t++) {
        // registers → workgroup memory (tile t)
{{STASH}}
        workgroupBarrier();
        // global → registers (tile t + 1; zeros past K), in flight during the product
{{FETCH}}
{{MMA}}
        workgroupBarrier();
    }
{{STORE}}
}
