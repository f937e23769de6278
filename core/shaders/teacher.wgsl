// The teacher readout, fused, for a block of 64 tokens per workgroup:
//   z ← (z − token_mean) / token_std;  z ← z / max(‖z‖₂, 1e-12)
//   logit_k = zᵀ·B_k / exp(log_tau);  α = softmax_k(logit);  f = Σ_k α_k·scores_k
//   d̂ = (f − map_mean) / map_std
// tokens [N, C] and bank [K, C] row-major. The workgroup walks the bank in tiles of 64 prototypes;
// for each tile it streams C through workgroup memory 16 channels at a time (standardised tokens
// and bank rows, 64×16 each), and every thread accumulates a 4 tokens × 4 prototypes block of
// zᵀB in four named vec4s (the GEMM of linear.wgsl). ‖z‖ is summed while the first tile is
// staged; the logits are scaled by 1/(‖z‖·τ) once a tile is complete. Each thread keeps an online
// softmax state (running max m, Σ exp, Σ exp·score) per token over the prototypes it has seen;
// the 16 threads that share a token merge their states at the end. No [N, K] buffer exists unless
// WRITE_ALPHA = 1: then the scaled logits go to `alpha` during the pass and are rewritten as
// exp(logit − m)/Σ once m and Σ are known (each thread rewrites only what it wrote).
// Ragged N, K, C are zero-padded; padded prototypes are masked out of the softmax.

struct Params {
    n: u32,
    k: u32,
    c: u32,
    _pad0: u32,
    inv_tau: f32,
    map_mean: f32,
    map_std: f32,
    _pad1: u32,
}

override WRITE_ALPHA: u32 = 0u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> tokens: array<f32>;
@group(0) @binding(2) var<storage, read> tmean: array<f32>;
@group(0) @binding(3) var<storage, read> tstd: array<f32>;
@group(0) @binding(4) var<storage, read> bank: array<f32>;
@group(0) @binding(5) var<storage, read> scores: array<f32>;
@group(0) @binding(6) var<storage, read_write> dhat: array<f32>;
@group(0) @binding(7) var<storage, read_write> alpha: array<f32>;

const BN: u32 = 64u;
const BK: u32 = 64u;
const BC: u32 = 16u;
const NEG: f32 = -3.0e38;

// [BC][BN / 4] and [BC][BK / 4]: one vec4 holds four consecutive tokens (Zs) or prototypes (Bs).
// Reused for the final merge of the softmax states.
var<workgroup> Zs: array<vec4<f32>, 256>;
var<workgroup> Bs: array<vec4<f32>, 256>;
// ‖z‖² partials: four stagers per token
var<workgroup> red: array<f32, 256>;
// 1 / max(‖z‖, 1e-12) for the block's tokens, four per vec4
var<workgroup> inv_norm: array<vec4<f32>, 16>;

// One online-softmax step for one token over (up to) four prototypes.
// st = (running max, Σ exp(logit − max), Σ exp(logit − max)·score).
fn online(x: vec4<f32>, valid: vec4<bool>, s4: vec4<f32>, st: vec3<f32>) -> vec3<f32> {
    let xm = select(vec4<f32>(NEG), x, valid);
    let mn = max(st.x, max(max(xm.x, xm.y), max(xm.z, xm.w)));
    let e = select(vec4<f32>(0.0), exp(xm - vec4<f32>(mn)), valid);
    let corr = exp(st.x - mn);
    return vec3<f32>(mn, st.y * corr + dot(e, vec4<f32>(1.0)), st.z * corr + dot(e, s4));
}

