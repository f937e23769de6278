// k-means scores against a bank, for a block of 64 tokens per workgroup:
//   score_k(z) = zᵀ·B_k − hn_k        (hn_k = ½‖B_k‖² for k-means, 0 for plain logits)
// tokens [N, C] (already standardised and ℓ2-normalised on the host) and bank [K, C] row-major.
// The GEMM is the teacher kernel's (teacher.wgsl): the workgroup walks the bank in tiles of 64
// prototypes, streams C through workgroup memory 16 channels at a time, and every thread
// accumulates a 4 tokens × 4 prototypes block of zᵀB in four named vec4s, summing each 16-channel
// stage separately before adding it to the running sums.
//   MODE = 0: the assignment. Each thread keeps the best (score, k) of its 4 tokens over the
//             prototypes it has seen; the 16 threads that share a token merge them (highest score,
//             ties to the smallest k) and write out[2n] = score, out[2n + 1] = f32(k).
//   MODE = 1: every score, out[n·K + k] (k-means++ candidate distances, readout logits).
// A token's arithmetic does not depend on which block or launch holds it, so results do not
// depend on how the tokens are chunked. Ragged N, K, C are zero-padded; padded prototypes never win.

struct Params {
    n: u32,
    k: u32,
    c: u32,
    _pad0: u32,
}

override MODE: u32 = 0u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> tokens: array<f32>;
@group(0) @binding(2) var<storage, read> bank: array<f32>;
@group(0) @binding(3) var<storage, read> hn: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

const BN: u32 = 64u;
const BK: u32 = 64u;
const BC: u32 = 16u;
const NEG: f32 = -3.0e38;
// "no prototype yet": larger than any k
const NONE: u32 = 0xffffffffu;

// [BC][BN / 4] and [BC][BK / 4]: one vec4 holds four consecutive tokens (Zs) or prototypes (Bs).
// Reused for the final merge of the argmax states.
var<workgroup> Zs: array<vec4<f32>, 256>;
var<workgroup> Bs: array<vec4<f32>, 256>;
var<workgroup> Ks: array<vec4<u32>, 256>;

// Is (s, k) better than (bs, bk)? Higher score, ties to the smaller index.
fn better(s: f32, k: u32, bs: f32, bk: u32) -> bool {
    return s > bs || (s == bs && k < bk);
}

struct Best {
    s: vec4<f32>,
    k: vec4<u32>,
}

// Folds the scores x of one token against prototypes kb..kb+3 into its (score, k) state i.
fn fold(x: vec4<f32>, kb: u32, s: f32, k: u32) -> vec2<u32> {
    var bs = s;
    var bk = k;
    for (var j = 0u; j < 4u; j++) {
        if (kb + j < p.k && better(x[j], kb + j, bs, bk)) {
            bs = x[j];
            bk = kb + j;
        }
    }
    return vec2<u32>(bitcast<u32>(bs), bk);
}

fn put_scores(n: u32, kb: u32, x: vec4<f32>) {
    if (n >= p.n) {
        return;
    }
    for (var j = 0u; j < 4u; j++) {
        if (kb + j < p.k) {
            out[n * p.k + kb + j] = x[j];
        }
    }
}

