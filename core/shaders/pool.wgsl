// Adaptive average pooling of the patch tokens (as a D×Hp×Wp map) to grid_h×grid_w, with PyTorch's
// adaptive_avg_pool2d windows: rows [⌊i·Hp/gh⌋, ⌈(i+1)·Hp/gh⌉), columns likewise.
// src: tokens [B·N, D] (patches after R1 prefix tokens, row-major); dst: [B·gh·gw, D].

struct Params {
    b: u32,
    n: u32,
    r1: u32,
    hp: u32,
    wp: u32,
    gh: u32,
    gw: u32,
    d: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = linear_id(gid, nwg, 256u);
    let cells = p.gh * p.gw;
    if (idx >= p.b * cells * p.d) {
        return;
    }
    let d = idx % p.d;
    let bc = idx / p.d;
    let b = bc / cells;
    let cell = bc % cells;
    let i = cell / p.gw;
    let j = cell % p.gw;
    let r0 = (i * p.hp) / p.gh;
    let r1 = ((i + 1u) * p.hp + p.gh - 1u) / p.gh;
    let c0 = (j * p.wp) / p.gw;
    let c1 = ((j + 1u) * p.wp + p.gw - 1u) / p.gw;
    var s = 0.0;
    for (var r = r0; r < r1; r++) {
        for (var c = c0; c < c1; c++) {
            s += src[(b * p.n + p.r1 + r * p.wp + c) * p.d + d];
        }
    }
    dst[idx] = s / f32((r1 - r0) * (c1 - c0));
}
