//! Every small GPU op against its plain CPU reference on random inputs with odd sizes
//! (llama.cpp `test-backend-ops` style): one case table per op (`*_cases()`, each case with its
//! tolerance and the reason), run by `common::op::run_cases`, each op called through one adapter
//! (`*_op`). Runs on whatever adapter the environment selects (lavapipe in CI); a missing adapter
//! fails the test. The GEMM is in tests/gemm.rs, attention (with its fused RoPE) in
//! tests/attention.rs.

mod common;
use common::gpu;
use common::op::{case, out, run_cases, Case, Tol, F32_SUM};
use travpro::gpu::Gpu;
use travpro::ops::{self, embed, glu, heads, layernorm, pool, rope, teacher};
use travpro::ops::{Affine, DType, GpuTensor};

/// An f32 tensor of `shape` on a copy of the handle `b`.
fn tensor(b: &wgpu::Buffer, shape: &[usize]) -> GpuTensor {
    GpuTensor::new(b.clone(), shape, DType::F32).unwrap()
}
use travpro::seed::Rng;

/// LayerNorm: f32 mean and variance over up to 1000 values, then a division by σ.
const LAYERNORM: Tol = Tol::rel(2e-5, "f32 mean/variance over ≤ 1000 values, divided by σ");
/// Gathers, rotations and averages of a few values: little more than one f32 rounding.
const FEW_OPS: Tol = Tol::rel(1e-6, "a handful of f32 operations per output");
/// Copies: the kernel moves values, it computes nothing.
const COPY: Tol = Tol::exact("a copy: bit-identical");

#[test]
fn harness_fails_on_a_wrong_result_and_lists_every_failure() {
    // the harness itself: a wrong output fails, every failing case is named, a right one passes
    let cases = [
        case("right", 0.0f32, F32_SUM),
        case("wrong by 1e-3", 1e-3, F32_SUM),
        case("NaN", f32::NAN, F32_SUM),
        case("exact but off by one ulp", 2.0f32.next_up() - 2.0, COPY),
    ];
    let result = std::panic::catch_unwind(|| {
        run_cases("harness", &cases, |c| {
            let want = vec![1.0, 2.0, 3.0];
            let mut got = want.clone();
            got[1] += c.shape;
            vec![out("y", got, want, c.tol)]
        })
    });
    let msg = *result
        .expect_err("wrong outputs must fail")
        .downcast::<String>()
        .unwrap();
    assert!(msg.contains("3 of 4 outputs failed"), "{msg}");
    for name in ["wrong by 1e-3", "NaN", "exact but off by one ulp"] {
        assert!(msg.contains(name), "{name} not listed: {msg}");
    }
    assert!(!msg.contains("| right |"), "{msg}");
    // an absolute budget is a bound on the reference's scale: 1e-3 absolute on a std of 0.5
    let t = Tol::rel_abs(1e-2, 1e-3, "test");
    assert_eq!(t.bound(0.5), 2e-3);
    assert_eq!(t.bound(0.01), 1e-2);
}

// ---- layernorm

/// (rows, width)
fn layernorm_cases() -> Vec<Case<(usize, usize)>> {
    [(1, 1), (3, 7), (37, 300), (5, 768), (2, 1000)]
        .into_iter()
        .map(|(r, d)| case(format!("{r}x{d}"), (r, d), LAYERNORM))
        .collect()
}

fn layernorm_op(g: &Gpu, x: &[f32], w: &[f32], b: &[f32], (rows, d): (usize, usize)) -> Vec<f32> {
    let ln = layernorm::LayerNorm::new(g).unwrap();
    let (bx, bw, bb, by) = (
        g.upload("x", x).unwrap(),
        g.upload("w", w).unwrap(),
        g.upload("b", b).unwrap(),
        g.storage("y", (rows * d * 4) as u64).unwrap(),
    );
    let affine = Affine {
        weight: tensor(&bw, &[d]),
        bias: tensor(&bb, &[d]),
    };
    let (tx, ty) = (tensor(&bx, &[rows, d]), tensor(&by, &[rows, d]));
    ops::run(g, &[ln.record(g, &tx, &affine, &ty, 1e-5)]);
    g.download(&by, rows * d).unwrap()
}