@compute @workgroup_size(16, 16)
fn main(@builtin(workgroup_id) wg: vec3<u32>,
        @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_id) lid: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let n0 = (wg.x + wg.y * nwg.x) * BN;
    if (n0 >= p.n) {
        return;
    }
    // staging: thread li loads channels lc..lc+3 of token row lr and of prototype row lr
    let lr = li / 4u;
    let lc = (li % 4u) * 4u;
    let zrow = n0 + lr;
    // compute: thread (x, y) owns tokens t0..t0+3 and, in each tile, prototypes kb..kb+3
    let t0 = n0 + lid.y * 4u;
    let ktiles = (p.k + BK - 1u) / BK;
    let ctiles = (p.c + BC - 1u) / BC;

    var best: Best;
    best.s = vec4<f32>(NEG);
    best.k = vec4<u32>(NONE);

    for (var kt = 0u; kt < ktiles; kt++) {
        let brow = kt * BK + lr;
        var acc0 = vec4<f32>(0.0);
        var acc1 = vec4<f32>(0.0);
        var acc2 = vec4<f32>(0.0);
        var acc3 = vec4<f32>(0.0);
        for (var ct = 0u; ct < ctiles; ct++) {
            let c0 = ct * BC + lc;
            for (var i = 0u; i < 4u; i++) {
                let c = c0 + i;
                var zv = 0.0;
                var bv = 0.0;
                if (c < p.c) {
                    if (zrow < p.n) {
                        zv = tokens[zrow * p.c + c];
                    }
                    if (brow < p.k) {
                        bv = bank[brow * p.c + c];
                    }
                }
                Zs[(lc + i) * 16u + lr / 4u][lr % 4u] = zv;
                Bs[(lc + i) * 16u + lr / 4u][lr % 4u] = bv;
            }
            workgroupBarrier();
            var q0 = vec4<f32>(0.0);
            var q1 = vec4<f32>(0.0);
            var q2 = vec4<f32>(0.0);
            var q3 = vec4<f32>(0.0);
            for (var k = 0u; k < BC; k++) {
                let a = Zs[k * 16u + lid.y];
                let b = Bs[k * 16u + lid.x];
                q0 += a.x * b;
                q1 += a.y * b;
                q2 += a.z * b;
                q3 += a.w * b;
            }
            acc0 += q0;
            acc1 += q1;
            acc2 += q2;
            acc3 += q3;
            workgroupBarrier();
        }
        let kb = kt * BK + lid.x * 4u;
        if (kb < p.k) {
            var h4 = vec4<f32>(0.0);
            for (var j = 0u; j < 4u; j++) {
                if (kb + j < p.k) {
                    h4[j] = hn[kb + j];
                }
            }
            let x0 = acc0 - h4;
            let x1 = acc1 - h4;
            let x2 = acc2 - h4;
            let x3 = acc3 - h4;
            if (MODE == 1u) {
                put_scores(t0, kb, x0);
                put_scores(t0 + 1u, kb, x1);
                put_scores(t0 + 2u, kb, x2);
                put_scores(t0 + 3u, kb, x3);
            } else {
                let b0 = fold(x0, kb, best.s.x, best.k.x);
                let b1 = fold(x1, kb, best.s.y, best.k.y);
                let b2 = fold(x2, kb, best.s.z, best.k.z);
                let b3 = fold(x3, kb, best.s.w, best.k.w);
                best.s = bitcast<vec4<f32>>(vec4<u32>(b0.x, b1.x, b2.x, b3.x));
                best.k = vec4<u32>(b0.y, b1.y, b2.y, b3.y);
            }
        }
    }

    if (MODE == 0u) {
        // merge the 16 states of each token (threads lid.x = 0..15 of row lid.y)
        Zs[li] = best.s;
        Ks[li] = best.k;
        workgroupBarrier();
        if (lid.x == 0u) {
            var s = vec4<f32>(NEG);
            var k = vec4<u32>(NONE);
            for (var j = 0u; j < 16u; j++) {
                let os = Zs[lid.y * 16u + j];
                let ok = Ks[lid.y * 16u + j];
                for (var i = 0u; i < 4u; i++) {
                    if (better(os[i], ok[i], s[i], k[i])) {
                        s[i] = os[i];
                        k[i] = ok[i];
                    }
                }
            }
            for (var i = 0u; i < 4u; i++) {
                if (t0 + i < p.n) {
                    out[2u * (t0 + i)] = s[i];
                    out[2u * (t0 + i) + 1u] = f32(k[i]);
                }
            }
        }
    }
}
