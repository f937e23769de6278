// Adaptive average pooling of the patch tokens (as a D×Hp×Wp map) to grid_h×grid_w, with PyTorch's
// adaptive_avg_pool2d windows: rows [⌊i·Hp/gh⌋, ⌈(i+1)·Hp/gh⌉), columns likewise.
// src: tokens [B·N, D] (patches after R1 prefix tokens, row-major); dst: [B·gh·gw, D].

struct Params {
    B: u32,
    N: u32,
    R1: u32,
    Hp: u32,
    Wp: u32,
    gh: u32,
    gw: u32,
    D: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = linear_id(gid, nwg, 256u);
    let cells = p.gh * p.gw;
    if (idx >= p.B * cells * p.D) {
        return;
    }
    let d = idx % p.D;
    let bc = idx / p.D;
    let b = bc / cells;
    let cell = bc % cells;
    let i = cell / p.gw;
    let j = cell % p.gw;
    let r0 = (i * p.Hp) / p.gh;
    let r1 = ((i + 1u) * p.Hp + p.gh - 1u) / p.gh;
    let c0 = (j * p.Wp) / p.gw;
    let c1 = ((j + 1u) * p.Wp + p.gw - 1u) / p.gw;
    var s = 0.0;
    for (var r = r0; r < r1; r++) {
        for (var c = c0; c < c1; c++) {
            s += src[(b * p.N + p.R1 + r * p.Wp + c) * p.D + d];
        }
    }
    dst[idx] = s / f32((r1 - r0) * (c1 - c0));
}