#[test]
fn layernorm_odd_widths() {
    let g = gpu();
    let mut rng = Rng::new(3);
    run_cases("layernorm", &layernorm_cases(), |c| {
        let (rows, d) = c.shape;
        let x: Vec<f32> = rng.vec(rows * d, 3.0).iter().map(|v| v + 2.0).collect();
        let w = rng.vec(d, 1.0);
        let b = rng.vec(d, 1.0);
        let got = layernorm_op(&g, &x, &w, &b, c.shape);
        vec![out(
            "y",
            got,
            layernorm::cpu(&x, &w, &b, rows, d, 1e-5),
            c.tol,
        )]
    });
}

// ---- embed (patchify, prefix tokens)

/// 2 images of 3 channels, (height, width, patch, registers); H, W not multiples of P are
/// truncated.
fn embed_cases() -> Vec<Case<embed::Shape>> {
    [(40, 56, 8, 4), (35, 20, 7, 0), (16, 16, 16, 1)]
        .into_iter()
        .map(|(h, w, p, regs)| {
            let s = embed::Shape {
                batch: 2,
                channels: 3,
                height: h,
                width: w,
                patch: p,
                prefix: 1 + regs,
                hidden: 5,
            };
            case(format!("{h}x{w} patch {p} registers {regs}"), s, COPY)
        })
        .collect()
}

/// The embed op's two launches: patchify `img`, then write `pre` into the prefix rows of `x`.
fn embed_op(
    g: &Gpu,
    s: &embed::Shape,
    img: &[f32],
    pre: &[f32],
    x: &[f32],
) -> (Vec<f32>, Vec<f32>) {
    let emb = embed::Embed::new(g).unwrap();
    let np = s.hp() * s.wp();
    let len = s.batch * np * s.channels * s.patch * s.patch;
    let bimg = g.upload("img", img).unwrap();
    let bpat = g.storage("pat", (len * 4) as u64).unwrap();
    let timg = tensor(&bimg, &[s.batch, s.channels, s.height, s.width]);
    let tpat = tensor(&bpat, &[s.batch * np, s.channels * s.patch * s.patch]);
    ops::run(g, &[emb.record_patchify(g, s, &timg, &tpat)]);
    let (bpre, bx) = (g.upload("pre", pre).unwrap(), g.upload("x", x).unwrap());
    let tpre = tensor(&bpre, &[s.prefix, s.hidden]);
    let tx = tensor(&bx, &[s.batch * s.tokens(), s.hidden]);
    ops::run(g, &[emb.record_prefix(g, s, &tpre, &tx)]);
    (
        g.download(&bpat, len).unwrap(),
        g.download(&bx, x.len()).unwrap(),
    )
}

#[test]
fn embed_patchify_and_prefix() {
    let g = gpu();
    let mut rng = Rng::new(4);
    run_cases("embed", &embed_cases(), |c| {
        let s = &c.shape;
        let img = rng.vec(s.batch * s.channels * s.height * s.width, 1.0);
        let pre = rng.vec(s.prefix * s.hidden, 1.0);
        let x0 = rng.vec(s.batch * s.tokens() * s.hidden, 1.0);
        let (patches, x) = embed_op(&g, s, &img, &pre, &x0);
        let mut want = x0.clone();
        embed::cpu_prefix(s, &pre, &mut want);
        vec![
            out("patches", patches, embed::cpu_patchify(s, &img), c.tol),
            out("x", x, want, c.tol),
        ]
    });
}

// ---- rope

/// 2 images, (head dim, heads, registers, grid)
fn rope_cases() -> Vec<Case<rope::Shape>> {
    [(48, 2, 0, 3, 5), (64, 3, 1, 4, 4), (24, 1, 4, 2, 7)]
        .into_iter()
        .map(|(hd, heads, regs, hp, wp)| {
            let s = rope::Shape {
                batch: 2,
                tokens: 1 + regs + hp * wp,
                prefix: 1 + regs,
                hp,
                wp,
                heads,
                head_dim: hd,
            };
            case(
                format!("hd {hd} heads {heads} registers {regs} grid {hp}x{wp}"),
                s,
                FEW_OPS,
            )
        })
        .collect()
}

/// RoPE in place on q and k of the patch tokens of `qkv`.
fn rope_op(g: &Gpu, s: &rope::Shape, cos: &[f32], sin: &[f32], qkv: &[f32]) -> Vec<f32> {
    let rp = rope::Rope::new(g).unwrap();
    let (bc, bs, bq) = (
        g.upload("c", cos).unwrap(),
        g.upload("s", sin).unwrap(),
        g.upload("q", qkv).unwrap(),
    );
    let table = [s.hp * s.wp, s.head_dim];
    let (tc, ts) = (tensor(&bc, &table), tensor(&bs, &table));
    let tq = tensor(&bq, &[s.batch * s.tokens, 3 * s.heads * s.head_dim]);
    ops::run(g, &[rp.record(g, s, &tc, &ts, &tq)]);
    g.download(&bq, qkv.len()).unwrap()
}

