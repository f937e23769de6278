// Multi-head attention softmax(q·kᵀ·scale)·v over all tokens of an image, no mask, reading q, k, v
// from the fused qkv buffer [B·N, 3·D] and writing [B·N, D]. One invocation per query, 64 queries
// per workgroup; K/V tiles of TK keys are staged in workgroup memory; the softmax is online
// (running max and sum), so no N×N score matrix exists anywhere.
// HD (head dim) and TK (keys per tile) are substituted when the pipeline is built.

struct Params {
    B: u32,
    N: u32,
    heads: u32,
    D: u32,
    scale: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

const HD: u32 = {{HD}}u;
const TK: u32 = {{TK}}u;
const WG: u32 = 64u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> qkv: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

var<workgroup> Ks: array<f32, TK * HD>;
var<workgroup> Vs: array<f32, TK * HD>;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let h = wg.y;
    let b = wg.z;
    let qi = wg.x * WG + li;
    let valid = qi < p.N;
    let stride = 3u * p.D;
    let img = b * p.N;

    var q: array<f32, HD>;
    var acc: array<f32, HD>;
    var s: array<f32, TK>;
    if (valid) {
        let qb = (img + qi) * stride + h * HD;
        for (var d = 0u; d < HD; d++) {
            q[d] = qkv[qb + d] * p.scale;
            acc[d] = 0.0;
        }
    }
    var m = -3.0e38;
    var l = 0.0;

    let tiles = (p.N + TK - 1u) / TK;
    for (var t = 0u; t < tiles; t++) {
        for (var e = li; e < TK * HD; e += WG) {
            let kj = t * TK + e / HD;
            var kv = 0.0;
            var vv = 0.0;
            if (kj < p.N) {
                let kb = (img + kj) * stride + h * HD + e % HD;
                kv = qkv[kb + p.D];
                vv = qkv[kb + 2u * p.D];
            }
            Ks[e] = kv;
            Vs[e] = vv;
        }
        workgroupBarrier();
        if (valid) {
            let n_here = min(TK, p.N - t * TK);
            var mt = m;
            for (var j = 0u; j < n_here; j++) {
                var dot = 0.0;
                for (var d = 0u; d < HD; d++) {
                    dot += q[d] * Ks[j * HD + d];
                }
                s[j] = dot;
                mt = max(mt, dot);
            }
            let corr = exp(m - mt);
            l = l * corr;
            for (var d = 0u; d < HD; d++) {
                acc[d] = acc[d] * corr;
            }
            for (var j = 0u; j < n_here; j++) {
                let pj = exp(s[j] - mt);
                l += pj;
                for (var d = 0u; d < HD; d++) {
                    acc[d] += pj * Vs[j * HD + d];
                }
            }
            m = mt;
        }
        workgroupBarrier();
    }

    if (valid) {
        let ob = (img + qi) * p.D + h * HD;
        let inv = 1.0 / l;
        for (var d = 0u; d < HD; d++) {
            out[ob + d] = acc[d] * inv;
        }
    }
}
