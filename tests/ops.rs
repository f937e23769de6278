//! Every GPU op against its plain CPU reference on random inputs with odd sizes
//! (llama.cpp `test-backend-ops` style). Runs on whatever adapter the environment selects
//! (lavapipe in CI); a missing adapter fails the test. The GEMM is in tests/gemm.rs, attention
//! (with its fused RoPE) in tests/attention.rs.

mod common;
use common::{check, gpu, Tol, F32_SUM};
use travpro::ops::{self, embed, glu, heads, layernorm, pool, rope, teacher};
use travpro::ops::{Affine, DType, GpuTensor};
use travpro::seed::Rng;

/// An f32 tensor of `shape` on a copy of the handle `b`.
fn tensor(b: &wgpu::Buffer, shape: &[usize]) -> GpuTensor {
    GpuTensor::new(b.clone(), shape, DType::F32).unwrap()
}

/// LayerNorm: f32 mean and variance over up to 1000 values, then a division by σ.
const LAYERNORM: Tol = Tol {
    bound: 2e-5,
    why: "f32 mean/variance over ≤ 1000 values, divided by σ",
};
/// Gathers, rotations and averages of a few values: little more than one f32 rounding.
const FEW_OPS: Tol = Tol {
    bound: 1e-6,
    why: "a handful of f32 operations per output",
};

#[test]
fn layernorm_odd_widths() {
    let g = gpu();
    let ln = layernorm::LayerNorm::new(&g).unwrap();
    let mut rng = Rng::new(3);
    for &(rows, d) in &[(1, 1), (3, 7), (37, 300), (5, 768), (2, 1000)] {
        let x: Vec<f32> = rng.vec(rows * d, 3.0).iter().map(|v| v + 2.0).collect();
        let w = rng.vec(d, 1.0);
        let b = rng.vec(d, 1.0);
        let (bx, bw, bb, by) = (
            g.upload("x", &x).unwrap(),
            g.upload("w", &w).unwrap(),
            g.upload("b", &b).unwrap(),
            g.storage("y", (rows * d * 4) as u64).unwrap(),
        );
        let affine = Affine {
            weight: tensor(&bw, &[d]),
            bias: tensor(&bb, &[d]),
        };
        let (tx, ty) = (tensor(&bx, &[rows, d]), tensor(&by, &[rows, d]));
        ops::run(&g, &[ln.record(&g, &tx, &affine, &ty, 1e-5)]);
        let got = g.download(&by, rows * d).unwrap();
        let want = layernorm::cpu(&x, &w, &b, rows, d, 1e-5);
        check(&format!("layernorm {rows}x{d}"), &got, &want, LAYERNORM);
    }
}

#[test]
fn embed_patchify_and_prefix() {
    let g = gpu();
    let emb = embed::Embed::new(&g).unwrap();
    let mut rng = Rng::new(4);
    // 2 images 3×40×56, patch 8 (a 5×7 grid), 4 registers; H, W not multiples of P are truncated
    for &(h, w, p, regs) in &[(40, 56, 8, 4), (35, 20, 7, 0), (16, 16, 16, 1)] {
        let s = embed::Shape {
            batch: 2,
            channels: 3,
            height: h,
            width: w,
            patch: p,
            prefix: 1 + regs,
            hidden: 5,
        };
        let img = rng.vec(2 * 3 * h * w, 1.0);
        let bimg = g.upload("img", &img).unwrap();
        let np = s.hp() * s.wp();
        let bpat = g.storage("pat", (2 * np * 3 * p * p * 4) as u64).unwrap();
        ops::run(&g, &[emb.record_patchify(&g, &s, &bimg, &bpat)]);
        assert_eq!(
            g.download(&bpat, 2 * np * 3 * p * p).unwrap(),
            embed::cpu_patchify(&s, &img)
        );

        let pre = rng.vec(s.prefix * 5, 1.0);
        let x0 = rng.vec(2 * s.tokens() * 5, 1.0);
        let (bpre, bx) = (g.upload("pre", &pre).unwrap(), g.upload("x", &x0).unwrap());
        ops::run(&g, &[emb.record_prefix(&g, &s, &bpre, &bx)]);
        let mut want = x0.clone();
        embed::cpu_prefix(&s, &pre, &mut want);
        assert_eq!(g.download(&bx, want.len()).unwrap(), want);
    }
}

