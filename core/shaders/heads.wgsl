// The two heads at every grid cell, from φ [cells, C′]:
//   π = sigmoid(nonground·φ + b_n),  d = preference·φ + b_p + (residual·φ + b_r)
// w: [3, C′] rows nonground, preference, residual (the site adapter; zeros when none is active);
// b: [b_n, b_p, b_r, unused].

struct Params {
    cells: u32,
    c: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> phi: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<f32>;
@group(0) @binding(3) var<storage, read> b: array<f32>;
@group(0) @binding(4) var<storage, read_write> pi: array<f32>;
@group(0) @binding(5) var<storage, read_write> pref: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let cell = linear_id(gid, nwg, 64u);
    if (cell >= p.cells) {
        return;
    }
    var n = 0.0;
    var d = 0.0;
    var r = 0.0;
    let base = cell * p.c;
    for (var c = 0u; c < p.c; c++) {
        let f = phi[base + c];
        n += w[c] * f;
        d += w[p.c + c] * f;
        r += w[2u * p.c + c] * f;
    }
    pi[cell] = 1.0 / (1.0 + exp(-(n + b[0])));
    pref[cell] = (d + b[1]) + (r + b[2]);
}