/// The v third of every row and the whole rows of the prefix tokens.
fn untouched(s: &rope::Shape, qkv: &[f32]) -> Vec<f32> {
    let d = s.heads * s.head_dim;
    let mut kept = Vec::new();
    for (i, row) in qkv.chunks(3 * d).enumerate() {
        let from = if i % s.tokens < s.prefix { 0 } else { 2 * d };
        kept.extend_from_slice(&row[from..]);
    }
    kept
}

#[test]
fn rope_head_dims_and_registers() {
    let g = gpu();
    let mut rng = Rng::new(5);
    run_cases("rope", &rope_cases(), |c| {
        let s = &c.shape;
        let (cos, sin) = rope::tables(s.hp, s.wp, s.head_dim, 100.0);
        let qkv = rng.vec(s.batch * s.tokens * 3 * s.heads * s.head_dim, 1.0);
        let got = rope_op(&g, s, &cos, &sin, &qkv);
        let mut want = qkv.clone();
        rope::cpu(s, &cos, &sin, &mut want);
        // prefix tokens and v are untouched: the very input values
        let kept = untouched(s, &got);
        vec![
            out("qkv", got, want, c.tol),
            out("prefix and v", kept, untouched(s, &qkv), COPY),
        ]
    });
}

#[test]
fn rope_tables_match_formula() {
    // first quarter from the row coordinate, second from the column, tiled twice
    let (cos, sin) = rope::tables(2, 3, 8, 100.0);
    let t = 4; // row 1, column 1
    let y = (1.5f64 / 2.0) * 2.0 - 1.0;
    let x = (1.5f64 / 3.0) * 2.0 - 1.0;
    let inv = [1.0, 1.0 / 100f64.powf(0.5)];
    let ang = [y * inv[0], y * inv[1], x * inv[0], x * inv[1]];
    for k in 0..8 {
        let a = 2.0 * std::f64::consts::PI * ang[k % 4];
        assert!((cos[t * 8 + k] as f64 - a.cos()).abs() < 1e-6);
        assert!((sin[t * 8 + k] as f64 - a.sin()).abs() < 1e-6);
    }
}

// ---- glu

/// (activation, rows, intermediate width)
fn glu_cases() -> Vec<Case<(glu::Act, usize, usize)>> {
    let mut v = Vec::new();
    for act in [glu::Act::Gelu, glu::Act::Silu] {
        for (rows, inter) in [(13, 37), (1, 1), (5, 1536)] {
            v.push(case(
                format!("{act:?} {rows}x{inter}"),
                (act, rows, inter),
                F32_SUM,
            ));
        }
    }
    v
}

/// `x` [rows, 2·I] (gate | up) → [rows, I].
fn glu_op(g: &Gpu, act: glu::Act, x: &[f32], rows: usize, inter: usize) -> Vec<f32> {
    let k = glu::Glu::new(g, act).unwrap();
    let (bx, by) = (
        g.upload("g", x).unwrap(),
        g.storage("y", (rows * inter * 4) as u64).unwrap(),
    );
    let (tx, ty) = (tensor(&bx, &[rows, 2 * inter]), tensor(&by, &[rows, inter]));
    ops::run(g, &[k.record(g, &tx, &ty)]);
    g.download(&by, rows * inter).unwrap()
}

#[test]
fn glu_both_acts() {
    let g = gpu();
    let mut rng = Rng::new(7);
    run_cases("glu", &glu_cases(), |c| {
        let (act, rows, inter) = c.shape;
        let x = rng.vec(rows * 2 * inter, 4.0);
        let got = glu_op(&g, act, &x, rows, inter);
        vec![out("y", got, glu::cpu(act, &x, rows, inter), c.tol)]
    });
}

// ---- pool

/// 2 images of width 11, (grid, pooled grid, prefix): windows dividing and not, up and down
fn pool_cases() -> Vec<Case<pool::Shape>> {
    [
        (4, 6, 2, 3, 1),
        (5, 7, 3, 4, 5),
        (32, 32, 15, 28, 5),
        (3, 3, 3, 3, 2),
        (2, 5, 4, 7, 1),
    ]
    .into_iter()
    .map(|(hp, wp, gh, gw, prefix)| {
        let s = pool::Shape {
            batch: 2,
            tokens: prefix + hp * wp,
            prefix,
            hp,
            wp,
            gh,
            gw,
            d: 11,
        };
        case(
            format!("{hp}x{wp} -> {gh}x{gw} prefix {prefix}"),
            s,
            FEW_OPS,
        )
    })
    .collect()
}

