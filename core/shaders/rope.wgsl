// 2-D rotary position embedding on the q and k of pidx tokens (never CLS, registers or v), in place
// in the fused qkv buffer [B·N, 3·D]. cos/sin: [Np, head_dim] tables (first quarter from the row
// coordinate, second from the column, tiled twice). out[d] = q[d]·cos[d] + rotate_half(q)[d]·sin[d].

struct Params {
    b: u32,
    n: u32,
    r1: u32,
    np: u32,
    heads: u32,
    hd: u32,
    d: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> cos_t: array<f32>;
@group(0) @binding(2) var<storage, read> sin_t: array<f32>;
@group(0) @binding(3) var<storage, read_write> qkv: array<f32>;

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = linear_id(gid, nwg, 256u);
    let half_d = p.hd / 2u;
    // one invocation per (image, pidx, q|k, head, pair)
    let per_patch = 2u * p.heads * half_d;
    if (idx >= p.b * p.np * per_patch) {
        return;
    }
    let bp = idx / per_patch;
    let e = idx % per_patch;
    let b = bp / p.np;
    let pidx = bp % p.np;
    let which = e / (p.heads * half_d);      // 0: q, 1: k
    let h = (e / half_d) % p.heads;
    let j = e % half_d;
    let row = b * p.n + p.r1 + pidx;
    let base = row * 3u * p.d + which * p.d + h * p.hd;
    let x1 = qkv[base + j];
    let x2 = qkv[base + j + half_d];
    let t = pidx * p.hd;
    qkv[base + j] = x1 * cos_t[t + j] - x2 * sin_t[t + j];
    qkv[base + j + half_d] = x2 * cos_t[t + j + half_d] + x1 * sin_t[t + j + half_d];
}
