// y = epilogue(x · wᵀ + bias): x [M, K] row-major, w [N, K] row-major (torch Linear layout).
// 64×64 output tile per workgroup, 16×16 threads, each thread a 4×4 block held in four named vec4
// accumulators; K is staged through workgroup memory 16 at a time. Ragged M, N, K are zero-padded.
//
// Output rows may be scattered: row r is written to (r / rows_per_group) * group_stride
// + group_offset + r % rows_per_group, so the patch embedding writes straight into the token
// sequence behind the CLS and register tokens.
//
// EPI: 0 = bias, 1 = bias + GELU, 2 = y += gamma ⊙ (acc + bias) (LayerScale + residual),
//      3 = bias + SiLU.

struct Params {
    m: u32,
    n: u32,
    k: u32,
    rows_per_group: u32,
    group_stride: u32,
    group_offset: u32,
    _pad0: u32,
    _pad1: u32,
}

override EPI: u32 = 0u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> gamma: array<f32>;
@group(0) @binding(5) var<storage, read_write> y: array<f32>;

const BM: u32 = 64u;
const BN: u32 = 64u;
const BK: u32 = 16u;

// [BK][BM / 4] and [BK][BN / 4]: one vec4 holds four consecutive rows (A) or columns (B).
var<workgroup> As: array<vec4<f32>, 256>;
var<workgroup> Bs: array<vec4<f32>, 256>;

fn out_row(r: u32) -> u32 {
    return (r / p.rows_per_group) * p.group_stride + p.group_offset + r % p.rows_per_group;
}

fn store(r: u32, c0: u32, v: vec4<f32>) {
    if (r >= p.m) {
        return;
    }
    let base = out_row(r) * p.n;
    for (var j = 0u; j < 4u; j++) {
        let c = c0 + j;
        if (c < p.n) {
            let t = v[j] + bias[c];
            let idx = base + c;
            if (EPI == 1u) {
                y[idx] = gelu(t);
            } else if (EPI == 2u) {
                y[idx] = y[idx] + gamma[c] * t;
            } else if (EPI == 3u) {
                y[idx] = silu(t);
            } else {
                y[idx] = t;
            }
        }
    }
}

@compute @workgroup_size(16, 16)
fn main(@builtin(workgroup_id) wg: vec3<u32>,
        @builtin(local_invocation_id) lid: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let row0 = wg.y * BM;
    let col0 = wg.x * BN;
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);

    // Each of the 256 threads stages 4 consecutive k of one row of A and one row of B.
    let lr = li / 4u;
    let lk = (li % 4u) * 4u;
    let ar = row0 + lr;
    let bc = col0 + lr;
    let tiles = (p.k + BK - 1u) / BK;
    for (var t = 0u; t < tiles; t++) {
        let k0 = t * BK + lk;
        for (var i = 0u; i < 4u; i++) {
            let k = k0 + i;
            var av = 0.0;
            var bv = 0.0;
            if (k < p.k) {
                if (ar < p.m) {
                    av = x[ar * p.k + k];
                }
                if (bc < p.n) {
                    bv = w[bc * p.k + k];
                }
            }
            As[(lk + i) * 16u + lr / 4u][lr % 4u] = av;
            Bs[(lk + i) * 16u + lr / 4u][lr % 4u] = bv;
        }
        workgroupBarrier();
        for (var k = 0u; k < BK; k++) {
            let a = As[k * 16u + lid.y];
            let b = Bs[k * 16u + lid.x];
            acc0 += a.x * b;
            acc1 += a.y * b;
            acc2 += a.z * b;
            acc3 += a.w * b;
        }
        workgroupBarrier();
    }

    let r = row0 + lid.y * 4u;
    let c = col0 + lid.x * 4u;
    store(r, c, acc0);
    store(r + 1u, c, acc1);
    store(r + 2u, c, acc2);
    store(r + 3u, c, acc3);
}
