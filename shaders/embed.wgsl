// Token embedding. `patchify` unfolds the normalized image [B, C, H, W] into patch rows
// [B·Hp·Wp, C·P·P] ordered [channel][ky][kx] (the Conv2d weight's flattening), so the patch
// embedding is one GEMM. `prefix` writes the CLS and register tokens at the head of each sequence.

struct Params {
    B: u32,
    C: u32,
    H: u32,
    W: u32,
    P: u32,
    Hp: u32,
    Wp: u32,
    N: u32,   // tokens per image (prefix + patches)
    R1: u32,  // prefix tokens: 1 + registers
    D: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

@compute @workgroup_size(256)
fn patchify(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = linear_id(gid, nwg, 256u);
    let cols = p.C * p.P * p.P;
    let np = p.Hp * p.Wp;
    if (idx >= p.B * np * cols) {
        return;
    }
    let row = idx / cols;
    let col = idx % cols;
    let b = row / np;
    let pidx = row % np;
    let pr = pidx / p.Wp;
    let pc = pidx % p.Wp;
    let c = col / (p.P * p.P);
    let ky = (col / p.P) % p.P;
    let kx = col % p.P;
    dst[idx] = src[((b * p.C + c) * p.H + pr * p.P + ky) * p.W + pc * p.P + kx];
}

// src: the prefix tokens [R1, D] (CLS, then registers); dst: the token sequence [B, N, D].
@compute @workgroup_size(256)
fn prefix(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = linear_id(gid, nwg, 256u);
    let per = p.R1 * p.D;
    if (idx >= p.B * per) {
        return;
    }
    let b = idx / per;
    let e = idx % per;
    dst[b * p.N * p.D + e] = src[e];
}
