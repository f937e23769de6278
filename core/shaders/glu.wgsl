// Gated MLP activation: y[r, i] = act(g[r, i]) · g[r, I + i], where g = [gate | up] of width 2·I
// (one fused GEMM computes both). ACT: 0 = GELU, 1 = SiLU.

struct Params {
    rows: u32,
    i: u32,
    _pad0: u32,
    _pad1: u32,
}

override ACT: u32 = 1u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> g: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = linear_id(gid, nwg, 256u);
    if (idx >= p.rows * p.i) {
        return;
    }
    let r = idx / p.i;
    let i = idx % p.i;
    let gate = g[r * 2u * p.i + i];
    let up = g[r * 2u * p.i + p.i + i];
    var a = 0.0;
    if (ACT == 0u) {
        a = gelu(gate);
    } else {
        a = silu(gate);
    }
    y[idx] = a * up;
}