fn pool_op(g: &Gpu, s: &pool::Shape, src: &[f32]) -> Vec<f32> {
    let pl = pool::Pool::new(g).unwrap();
    let len = s.batch * s.gh * s.gw * s.d;
    let (bs, bd) = (
        g.upload("s", src).unwrap(),
        g.storage("d", (len * 4) as u64).unwrap(),
    );
    let tsrc = tensor(&bs, &[s.batch * s.tokens, s.d]);
    let tdst = tensor(&bd, &[s.batch * s.gh * s.gw, s.d]);
    ops::run(g, &[pl.record(g, s, &tsrc, &tdst)]);
    g.download(&bd, len).unwrap()
}

#[test]
fn pool_dividing_and_not() {
    let g = gpu();
    let mut rng = Rng::new(8);
    run_cases("pool", &pool_cases(), |c| {
        let s = &c.shape;
        let src = rng.vec(s.batch * s.tokens * s.d, 1.0);
        vec![out("y", pool_op(&g, s, &src), pool::cpu(s, &src), c.tol)]
    });
}

#[test]
fn pool_windows_match_pytorch() {
    // torch.nn.functional.adaptive_avg_pool2d windows for 32 -> 15 and 5 -> 3
    assert_eq!(pool::window(0, 32, 15), (0, 3));
    assert_eq!(pool::window(7, 32, 15), (14, 18));
    assert_eq!(pool::window(14, 32, 15), (29, 32));
    assert_eq!(pool::window(1, 5, 3), (1, 4));
}

// ---- heads

/// (cells, channels, with the residual head)
fn heads_cases() -> Vec<Case<(usize, usize, bool)>> {
    let mut v = Vec::new();
    for (cells, c) in [(70, 19), (1, 1), (420, 768)] {
        for res in [false, true] {
            v.push(case(
                format!("{cells}x{c} residual {res}"),
                (cells, c, res),
                F32_SUM,
            ));
        }
    }
    v
}

/// `phi` [cells, C′], `w` [3, C′], `b` [4] → (π, d) [cells].
fn heads_op(
    g: &Gpu,
    phi: &[f32],
    w: &[f32],
    b: &[f32],
    cells: usize,
    c: usize,
) -> (Vec<f32>, Vec<f32>) {
    let hk = heads::Heads::new(g).unwrap();
    let bufs = [
        g.upload("phi", phi).unwrap(),
        g.upload("w", w).unwrap(),
        g.upload("b", b).unwrap(),
    ];
    let (bpi, bd) = (
        g.storage("pi", cells as u64 * 4).unwrap(),
        g.storage("d", cells as u64 * 4).unwrap(),
    );
    let head = Affine {
        weight: tensor(&bufs[1], &[3, c]),
        bias: tensor(&bufs[2], &[4]),
    };
    let (tphi, tpi, td) = (
        tensor(&bufs[0], &[cells, c]),
        tensor(&bpi, &[cells]),
        tensor(&bd, &[cells]),
    );
    ops::run(g, &[hk.record(g, &tphi, &head, &tpi, &td)]);
    (
        g.download(&bpi, cells).unwrap(),
        g.download(&bd, cells).unwrap(),
    )
}

#[test]
fn heads_with_and_without_residual() {
    let g = gpu();
    let mut rng = Rng::new(9);
    run_cases("heads", &heads_cases(), |cs| {
        let (cells, c, with_res) = cs.shape;
        let phi = rng.vec(cells * c, 1.0);
        let mut w = rng.vec(3 * c, 1.0);
        let mut b = rng.vec(4, 1.0);
        if !with_res {
            w[2 * c..].fill(0.0);
            b[2] = 0.0;
        }
        let (got_pi, got_d) = heads_op(&g, &phi, &w, &b, cells, c);
        let (pi, d) = heads::cpu(&phi, &w, &b, cells, c);
        vec![out("π", got_pi, pi, cs.tol), out("d", got_d, d, cs.tol)]
    });
}

#[test]
fn grid_folds_past_dispatch_limit() {
    assert_eq!(ops::grid_1d(256 * 70000, 256), [65535, 2, 1]);
    assert_eq!(ops::grid_1d(0, 256), [1, 1, 1]);
}

// ---- teacher readout

