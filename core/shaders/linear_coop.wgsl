enable f16;
//#coop
enable wgpu_cooperative_matrix;
//#end

// y = epilogue(x · wᵀ + bias) on cooperative matrices (tensor cores): x [M, K] f32 row-major,
// w [N, K] f16 row-major (torch Linear layout; the buffer's byte size rounded up to 16 and zero
// padded, read as vec4<u32> = 8 halves), f32 accumulation, ragged M, N, K zero-padded.
//
// One workgroup computes a 64×64 output tile. K is staged through workgroup memory 32 at a time:
// x converted to f16 into As [64 rows][32 k] (row-major: matrix A), w as is into Bs [64 cols][32 k]
// (= B = wᵀ tile in column-major). Each of the first four subgroups owns a 32×32 quarter of the
// tile: four coop_mat16x16<f32, C> accumulators, two A and two B 16×16 loads per 16 k. The
// workgroup has 4 × the adapter's largest subgroup size invocations (WG, substituted), so at
// least four subgroups exist whatever size the driver picks; any beyond four only stage.
// The accumulators go through a workgroup f32 tile Cs [64][64] to the fused epilogue, which
// writes y with bounds checks and the scattered rows of linear.wgsl:
// row r lands at (r / rows_per_group) * group_stride + group_offset + r % rows_per_group.
//
// EPI: 0 = bias, 1 = bias + GELU, 2 = y += gamma ⊙ (acc + bias), 3 = bias + SiLU (an override constant).
//
// Sections: `coop` is the real kernel; `emul` replaces the three matrix steps (accumulators,
// multiply-add, store to Cs) by scalar loops over the same As/Bs/Cs layout, so that staging, the
// f16 unpacking, the epilogue and the scatter are tested on adapters without cooperative matrices.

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
const WG: u32 = {{WG}}u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<vec4<u32>>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> gamma: array<f32>;
@group(0) @binding(5) var<storage, read_write> y: array<f32>;

const BM: u32 = 64u;
const BN: u32 = 64u;
const BK: u32 = 32u;
// row strides of the workgroup tiles, padded by 16 bytes (fewer bank conflicts; every 16×16
// sub-tile still starts on a 16-byte boundary, as cooperative loads and stores want)
const AS: u32 = BK + 8u;
const CS: u32 = BN + 4u;

var<workgroup> As: array<f16, BM * AS>;
var<workgroup> Bs: array<f16, BN * AS>;
var<workgroup> Cs: array<f32, BM * CS>;

fn out_row(r: u32) -> u32 {
    return (r / p.rows_per_group) * p.group_stride + p.group_offset + r % p.rows_per_group;
}

// half `i` of w (flat index n·K + k), from its vec4<u32> word
fn w_half(i: u32) -> f16 {
    let word = i / 2u;
    let u = w[word / 4u][word % 4u];
    return f16(unpack2x16float(u)[i % 2u]);
}