#[test]
fn rope_head_dims_and_registers() {
    let g = gpu();
    let rp = rope::Rope::new(&g).unwrap();
    let mut rng = Rng::new(5);
    for &(hd, heads, regs, hp, wp) in &[(48, 2, 0, 3, 5), (64, 3, 1, 4, 4), (24, 1, 4, 2, 7)] {
        let s = rope::Shape {
            batch: 2,
            tokens: 1 + regs + hp * wp,
            prefix: 1 + regs,
            hp,
            wp,
            heads,
            head_dim: hd,
        };
        let (cos, sin) = rope::tables(hp, wp, hd, 100.0);
        let qkv = rng.vec(2 * s.tokens * 3 * heads * hd, 1.0);
        let (bc, bs, bq) = (
            g.upload("c", &cos).unwrap(),
            g.upload("s", &sin).unwrap(),
            g.upload("q", &qkv).unwrap(),
        );
        ops::run(&g, &[rp.record(&g, &s, &bc, &bs, &bq)]);
        let got = g.download(&bq, qkv.len()).unwrap();
        let mut want = qkv.clone();
        rope::cpu(&s, &cos, &sin, &mut want);
        check(&format!("rope hd {hd}"), &got, &want, FEW_OPS);
        // prefix tokens and v are untouched
        let d = heads * hd;
        for b in 0..2 {
            for t in 0..s.tokens {
                let row = &got[(b * s.tokens + t) * 3 * d..][..3 * d];
                let orig = &qkv[(b * s.tokens + t) * 3 * d..][..3 * d];
                assert_eq!(&row[2 * d..], &orig[2 * d..]);
                if t < s.prefix {
                    assert_eq!(row, orig);
                }
            }
        }
    }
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

#[test]
fn glu_both_acts() {
    let g = gpu();
    let mut rng = Rng::new(7);
    for act in [glu::Act::Gelu, glu::Act::Silu] {
        let k = glu::Glu::new(&g, act).unwrap();
        let (rows, inter) = (13, 37);
        let x = rng.vec(rows * 2 * inter, 4.0);
        let (bx, by) = (
            g.upload("g", &x).unwrap(),
            g.storage("y", (rows * inter * 4) as u64).unwrap(),
        );
        ops::run(&g, &[k.record(&g, &bx, &by, rows, inter)]);
        check(
            &format!("glu {act:?}"),
            &g.download(&by, rows * inter).unwrap(),
            &glu::cpu(act, &x, rows, inter),
            F32_SUM,
        );
    }
}

#[test]
fn pool_dividing_and_not() {
    let g = gpu();
    let pl = pool::Pool::new(&g).unwrap();
    let mut rng = Rng::new(8);
    for &(hp, wp, gh, gw, prefix) in &[
        (4, 6, 2, 3, 1),
        (5, 7, 3, 4, 5),
        (32, 32, 15, 28, 5),
        (3, 3, 3, 3, 2),
        (2, 5, 4, 7, 1),
    ] {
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
        let src = rng.vec(2 * s.tokens * 11, 1.0);
        let (bs, bd) = (
            g.upload("s", &src).unwrap(),
            g.storage("d", (2 * gh * gw * 11 * 4) as u64).unwrap(),
        );
        ops::run(&g, &[pl.record(&g, &s, &bs, &bd)]);
        check(
            &format!("pool {hp}x{wp}->{gh}x{gw}"),
            &g.download(&bd, 2 * gh * gw * 11).unwrap(),
            &pool::cpu(&s, &src),
            FEW_OPS,
        );
    }
}

#[test]
fn pool_windows_match_pytorch() {
    // torch.nn.functional.adaptive_avg_pool2d windows for 32 -> 15 and 5 -> 3
    assert_eq!(pool::window(0, 32, 15), (0, 3));
    assert_eq!(pool::window(7, 32, 15), (14, 18));
    assert_eq!(pool::window(14, 32, 15), (29, 32));
    assert_eq!(pool::window(1, 5, 3), (1, 4));
}

#[test]
fn heads_with_and_without_residual() {
    let g = gpu();
    let hk = heads::Heads::new(&g).unwrap();
    let mut rng = Rng::new(9);
    let (cells, c) = (70, 19);
    let phi = rng.vec(cells * c, 1.0);
    for with_res in [false, true] {
        let mut w = rng.vec(3 * c, 1.0);
        let mut b = rng.vec(4, 1.0);
        if !with_res {
            w[2 * c..].fill(0.0);
            b[2] = 0.0;
        }
        let bufs = [
            g.upload("phi", &phi).unwrap(),
            g.upload("w", &w).unwrap(),
            g.upload("b", &b).unwrap(),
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
        ops::run(&g, &[hk.record(&g, &tphi, &head, &tpi, &td)]);
        let (pi, d) = heads::cpu(&phi, &w, &b, cells, c);
        let got_pi = g.download(&bpi, cells).unwrap();
        check(&format!("heads π {cells}x{c}"), &got_pi, &pi, F32_SUM);
        let got_d = g.download(&bd, cells).unwrap();
        check(&format!("heads d {cells}x{c}"), &got_d, &d, F32_SUM);
    }
}

#[test]
fn grid_folds_past_dispatch_limit() {
    assert_eq!(ops::grid_1d(256 * 70000, 256), [65535, 2, 1]);
    assert_eq!(ops::grid_1d(0, 256), [1, 1, 1]);
}

#[test]
fn teacher_readout_odd_sizes() {
    let g = gpu();
    let op = teacher::Teacher::new(&g).unwrap();
    let mut rng = Rng::new(11);
    let s = teacher::Scalars {
        log_tau: 0.1f32.ln(),
        map_mean: 0.3,
        map_std: 0.7,
    };
    // (tokens, K, C): one of everything, ragged everywhere, exact tiles, Qwen3-VL widths, K = 4096
    for &(n, k, c) in &[
        (1, 1, 1),
        (7, 7, 5),
        (65, 1, 17),
        (64, 64, 16),
        (130, 300, 131),
        (37, 7, 2560),
        (5, 300, 8192),
        (3, 4096, 9),
    ] {
        let mean: Vec<f32> = rng.vec(c, 2.0);
        let std: Vec<f32> = rng.vec(c, 0.5).iter().map(|v| v + 1.0).collect();
        let mut tokens: Vec<f32> = (0..n * c)
            .map(|i| mean[i % c] + std[i % c] * rng.uniform() * 1.7)
            .collect();
        if n > 2 {
            // a token equal to the mean: ‖z‖ = 0, the 1e-12 floor, uniform α
            tokens[2 * c..3 * c].copy_from_slice(&mean);
        }
        let bank = rng.vec(k * c, 0.52);
        let scores = rng.vec(k, 1.0);
        let up = |name: &str, v: &[f32]| g.upload(name, v).unwrap();
        let (bt, bm, bs, bb, bsc) = (
            up("tokens", &tokens),
            up("mean", &mean),
            up("std", &std),
            up("bank", &bank),
            up("scores", &scores),
        );
        let bd = g.storage("dhat", (n * 4) as u64).unwrap();
        let ba = g.storage("alpha", (n * k * 4) as u64).unwrap();
        let (want_d, want_a) = teacher::cpu(&tokens, &mean, &std, &bank, &scores, (n, k, c), s);
        for with_alpha in [false, true] {
            let a = with_alpha.then_some(&ba);
            let launch = teacher::Launch {
                tokens: &bt,
                mean: &bm,
                std: &bs,
                bank: &bb,
                scores: &bsc,
                dhat: &bd,
                alpha: a,
                nkc: (n, k, c),
                scalars: s,
            };
            let dsp = op.record(&g, &launch);
            ops::run(&g, &[dsp]);
            let got = g.download(&bd, n).unwrap();
            let case = format!("teacher d̂ N={n} K={k} C={c} alpha={with_alpha}");
            check(&case, &got, &want_d, F32_SUM);
            if with_alpha {
                let got_a = g.download(&ba, n * k).unwrap();
                let e = got_a
                    .iter()
                    .zip(&want_a)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0f32, f32::max);
                assert!(e < 1e-5, "teacher α N={n} K={k} C={c}: max abs err {e:e}");
                for t in 0..n {
                    let sum: f32 = got_a[t * k..(t + 1) * k].iter().sum();
                    assert!((sum - 1.0).abs() < 1e-4, "α row {t} sums to {sum}");
                }
            }
        }
    }
}
