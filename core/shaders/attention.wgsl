// Multi-head attention softmax(rope(q)·rope(k)ᵀ·scale)·v over all tokens of an image, no mask,
// reading q, k, v from the fused qkv buffer [B·N, 3·D] and writing [B·N, D]. The 2-D RoPE of the
// patch tokens (rows R1.., never CLS/registers, never v) is applied while q and each K tile are
// loaded, from the cos/sin tables [Np, HD] that `rope::tables` builds:
//   out[e] = x[e]·cos[e] + rot[e]·sin[e],  rot[e] = −x[e + HD/2] (e < HD/2), x[e − HD/2] otherwise.
// One invocation per query, 64 queries per workgroup; K/V tiles of TK keys are staged in workgroup
// memory; the softmax is online (running max and sum), so no N×N score matrix exists anywhere.
// q and the accumulator are vec4 lanes (scalar private arrays of head-dim length were miscompiled
// by lavapipe past 16 key tiles).
//
// HD (head dim, a multiple of 4) and TK (keys per tile) are substituted when the pipeline is
// built, and one of the two access sections below is kept: `vec4` (HD % 8 == 0, so every row,
// head and rotate_half partner starts on a vec4 boundary: 16-byte loads) or `scalar` (any HD % 4
// == 0). Both define ld (4 consecutive floats of qkv from a float index), rot (the rotate_half
// partners of those 4 floats), cs/sn (4 table entries) and st (4 output floats).

struct Params {
    b: u32,
    n: u32,
    heads: u32,
    d: u32,
    scale: f32,
    // prefix tokens (CLS + registers): rows below R1 are not rotated
    r1: u32,
    // the key tiles are split into `splits` ranges of `tps` tiles, one per workgroup (z = image
    // · splits + split); with splits > 1 each writes its partial (m, l, acc) to `part`, and
    // `merge` combines them (flash-decoding: more workgroups when batch · heads is small)
    splits: u32,
    tps: u32,
}

const HD: u32 = {{HD}}u;
const HD4: u32 = HD / 4u;
const HALF: u32 = HD / 2u;
const TK: u32 = {{TK}}u;
const WG: u32 = 64u;

@group(0) @binding(0) var<uniform> p: Params;

//#vec4
@group(0) @binding(1) var<storage, read> qkv: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> cos_t: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> sin_t: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> out: array<vec4<f32>>;

fn ld(i: u32) -> vec4<f32> {
    return qkv[i / 4u];
}

// i = head start + e0 with e0 a multiple of 4: the partners are 4 consecutive floats too
fn rot(head: u32, e0: u32) -> vec4<f32> {
    if (e0 < HALF) {
        return -qkv[(head + e0 + HALF) / 4u];
    }
    return qkv[(head + e0 - HALF) / 4u];
}

fn cs(i: u32) -> vec4<f32> {
    return cos_t[i / 4u];
}

fn sn(i: u32) -> vec4<f32> {
    return sin_t[i / 4u];
}

fn st(i: u32, v: vec4<f32>) {
    out[i / 4u] = v;
}
//#scalar
@group(0) @binding(1) var<storage, read> qkv: array<f32>;
@group(0) @binding(2) var<storage, read> cos_t: array<f32>;
@group(0) @binding(3) var<storage, read> sin_t: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

fn ld(i: u32) -> vec4<f32> {
    return vec4<f32>(qkv[i], qkv[i + 1u], qkv[i + 2u], qkv[i + 3u]);
}

fn rot1(head: u32, e: u32) -> f32 {
    if (e < HALF) {
        return -qkv[head + e + HALF];
    }
    return qkv[head + e - HALF];
}

fn rot(head: u32, e0: u32) -> vec4<f32> {
    return vec4<f32>(rot1(head, e0), rot1(head, e0 + 1u), rot1(head, e0 + 2u), rot1(head, e0 + 3u));
}

fn cs(i: u32) -> vec4<f32> {
    return vec4<f32>(cos_t[i], cos_t[i + 1u], cos_t[i + 2u], cos_t[i + 3u]);
}

fn sn(i: u32) -> vec4<f32> {
    return vec4<f32>(sin_t[i], sin_t[i + 1u], sin_t[i + 2u], sin_t[i + 3u]);
}

fn st(i: u32, v: vec4<f32>) {
    out[i] = v.x;
    out[i + 1u] = v.y;
    out[i + 2u] = v.z;
    out[i + 3u] = v.w;
}
//#end

