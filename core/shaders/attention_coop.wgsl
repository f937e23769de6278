enable f16;
//#coop
enable wgpu_cooperative_matrix;
//#end

// Flash attention on cooperative matrices (tensor cores): the semantics, bindings and partials
// layout of attention.wgsl (softmax(rope(q)·rope(k)ᵀ·scale)·v per image and head, no mask; q, k,
// v read from the fused qkv buffer [B·N, 3·D]; out [B·N, D]; with splits > 1 the partial (m, l,
// acc) rows [B, heads, N, splits, HD + 2] that attention.wgsl's `merge` combines).
//
// One workgroup: 64 queries of one head of one image (and one key range); subgroups 0..3 own 16
// queries each (the workgroup has 4 × the adapter's largest subgroup size invocations, WG,
// substituted, so at least four subgroups exist; any beyond four only stage). f16 operands,
// f32 accumulation:
//   Q (RoPE applied, scale folded in, rounded to f16) is staged once, 32 rows at a time, through
//   the K/V tile KVs and kept in registers: HD/16 A matrices per subgroup (the declarations,
//   loads and products of those are generated for HD in coop_attention.rs).
//   Per tile of 16 keys: K (RoPE) and V staged as f16 into KVs rows 0..15 and 16..31;
//   S = Q·Kᵀ (16×16 per subgroup; B = Kᵀ is K read column-major) → Ss (f32);
//   online softmax, one invocation per query row (li < 64): new max, P = exp(S − m) as f16 into
//   Ps (zero past the last key), alpha = exp(m_old − m_new), l += Σ P, its O row scaled by alpha;
//   O += P·V per 16-dim block: the O block loaded as the C matrix from Os, stored back.
//   Barriers between the phases; every barrier is in uniform control flow.
// At the end each row's m and l go through Ss so that all invocations write out = O / l (or the
// partials) with consecutive invocations on consecutive floats.
//
// HD: head dim, a multiple of 16 (substituted). Sections: `coop` is the real kernel; `emul`
// replaces only the matrix steps (Q into registers, S = Q·Kᵀ, O += P·V) by scalar loops over the
// same workgroup memory (Q kept per row in a private vec4 array), so that staging, RoPE, the
// softmax, the rescaling and the partials run on adapters without cooperative matrices.

struct Params {
    b: u32,
    n: u32,
    heads: u32,
    d: u32,
    scale: f32,
    r1: u32,
    splits: u32,
    // key tiles (of TK = 16 keys) per split
    tps: u32,
}

const HD: u32 = {{HD}}u;
const HD4: u32 = HD / 4u;
const HALF: u32 = HD / 2u;
const WG: u32 = {{WG}}u;
const TK: u32 = 16u;
const QW: u32 = 64u;
// row strides (elements), padded by 16 bytes: every 16×16 block starts on a 16-byte boundary
const KS: u32 = HD + 8u;
const SS: u32 = TK + 4u;
const PS: u32 = TK + 8u;
const OS: u32 = HD + 4u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> qkv: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> cos_t: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> sin_t: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;
@group(0) @binding(5) var<storage, read_write> part: array<f32>;

// 32 rows: K (0..15) and V (16..31) of a key tile, or 32 rows of Q while it is staged
var<workgroup> KVs: array<f16, 32u * KS>;
var<workgroup> Ss: array<f32, QW * SS>;
var<workgroup> Ps: array<f16, QW * PS>;
var<workgroup> Os: array<f32, QW * OS>;

// floats e0..e0+3 of the q or k head starting at float `head` of token `tok` (HD % 16 == 0:
// every row, head and rotate_half partner starts on a vec4), rotated when `tok` is a patch token
fn load_rope(head: u32, tok: u32, e0: u32) -> vec4<f32> {
    let x = qkv[(head + e0) / 4u];
    if (tok < p.r1) {
        return x;
    }
    var r: vec4<f32>;
    if (e0 < HALF) {
        r = -qkv[(head + e0 + HALF) / 4u];
    } else {
        r = qkv[(head + e0 - HALF) / 4u];
    }
    let t = ((tok - p.r1) * HD + e0) / 4u;
    return x * cos_t[t] + r * sin_t[t];
}

fn put4(i: u32, v: vec4<f32>) {
    // clamped to f16's range, as the other f16 kernels stage activations
    let c = clamp(v, vec4<f32>(-65504.0), vec4<f32>(65504.0));
    KVs[i] = f16(c.x);
    KVs[i + 1u] = f16(c.y);
    KVs[i + 2u] = f16(c.z);
    KVs[i + 3u] = f16(c.w);
}

fn part_base(b: u32, h: u32, qi: u32, sp: u32) -> u32 {
    return (((b * p.heads + h) * p.n + qi) * p.splits + sp) * (HD + 2u);
}

