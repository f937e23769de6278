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
const HD4: u32 = HD / 4u;
const TK: u32 = {{TK}}u;
const WG: u32 = 64u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> qkv: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

// K and V tiles, four head-dim lanes per vec4
var<workgroup> Ks: array<vec4<f32>, TK * HD4>;
var<workgroup> Vs: array<vec4<f32>, TK * HD4>;

fn load4(i: u32) -> vec4<f32> {
    return vec4<f32>(qkv[i], qkv[i + 1u], qkv[i + 2u], qkv[i + 3u]);
}

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let h = wg.y;
    let b = wg.z;
    let qi = wg.x * WG + li;
    let valid = qi < p.N;
    let stride = 3u * p.D;
    let img = b * p.N;

    var q: array<vec4<f32>, HD4>;
    var acc: array<vec4<f32>, HD4>;
    var s: array<f32, TK>;
    for (var c = 0u; c < HD4; c++) {
        acc[c] = vec4<f32>(0.0);
        q[c] = vec4<f32>(0.0);
    }
    if (valid) {
        let qb = (img + qi) * stride + h * HD;
        for (var c = 0u; c < HD4; c++) {
            q[c] = load4(qb + 4u * c) * p.scale;
        }
    }
    var m = -3.0e38;
    var l = 0.0;

    let tiles = (p.N + TK - 1u) / TK;
    for (var t = 0u; t < tiles; t++) {
        for (var e = li; e < TK * HD4; e += WG) {
            let kj = t * TK + e / HD4;
            var kv = vec4<f32>(0.0);
            var vv = vec4<f32>(0.0);
            if (kj < p.N) {
                let kb = (img + kj) * stride + h * HD + 4u * (e % HD4);
                kv = load4(kb + p.D);
                vv = load4(kb + 2u * p.D);
            }
            Ks[e] = kv;
            Vs[e] = vv;
        }
        workgroupBarrier();
        if (valid) {
            let n_here = min(TK, p.N - t * TK);
            var mt = m;
            for (var j = 0u; j < n_here; j++) {
                var dot4 = vec4<f32>(0.0);
                for (var c = 0u; c < HD4; c++) {
                    dot4 += q[c] * Ks[j * HD4 + c];
                }
                let sj = dot4.x + dot4.y + dot4.z + dot4.w;
                s[j] = sj;
                mt = max(mt, sj);
            }
            let corr = exp(m - mt);
            l = l * corr;
            for (var c = 0u; c < HD4; c++) {
                acc[c] = acc[c] * corr;
            }
            for (var j = 0u; j < n_here; j++) {
                let pj = exp(s[j] - mt);
                l += pj;
                for (var c = 0u; c < HD4; c++) {
                    acc[c] += pj * Vs[j * HD4 + c];
                }
            }
            m = mt;
        }
        workgroupBarrier();
    }

    if (valid) {
        let ob = (img + qi) * p.D + h * HD;
        let inv = 1.0 / l;
        for (var c = 0u; c < HD4; c++) {
            let o = acc[c] * inv;
            out[ob + 4u * c] = o.x;
            out[ob + 4u * c + 1u] = o.y;
            out[ob + 4u * c + 2u] = o.z;
            out[ob + 4u * c + 3u] = o.w;
        }
    }
}