fn put_logits(n: u32, kb: u32, x: vec4<f32>) {
    if (n >= p.n) {
        return;
    }
    for (var j = 0u; j < 4u; j++) {
        if (kb + j < p.k) {
            alpha[n * p.k + kb + j] = x[j];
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

    var st0 = vec3<f32>(NEG, 0.0, 0.0);
    var st1 = vec3<f32>(NEG, 0.0, 0.0);
    var st2 = vec3<f32>(NEG, 0.0, 0.0);
    var st3 = vec3<f32>(NEG, 0.0, 0.0);
    var sq = 0.0;

    for (var kt = 0u; kt < ktiles; kt++) {
        let brow = kt * BK + lr;
        var acc0 = vec4<f32>(0.0);
        var acc1 = vec4<f32>(0.0);
        var acc2 = vec4<f32>(0.0);
        var acc3 = vec4<f32>(0.0);
        for (var ct = 0u; ct < ctiles; ct++) {
            let c0 = ct * BC + lc;
            var qs = 0.0;
            for (var i = 0u; i < 4u; i++) {
                let c = c0 + i;
                var zv = 0.0;
                var bv = 0.0;
                if (c < p.c) {
                    if (zrow < p.n) {
                        zv = (tokens[zrow * p.c + c] - tmean[c]) / tstd[c];
                    }
                    if (brow < p.k) {
                        bv = bank[brow * p.c + c];
                    }
                }
                qs += zv * zv;
                Zs[(lc + i) * 16u + lr / 4u][lr % 4u] = zv;
                Bs[(lc + i) * 16u + lr / 4u][lr % 4u] = bv;
            }
            sq += qs;
            workgroupBarrier();
            // a partial sum per 16-channel stage, added to the running sums: blocked summation
            // keeps the f32 error of C = 8192-long dot products near that of 512-long ones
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
        if (kt == 0u) {
            red[li] = sq;
            workgroupBarrier();
            if (li < BN) {
                let s = red[4u * li] + red[4u * li + 1u] + red[4u * li + 2u] + red[4u * li + 3u];
                inv_norm[li / 4u][li % 4u] = 1.0 / max(sqrt(s), 1e-12);
            }
            workgroupBarrier();
        }
        let sc = inv_norm[lid.y] * p.inv_tau;
        let kb = kt * BK + lid.x * 4u;
        if (kb < p.k) {
            let valid = vec4<u32>(kb, kb + 1u, kb + 2u, kb + 3u) < vec4<u32>(p.k);
            var s4 = vec4<f32>(0.0);
            for (var j = 0u; j < 4u; j++) {
                if (kb + j < p.k) {
                    s4[j] = scores[kb + j];
                }
            }
            let x0 = acc0 * sc.x;
            let x1 = acc1 * sc.y;
            let x2 = acc2 * sc.z;
            let x3 = acc3 * sc.w;
            st0 = online(x0, valid, s4, st0);
            st1 = online(x1, valid, s4, st1);
            st2 = online(x2, valid, s4, st2);
            st3 = online(x3, valid, s4, st3);
            if (WRITE_ALPHA == 1u) {
                put_logits(t0, kb, x0);
                put_logits(t0 + 1u, kb, x1);
                put_logits(t0 + 2u, kb, x2);
                put_logits(t0 + 3u, kb, x3);
            }
        }
    }

    // merge the 16 states of each token: common max, then the sums rescaled to it
    let mine = vec4<f32>(st0.x, st1.x, st2.x, st3.x);
    Zs[li] = mine;
    workgroupBarrier();
    var mx = vec4<f32>(NEG);
    for (var j = 0u; j < 16u; j++) {
        mx = max(mx, Zs[lid.y * 16u + j]);
    }
    let r = exp(mine - mx);
    workgroupBarrier();
    Zs[li] = vec4<f32>(st0.y, st1.y, st2.y, st3.y) * r;
    Bs[li] = vec4<f32>(st0.z, st1.z, st2.z, st3.z) * r;
    workgroupBarrier();
    var l = vec4<f32>(0.0);
    var f = vec4<f32>(0.0);
    for (var j = 0u; j < 16u; j++) {
        l += Zs[lid.y * 16u + j];
        f += Bs[lid.y * 16u + j];
    }
    if (lid.x == 0u) {
        let d = (f / l - vec4<f32>(p.map_mean)) / p.map_std;
        for (var i = 0u; i < 4u; i++) {
            if (t0 + i < p.n) {
                dhat[t0 + i] = d[i];
            }
        }
    }
    if (WRITE_ALPHA == 1u) {
        let inv_l = 1.0 / l;
        for (var i = 0u; i < 4u; i++) {
            let n = t0 + i;
            if (n < p.n) {
                for (var kt = 0u; kt < ktiles; kt++) {
                    let kb = kt * BK + lid.x * 4u;
                    for (var j = 0u; j < 4u; j++) {
                        let k = kb + j;
                        if (k < p.k) {
                            let idx = n * p.k + k;
                            alpha[idx] = exp(alpha[idx] - mx[i]) * inv_l[i];
                        }
                    }
                }
            }
        }
    }
}