@compute @workgroup_size(WG)
@diagnostic(off, derivative_uniformity)
fn main(@builtin(workgroup_id) wg: vec3<u32>,
        @builtin(local_invocation_index) li: u32,
        @builtin(subgroup_id) sg: u32) {
    let h = wg.y;
    let b = wg.z / p.splits;
    let sp = wg.z % p.splits;
    let q0 = wg.x * QW;
    let stride = 3u * p.d;
    let img = b * p.n;
    // the query row this invocation keeps the softmax state of (li < 64)
    let row = li;
    var m = -3.0e38;
    var l = 0.0;

//#coop
{{QDECL}}
//#emul
    var qp: array<vec4<f32>, HD4>;
//#end

    // Q: two rounds of 32 rows through KVs
    for (var r = 0u; r < 2u; r++) {
        for (var e = li; e < 32u * HD4; e += WG) {
            let qi = q0 + 32u * r + e / HD4;
            let e0 = 4u * (e % HD4);
            var v = vec4<f32>(0.0);
            if (qi < p.n) {
                v = load_rope((img + qi) * stride + h * HD, qi, e0) * p.scale;
            }
            put4((e / HD4) * KS + e0, v);
        }
        workgroupBarrier();
//#coop
        if (sg < 4u && sg / 2u == r) {
            let qb = (sg % 2u) * 16u * KS;
{{QLOAD}}
        }
//#emul
        if (row < QW && row / 32u == r) {
            let qb = (row % 32u) * KS;
            for (var c = 0u; c < HD4; c++) {
                let i = qb + 4u * c;
                qp[c] = vec4<f32>(f32(KVs[i]), f32(KVs[i + 1u]), f32(KVs[i + 2u]), f32(KVs[i + 3u]));
            }
        }
//#end
        workgroupBarrier();
    }
    for (var e = li; e < QW * OS; e += WG) {
        Os[e] = 0.0;
    }

    let tiles = (p.n + TK - 1u) / TK;
    let t_end = min(tiles, (sp + 1u) * p.tps);
    for (var t = sp * p.tps; t < t_end; t++) {
        // K (RoPE) and V of 16 keys, zero past the last token
        for (var e = li; e < TK * HD4; e += WG) {
            let j = e / HD4;
            let kj = t * TK + j;
            let e0 = 4u * (e % HD4);
            var kv = vec4<f32>(0.0);
            var vv = vec4<f32>(0.0);
            if (kj < p.n) {
                let kb = (img + kj) * stride + p.d + h * HD;
                kv = load_rope(kb, kj, e0);
                vv = qkv[(kb + p.d + e0) / 4u];
            }
            put4(j * KS + e0, kv);
            put4((TK + j) * KS + e0, vv);
        }
        workgroupBarrier();
        // S = Q·Kᵀ
//#coop
        if (sg < 4u) {
            var s = coop_mat16x16<f32, C>();
{{QK}}
            coopStoreT(s, &Ss[sg * 16u * SS], SS);
        }
//#emul
        if (row < QW) {
            for (var j = 0u; j < TK; j++) {
                var d4 = vec4<f32>(0.0);
                for (var c = 0u; c < HD4; c++) {
                    let i = j * KS + 4u * c;
                    d4 += qp[c] * vec4<f32>(f32(KVs[i]), f32(KVs[i + 1u]), f32(KVs[i + 2u]), f32(KVs[i + 3u]));
                }
                Ss[row * SS + j] = d4.x + d4.y + d4.z + d4.w;
            }
        }
//#end
        workgroupBarrier();
        // online softmax, one invocation per query row
        if (row < QW) {
            let n_here = min(TK, p.n - t * TK);
            var mt = m;
            for (var j = 0u; j < n_here; j++) {
                mt = max(mt, Ss[row * SS + j]);
            }
            let alpha = exp(m - mt);
            var ls = 0.0;
            for (var j = 0u; j < TK; j++) {
                var pj = f16(0.0);
                if (j < n_here) {
                    pj = f16(exp(Ss[row * SS + j] - mt));
                }
                Ps[row * PS + j] = pj;
                ls += f32(pj);
            }
            l = l * alpha + ls;
            m = mt;
            for (var c = 0u; c < HD; c++) {
                Os[row * OS + c] *= alpha;
            }
        }
        workgroupBarrier();
        // O += P·V
//#coop
        if (sg < 4u) {
            let pa = coopLoadT<coop_mat16x16<f16, A>>(&Ps[sg * 16u * PS], PS);
            for (var c = 0u; c < HD; c += 16u) {
                let ob = sg * 16u * OS + c;
                var o = coopLoadT<coop_mat16x16<f32, C>>(&Os[ob], OS);
                let v = coopLoadT<coop_mat16x16<f16, B>>(&KVs[TK * KS + c], KS);
                o = coopMultiplyAdd(pa, v, o);
                coopStoreT(o, &Os[ob], OS);
            }
        }
//#emul
        if (row < QW) {
            for (var c = 0u; c < HD; c++) {
                var acc = Os[row * OS + c];
                for (var j = 0u; j < TK; j++) {
                    acc += f32(Ps[row * PS + j]) * f32(KVs[(TK + j) * KS + c]);
                }
                Os[row * OS + c] = acc;
            }
        }
//#end
        workgroupBarrier();
    }

    // m, l of every row through Ss, then all invocations write the rows out
    if (row < QW) {
        Ss[row * SS] = m;
        Ss[row * SS + 1u] = l;
    }
    workgroupBarrier();
    if (p.splits == 1u) {
        for (var e = li; e < QW * HD; e += WG) {
            let r = e / HD;
            let c = e % HD;
            let qi = q0 + r;
            if (qi < p.n) {
                out[(img + qi) * p.d + h * HD + c] = Os[r * OS + c] / Ss[r * SS + 1u];
            }
        }
    } else {
        for (var e = li; e < QW * (HD + 2u); e += WG) {
            let r = e / (HD + 2u);
            let c = e % (HD + 2u);
            let qi = q0 + r;
            if (qi < p.n) {
                var v: f32;
                if (c < 2u) {
                    v = Ss[r * SS + c];
                } else {
                    v = Os[r * OS + c - 2u];
                }
                part[part_base(b, h, qi, sp) + c] = v;
            }
        }
    }
}
