// Token embedding. `patchify` unfolds the normalized image [B, C, H, W] into patch rows
// [B·Hp·Wp, C·P·P] ordered [channel][ky][kx] (the Conv2d weight's flattening), so the patch
// embedding is one GEMM. `prefix` writes the CLS and register tokens at the head of each sequence.

struct Params {
    b: u32,
    c: u32,
    h: u32,
    w: u32,
    p: u32,
    hp: u32,
    wp: u32,
    n: u32,   // tokens per image (prefix + patches)
    r1: u32,  // prefix tokens: 1 + registers
    d: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

@compute @workgroup_size(256)
fn patchify(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = linear_id(gid, nwg, 256u);
    let cols = p.c * p.p * p.p;
    let np = p.hp * p.wp;
    if (idx >= p.b * np * cols) {
        return;
    }
    let row = idx / cols;
    let col = idx % cols;
    let b = row / np;
    let pidx = row % np;
    let pr = pidx / p.wp;
    let pc = pidx % p.wp;
    let c = col / (p.p * p.p);
    let ky = (col / p.p) % p.p;
    let kx = col % p.p;
    dst[idx] = src[((b * p.c + c) * p.h + pr * p.p + ky) * p.w + pc * p.p + kx];
}

// src: the prefix tokens [R1, D] (CLS, then registers); dst: the token sequence [B, N, D].
@compute @workgroup_size(256)
fn prefix(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = linear_id(gid, nwg, 256u);
    let per = p.r1 * p.d;
    if (idx >= p.b * per) {
        return;
    }
    let b = idx / per;
    let e = idx % per;
    dst[b * p.n * p.d + e] = src[e];
}