@compute @workgroup_size(WG)
@diagnostic(off, derivative_uniformity)
fn main(@builtin(workgroup_id) wg: vec3<u32>,
        @builtin(local_invocation_index) li: u32,
        @builtin(subgroup_id) sg: u32) {
    let row0 = wg.y * BM;
    let col0 = wg.x * BN;
    // this subgroup's 32×32 quarter (subgroups ≥ 4 own none)
    let qr = (sg / 2u) * 32u;
    let qc = (sg % 2u) * 32u;
//#coop
    var c00 = coop_mat16x16<f32, C>();
    var c01 = coop_mat16x16<f32, C>();
    var c10 = coop_mat16x16<f32, C>();
    var c11 = coop_mat16x16<f32, C>();
//#emul
    for (var e = li; e < BM * CS; e += WG) {
        Cs[e] = 0.0;
    }
//#end

    // rows of w start on 16-byte boundaries when K % 8 == 0: 8 halves per vec4<u32> load
    let w_vec = p.k % 8u == 0u;
    let tiles = (p.k + BK - 1u) / BK;
    for (var t = 0u; t < tiles; t++) {
        let k0 = t * BK;
        // A: 64 × 32 floats of x, consecutive invocations on consecutive k
        for (var e = li; e < BM * BK; e += WG) {
            let r = e / BK;
            let k = e % BK;
            var v = 0.0;
            if (row0 + r < p.m && k0 + k < p.k) {
                v = x[(row0 + r) * p.k + k0 + k];
            }
            // clamped to f16's range, as the portable f16 GEMM stages activations
            As[r * AS + k] = f16(clamp(v, -65504.0, 65504.0));
        }
        // B: 64 rows of w × 32 k
        if (w_vec) {
            for (var e = li; e < BN * (BK / 8u); e += WG) {
                let n = e / (BK / 8u);
                let k = (e % (BK / 8u)) * 8u;
                var u = vec4<u32>(0u);
                if (col0 + n < p.n && k0 + k < p.k) {
                    u = w[((col0 + n) * p.k + k0 + k) / 8u];
                }
                let b = n * AS + k;
                for (var j = 0u; j < 4u; j++) {
                    let h = unpack2x16float(u[j]);
                    Bs[b + 2u * j] = f16(h.x);
                    Bs[b + 2u * j + 1u] = f16(h.y);
                }
            }
        } else {
            for (var e = li; e < BN * BK; e += WG) {
                let n = e / BK;
                let k = e % BK;
                var h = f16(0.0);
                if (col0 + n < p.n && k0 + k < p.k) {
                    h = w_half((col0 + n) * p.k + k0 + k);
                }
                Bs[n * AS + k] = h;
            }
        }
        workgroupBarrier();
//#coop
        if (sg < 4u) {
            for (var kk = 0u; kk < BK; kk += 16u) {
                let a0 = coopLoadT<coop_mat16x16<f16, A>>(&As[qr * AS + kk], AS);
                let a1 = coopLoadT<coop_mat16x16<f16, A>>(&As[(qr + 16u) * AS + kk], AS);
                // B (k × n) column-major: element (k, n) at Bs[n * AS + k]
                let b0 = coopLoad<coop_mat16x16<f16, B>>(&Bs[qc * AS + kk], AS);
                let b1 = coopLoad<coop_mat16x16<f16, B>>(&Bs[(qc + 16u) * AS + kk], AS);
                c00 = coopMultiplyAdd(a0, b0, c00);
                c01 = coopMultiplyAdd(a0, b1, c01);
                c10 = coopMultiplyAdd(a1, b0, c10);
                c11 = coopMultiplyAdd(a1, b1, c11);
            }
        }
//#emul
        for (var e = li; e < BM * BN; e += WG) {
            let r = e / BN;
            let c = e % BN;
            var acc = 0.0;
            for (var k = 0u; k < BK; k++) {
                acc += f32(As[r * AS + k]) * f32(Bs[c * AS + k]);
            }
            Cs[r * CS + c] += acc;
        }
//#end
        workgroupBarrier();
    }

//#coop
    if (sg < 4u) {
        coopStoreT(c00, &Cs[qr * CS + qc], CS);
        coopStoreT(c01, &Cs[qr * CS + qc + 16u], CS);
        coopStoreT(c10, &Cs[(qr + 16u) * CS + qc], CS);
        coopStoreT(c11, &Cs[(qr + 16u) * CS + qc + 16u], CS);
    }
    workgroupBarrier();
//#end

    // fused epilogue: consecutive invocations on consecutive columns
    for (var e = li; e < BM * BN; e += WG) {
        let r = row0 + e / BN;
        let c = col0 + e % BN;
        if (r < p.m && c < p.n) {
            let t = Cs[(e / BN) * CS + e % BN] + bias[c];
            let idx = out_row(r) * p.n + c;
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