/// The per-prototype weights α: f32 softmax over K of f32 dot products, 1e-5 absolute.
const ALPHA: Tol = Tol::abs(1e-5, "α: an f32 softmax of f32 dot products, 1e-5 absolute");
/// Each token's α sums to 1 up to the f32 rounding of K ≤ 4096 weights.
const ALPHA_SUM: Tol = Tol::abs(1e-4, "Σα = 1: f32 sum of ≤ 4096 weights");

/// (tokens N, prototypes K, channels C), each run without and with α: one of everything, ragged
/// everywhere, exact tiles, Qwen3-VL widths, K = 4096
fn teacher_cases() -> Vec<Case<(usize, usize, usize)>> {
    [
        (1, 1, 1),
        (7, 7, 5),
        (65, 1, 17),
        (64, 64, 16),
        (130, 300, 131),
        (37, 7, 2560),
        (5, 300, 8192),
        (3, 4096, 9),
    ]
    .into_iter()
    .map(|(n, k, c)| case(format!("N={n} K={k} C={c}"), (n, k, c), F32_SUM))
    .collect()
}

/// The teacher inputs of one case: (tokens, mean, std, bank, scores).
struct TeacherInputs {
    tokens: Vec<f32>,
    mean: Vec<f32>,
    std: Vec<f32>,
    bank: Vec<f32>,
    scores: Vec<f32>,
}

/// d̂ [N], and α [N, K] when asked for.
fn teacher_op(
    g: &Gpu,
    t: &TeacherInputs,
    nkc: (usize, usize, usize),
    s: teacher::Scalars,
    alpha: bool,
) -> (Vec<f32>, Option<Vec<f32>>) {
    let (n, k, _) = nkc;
    let op = teacher::Teacher::new(g).unwrap();
    let up = |name: &str, v: &[f32]| g.upload(name, v).unwrap();
    let (bt, bm, bs, bb, bsc) = (
        up("tokens", &t.tokens),
        up("mean", &t.mean),
        up("std", &t.std),
        up("bank", &t.bank),
        up("scores", &t.scores),
    );
    let bd = g.storage("dhat", (n * 4) as u64).unwrap();
    let ba = g.storage("alpha", (n * k * 4) as u64).unwrap();
    let a = alpha.then_some(&ba);
    let launch = teacher::Launch {
        tokens: &bt,
        mean: &bm,
        std: &bs,
        bank: &bb,
        scores: &bsc,
        dhat: &bd,
        alpha: a,
        nkc,
        scalars: s,
    };
    ops::run(g, &[op.record(g, &launch)]);
    let d = g.download(&bd, n).unwrap();
    (d, alpha.then(|| g.download(&ba, n * k).unwrap()))
}

#[test]
fn teacher_readout_odd_sizes() {
    let g = gpu();
    let mut rng = Rng::new(11);
    let s = teacher::Scalars {
        log_tau: 0.1f32.ln(),
        map_mean: 0.3,
        map_std: 0.7,
    };
    run_cases("teacher", &teacher_cases(), |cs| {
        let (n, k, c) = cs.shape;
        let mean: Vec<f32> = rng.vec(c, 2.0);
        let std: Vec<f32> = rng.vec(c, 0.5).iter().map(|v| v + 1.0).collect();
        let mut tokens: Vec<f32> = (0..n * c)
            .map(|i| mean[i % c] + std[i % c] * rng.uniform() * 1.7)
            .collect();
        if n > 2 {
            // a token equal to the mean: ‖z‖ = 0, the 1e-12 floor, uniform α
            tokens[2 * c..3 * c].copy_from_slice(&mean);
        }
        let t = TeacherInputs {
            tokens,
            mean,
            std,
            bank: rng.vec(k * c, 0.52),
            scores: rng.vec(k, 1.0),
        };
        let (want_d, want_a) =
            teacher::cpu(&t.tokens, &t.mean, &t.std, &t.bank, &t.scores, (n, k, c), s);
        let (d, _) = teacher_op(&g, &t, (n, k, c), s, false);
        let (d_alpha, a) = teacher_op(&g, &t, (n, k, c), s, true);
        let a = a.expect("α asked for");
        let sums = a.chunks(k).map(|row| row.iter().sum::<f32>()).collect();
        vec![
            out("d̂", d, want_d.clone(), cs.tol),
            out("d̂ (with α)", d_alpha, want_d, cs.tol),
            out("α", a, want_a, ALPHA),
            out("Σα", sums, vec![1.0; n], ALPHA_SUM),
        ]
    });
}
