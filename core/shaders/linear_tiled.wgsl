//#f16
enable f16;
//#end
// y = epilogue(x · wᵀ + bias): x [M, K] row-major f32, w [N, K] row-major (f32, or f16 in the
// f16 variant), register-blocked. src/ops/linear.rs specialises this file for one tile shape
// (the defines BM × BN outputs per workgroup, BK deep, TM × TN per thread), one precision
// (section f32 or f16) and one load path (section vec4 or scalar):
//   vec4 path (K % 4 == 0 and N % 4 == 0): x, w, bias, gamma, y are bound as arrays of vec4;
//   scalar path (anything else): as arrays of scalars.
// The A (activation) and B (weight) tiles are staged in workgroup memory as [BK][BM / 4] and
// [BK][BN / 4] vec4s (four consecutive rows / columns per vec4): f32, or f16 in the f16 variant
// (activations converted on staging, clamped to ±65504); the next tile is fetched into
// registers while the current one is multiplied. The product runs on the staged values
// widened to f32 (f16 × f16 is exact in f32) into TM × TN / 4 vec4<f32> accumulators; every
// loop has a constant trip count. Thread (tx, ty) owns rows (j·TY + ty)·4 + 0..3 and columns
// (c·TX + tx)·4 + 0..3 of the tile: consecutive threads read consecutive vec4s of a staged row.
//
// Every global access is guarded against M, N, K explicitly (the module is compiled without
// runtime bounds checks; the host checks the buffer sizes against the shape).
//
// Output rows may be scattered: row r is written to (r / rows_per_group) * group_stride
// + group_offset + r % rows_per_group (the patch embedding writes behind CLS and registers).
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

const BM: u32 = {{BM}}u;
const BN: u32 = {{BN}}u;
const BK: u32 = {{BK}}u;
const TM: u32 = {{TM}}u;
const TN: u32 = {{TN}}u;
// threads per workgroup: TX × TY = 256
const TX: u32 = BN / TN;
const TY: u32 = BM / TM;
// vec4 rows (A) / columns (B) and vec4 columns per thread
const RB: u32 = TM / 4u;
const CB: u32 = TN / 4u;

//#f32
// the staged element
alias S = f32;
//#end
//#f16
alias S = f16;
//#end

//#vec4
alias X = vec4<f32>;
alias W = vec4<S>;
alias Y = vec4<f32>;
// x as staged
alias XS = vec4<S>;
// k per load
const VW: u32 = 4u;
//#end
//#scalar
alias X = f32;
alias W = S;
alias Y = f32;
alias XS = S;
const VW: u32 = 1u;
//#end

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<X>;
@group(0) @binding(2) var<storage, read> w: array<W>;
@group(0) @binding(3) var<storage, read> bias: array<Y>;
@group(0) @binding(4) var<storage, read> gamma: array<Y>;
@group(0) @binding(5) var<storage, read_write> y: array<Y>;

var<workgroup> As: array<vec4<S>, BK * BM / 4u>;
var<workgroup> Bs: array<vec4<S>, BK * BN / 4u>;

// Staging slots: each is VW consecutive k of one row of a tile, BK / VW slots per row; the 256
// threads take them in turn, A_REGS (B_REGS) slots each.
const KS: u32 = BK / VW;
const A_SLOTS: u32 = BM * KS;
const B_SLOTS: u32 = BN * KS;
const A_REGS: u32 = (A_SLOTS + 255u) / 256u;
const B_REGS: u32 = (B_SLOTS + 255u) / 256u;

//#f32
fn stage_x(v: X) -> XS {
    return v;
}
//#end
//#f16
// activations are f32 in memory: clamped to the f16 range when staged
fn stage_x(v: X) -> XS {
    return XS(clamp(v, X(-65504.0), X(65504.0)));
}
//#end

//#vec4
// element j of a loaded slot
fn lane_x(v: XS, j: u32) -> S {
    return v[j];
}
fn lane_w(v: W, j: u32) -> S {
    return v[j];
}
//#end
//#scalar
fn lane_x(v: XS, j: u32) -> S {
    return v;
}
fn lane_w(v: W, j: u32) -> S {
    return v;
}
//#end

fn out_row(r: u32) -> u32 {
    return (r / p.rows_per_group) * p.group_stride + p.group_offset + r % p.rows_per_group;
}

fn gelu4(v: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(gelu(v.x), gelu(v.y), gelu(v.z), gelu(v.w));
}

fn silu4(v: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(silu(v.x), silu(v.y), silu(v.z), silu(v.w));
}