// Lanes e0..e0+3 of the q or k head starting at float `head` of token `tok`, rotated when `tok`
// is a patch token.
fn load_rope(head: u32, tok: u32, e0: u32) -> vec4<f32> {
    let x = ld(head + e0);
    if (tok < p.r1) {
        return x;
    }
    let t = (tok - p.r1) * HD + e0;
    return x * cs(t) + rot(head, e0) * sn(t);
}

// partial softmax states [B, heads, N, splits, HD + 2]: m, l, acc
@group(0) @binding(5) var<storage, read_write> part: array<f32>;

fn part_base(b: u32, h: u32, qi: u32, sp: u32) -> u32 {
    return (((b * p.heads + h) * p.n + qi) * p.splits + sp) * (HD + 2u);
}

// K and V tiles, four head-dim lanes per vec4
var<workgroup> Ks: array<vec4<f32>, TK * HD4>;
var<workgroup> Vs: array<vec4<f32>, TK * HD4>;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let h = wg.y;
    let b = wg.z / p.splits;
    let sp = wg.z % p.splits;
    let qi = wg.x * WG + li;
    let valid = qi < p.n;
    let stride = 3u * p.d;
    let img = b * p.n;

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
            q[c] = load_rope(qb, qi, 4u * c) * p.scale;
        }
    }
    var m = -3.0e38;
    var l = 0.0;

    let tiles = (p.n + TK - 1u) / TK;
    let t_end = min(tiles, (sp + 1u) * p.tps);
    for (var t = sp * p.tps; t < t_end; t++) {
        for (var e = li; e < TK * HD4; e += WG) {
            let kj = t * TK + e / HD4;
            var kv = vec4<f32>(0.0);
            var vv = vec4<f32>(0.0);
            if (kj < p.n) {
                let kb = (img + kj) * stride + p.d + h * HD;
                let e0 = 4u * (e % HD4);
                kv = load_rope(kb, kj, e0);
                vv = ld(kb + p.d + e0);
            }
            Ks[e] = kv;
            Vs[e] = vv;
        }
        workgroupBarrier();
        if (valid) {
            let n_here = min(TK, p.n - t * TK);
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

    if (valid && p.splits == 1u) {
        let ob = (img + qi) * p.d + h * HD;
        let inv = 1.0 / l;
        for (var c = 0u; c < HD4; c++) {
            st(ob + 4u * c, acc[c] * inv);
        }
    } else if (valid) {
        let pb = part_base(b, h, qi, sp);
        part[pb] = m;
        part[pb + 1u] = l;
        for (var c = 0u; c < HD4; c++) {
            let a = acc[c];
            part[pb + 2u + 4u * c] = a.x;
            part[pb + 3u + 4u * c] = a.y;
            part[pb + 4u + 4u * c] = a.z;
            part[pb + 5u + 4u * c] = a.w;
        }
    }
}

// One invocation per (image, head, query): out = Σ_s acc_s·e^(m_s − M) / Σ_s l_s·e^(m_s − M),
// M = max_s m_s (an empty split has m = −3e38, l = 0 and adds nothing).
@compute @workgroup_size(64)
fn merge(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = linear_id(gid, nwg, 64u);
    if (idx >= p.b * p.heads * p.n) {
        return;
    }
    let qi = idx % p.n;
    let h = (idx / p.n) % p.heads;
    let b = idx / (p.n * p.heads);
    var mx = -3.0e38;
    for (var sp = 0u; sp < p.splits; sp++) {
        mx = max(mx, part[part_base(b, h, qi, sp)]);
    }
    var l = 0.0;
    for (var sp = 0u; sp < p.splits; sp++) {
        let pb = part_base(b, h, qi, sp);
        l += part[pb + 1u] * exp(part[pb] - mx);
    }
    let inv = 1.0 / l;
    let ob = (b * p.n + qi) * p.d + h * HD;
    for (var c = 0u; c < HD4; c++) {
        var o = vec4<f32>(0.0);
        for (var sp = 0u; sp < p.splits; sp++) {
            let pb = part_base(b, h, qi, sp);
            let w = exp(part[pb] - mx) * inv;
            let a = pb + 2u + 4u * c;
            o += w * vec4<f32>(part[a], part[a + 1u], part[a + 2u], part[a + 3u]);
        }
        st(ob + 4u * c, o);
    }
}