// Output row r, columns c .. c + 3.
//#vec4
fn store(r: u32, c: u32, acc: vec4<f32>) {
    if (r >= p.m || c >= p.n) {
        return;
    }
    let t = acc + bias[c / 4u];
    let idx = (out_row(r) * p.n + c) / 4u;
    if (idx >= arrayLength(&y)) {
        return;
    }
    if (EPI == 1u) {
        y[idx] = gelu4(t);
    } else if (EPI == 2u) {
        y[idx] = y[idx] + gamma[c / 4u] * t;
    } else if (EPI == 3u) {
        y[idx] = silu4(t);
    } else {
        y[idx] = t;
    }
}
//#scalar
fn store(r: u32, c0: u32, v: vec4<f32>) {
    if (r >= p.m) {
        return;
    }
    let base = out_row(r) * p.n;
    for (var j = 0u; j < 4u; j++) {
        let c = c0 + j;
        let idx = base + c;
        if (c < p.n && idx < arrayLength(&y)) {
            let t = v[j] + bias[c];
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
//#end

// this thread's prefetch registers, and its accumulators: acc[r * CB + c] is row r of its TM,
// vec4 column c of its TN / 4
var<private> sa: array<X, A_REGS>;
var<private> sb: array<W, B_REGS>;
var<private> acc: array<vec4<f32>, TM * CB>;

// global → registers: K tile t (zeros past M, N or K)
fn fetch(t: u32, li: u32, row0: u32, col0: u32) {
    for (var i = 0u; i < A_REGS; i++) {
        let s = li + i * 256u;
        let g = row0 + s / KS;
        let gk = t * BK + (s % KS) * VW;
        sa[i] = X(0.0);
        if (s < A_SLOTS && g < p.m && gk < p.k) {
            sa[i] = x[g * (p.k / VW) + gk / VW];
        }
    }
    for (var i = 0u; i < B_REGS; i++) {
        let s = li + i * 256u;
        let g = col0 + s / KS;
        let gk = t * BK + (s % KS) * VW;
        sb[i] = W(0.0);
        if (s < B_SLOTS && g < p.n && gk < p.k) {
            sb[i] = w[g * (p.k / VW) + gk / VW];
        }
    }
}

// registers → workgroup memory
fn stash(li: u32) {
    for (var i = 0u; i < A_REGS; i++) {
        let s = li + i * 256u;
        if (s < A_SLOTS) {
            let row = s / KS;
            let h = stage_x(sa[i]);
            for (var j = 0u; j < VW; j++) {
                As[((s % KS) * VW + j) * (BM / 4u) + row / 4u][row % 4u] = lane_x(h, j);
            }
        }
    }
    for (var i = 0u; i < B_REGS; i++) {
        let s = li + i * 256u;
        if (s < B_SLOTS) {
            let col = s / KS;
            for (var j = 0u; j < VW; j++) {
                Bs[((s % KS) * VW + j) * (BN / 4u) + col / 4u][col % 4u] = lane_w(sb[i], j);
            }
        }
    }
}

// acc += the staged A tile · the staged B tile
fn product(lid: vec3<u32>) {
    for (var kk = 0u; kk < BK; kk++) {
        var a: array<vec4<f32>, RB>;
        var b: array<vec4<f32>, CB>;
        for (var j = 0u; j < RB; j++) {
            a[j] = vec4<f32>(As[kk * (BM / 4u) + j * TY + lid.y]);
        }
        for (var c = 0u; c < CB; c++) {
            b[c] = vec4<f32>(Bs[kk * (BN / 4u) + c * TX + lid.x]);
        }
        for (var r = 0u; r < TM; r++) {
            for (var c = 0u; c < CB; c++) {
                acc[r * CB + c] += a[r / 4u][r % 4u] * b[c];
            }
        }
    }
}

@compute @workgroup_size(TX, TY)
fn main(@builtin(workgroup_id) wg: vec3<u32>,
        @builtin(local_invocation_id) lid: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let row0 = wg.y * BM;
    let col0 = wg.x * BN;
    for (var i = 0u; i < TM * CB; i++) {
        acc[i] = vec4<f32>(0.0);
    }
    let tiles = (p.k + BK - 1u) / BK;
    fetch(0u, li, row0, col0);
    for (var t = 0u; t < tiles; t++) {
        stash(li);
        workgroupBarrier();
        // tile t + 1 is in flight during the product over tile t
        fetch(t + 1u, li, row0, col0);
        product(lid);
        workgroupBarrier();
    }
    for (var r = 0u; r < TM; r++) {
        let gr = row0 + ((r / 4u) * TY + lid.y) * 4u + r % 4u;
        for (var c = 0u; c < CB; c++) {
            store(gr, col0 + (c * TX + lid.x) * 4u, acc[r * CB + c]);
        }
    }
}
