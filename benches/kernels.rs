//! Kernel throughput at the ViT-B/16 @ 512² shapes and of the teacher readout and the k-means
//! assignment at K = 256, C = 2560, on whatever adapter the environment selects: `cargo bench --bench kernels
//! [-- ITERS]`. GPU time per launch from timestamp queries (the fastest of ITERS), or wall-clock
//! per submit + wait where the adapter has no timestamps. On lavapipe these numbers are for information only:
//! lavapipe is a correctness device.
//!
//! The shapes are the op tests' shared case tables (`tests/common/cases.rs`); with
//! `BENCH_CHECK=1` every timed launch is also checked against its CPU reference through the op
//! tests' harness (`common::op::run_cases`, one line per case, failing with every failure
//! listed): the CPU references take tens of seconds at these sizes, so the check is opt-in.

#[path = "../tests/common/mod.rs"]
mod common;

use common::cases::{self, Att, CHUNK_NKC, VITB_GEMMS, VITB_TOKENS};
use common::op::{case, out, run_cases, Case, Compare, Tol, F32_SUM};
use std::time::Instant;
use travpro::gpu::Gpu;
use travpro::ops::{self, attention, coop, kmeans, linear, rope, teacher};
use travpro::seed::Rng;

/// Seconds for `ds` (launched in order): the fastest of `iters` timestamp-query measurements
/// (GPU time only, summed over the launches) where the adapter has timestamps, else wall-clock
/// per submit + wait.
fn time_all(gpu: &Gpu, ds: &[&ops::Dispatch], iters: usize) -> f64 {
    if gpu
        .device
        .features()
        .contains(wgpu::Features::TIMESTAMP_QUERY)
    {
        ops::profile(gpu, ds).unwrap();
        return (0..iters.max(1))
            .map(|_| ops::profile(gpu, ds).unwrap().iter().sum::<f64>())
            .fold(f64::INFINITY, f64::min);
    }
    let once = || {
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            for d in ds {
                d.encode(&mut pass);
            }
        }
        gpu.queue.submit([enc.finish()]);
        gpu.device
            .poll(wgpu::PollType::wait_indefinitely())
            .unwrap();
    };
    once();
    let t = Instant::now();
    for _ in 0..iters {
        once();
    }
    t.elapsed().as_secs_f64() / iters as f64
}

fn time(gpu: &Gpu, d: &ops::Dispatch, iters: usize) -> f64 {
    time_all(gpu, &[d], iters)
}

/// Runs `bench` over `cases`: through the harness (checking what each returns) when `check`,
/// else only for the timings it prints.
fn drive<S>(
    op: &str,
    cases: &[Case<S>],
    check: bool,
    mut bench: impl FnMut(&Case<S>, bool) -> Vec<Compare>,
) {
    if check {
        run_cases(op, cases, |c| bench(c, true));
    } else {
        for c in cases {
            bench(c, false);
        }
    }
}

/// A GEMM variant: the 64×64 kernel, the tiled template at f32 / f16 weights, or the
/// cooperative-matrix kernel (`None`).
type Variant = (String, Option<linear::Linear>);

/// The GEMM case table at `batch`: every ViT-B/16 GEMM × variant. f32 variants are checked
/// against the f64 reference as the op tests do; f16 ones against the unrounded reference.
fn gemm_cases(
    batch: usize,
    variants: &[Variant],
) -> Vec<Case<(&'static str, usize, usize, usize)>> {
    let mut v = Vec::new();
    for (name, n, k) in VITB_GEMMS {
        for (i, (vname, lin)) in variants.iter().enumerate() {
            let f32 = lin
                .as_ref()
                .is_some_and(|l| l.precision() == linear::Precision::F32);
            let tol = if f32 && k > 1000 {
                assert!(k <= 3072, "F32_LONG_SUM is for k ≤ 3072");
                cases::F32_LONG_SUM
            } else if f32 {
                F32_SUM
            } else {
                cases::F16_QUANTISATION
            };
            v.push(case(
                format!("{name} batch {batch} {vname}"),
                (name, n, k, i),
                tol,
            ));
        }
    }
    v
}

fn bench_gemms(gpu: &Gpu, rng: &mut Rng, batch: usize, iters: usize, check: bool) {
    // GEMM variants: the old 64×64 kernel, the tiled template (auto tile and 128×128) at f32 and
    // at f16 weights, and the cooperative-matrix kernel where the adapter offers it
    use linear::{Precision, Tile};
    let mut variants: Vec<Variant> = Vec::new();
    for (p, t) in [
        (Precision::F32, Tile::Legacy64),
        (Precision::F32, Tile::Auto),
        (Precision::F32, Tile::T128x128),
        (Precision::F16, Tile::Auto),
    ] {
        if p.supported(gpu) {
            let l = linear::Linear::with_config(gpu, p, t).unwrap();
            variants.push((format!("{p} {t:?}"), Some(l)));
        }
    }
    let coop = coop::CoopLinear::new(gpu).ok();
    if coop.is_some() {
        variants.push(("f16 coop".into(), None));
    }
    let m = VITB_TOKENS * batch;
    let epi = linear::Epilogue::Bias;
    let all = linear::Scatter::contiguous(m);
    // the operands and the reference of the shape last set up
    let mut current: Option<(&str, [wgpu::Buffer; 5], Vec<f32>)> = None;
    drive(
        "bench gemm",
        &gemm_cases(batch, &variants),
        check,
        |c, check| {
            let (name, n, k, i) = c.shape;
            if current.as_ref().is_none_or(|(cur, ..)| *cur != name) {
                let wv = rng.vec(n * k, 0.05);
                let xv = rng.vec(m * k, 1.0);
                let bv = rng.vec(n, 0.1);
                let want = if check {
                    let mut y = vec![0.0; m * n];
                    linear::cpu(
                        &linear::HostLaunch {
                            epi,
                            x: &xv,
                            w: &wv,
                            bias: &bv,
                            gamma: &bv,
                            mnk: (m, n, k),
                            scatter: all,
                        },
                        &mut y,
                    );
                    y
                } else {
                    Vec::new()
                };
                let bufs = [
                    gpu.upload("x", &xv).unwrap(),
                    gpu.upload("w", &wv).unwrap(),
                    gpu.upload_f16("w16", &wv).unwrap(),
                    gpu.upload("b", &bv).unwrap(),
                    gpu.storage("y", (m * n * 4) as u64).unwrap(),
                ];
                current = Some((name, bufs, want));
            }
            let (_, [x, w32, w16, b, y], want) = current.as_ref().unwrap();
            let (vname, lin) = &variants[i];
            let shape = (m, n, k);
            let d = match lin {
                Some(l) => {
                    let w = if l.precision() == Precision::F16 {
                        w16
                    } else {
                        w32
                    };
                    l.record(
                        gpu,
                        &linear::Launch {
                            epi,
                            x,
                            w,
                            bias: b,
                            gamma: b,
                            y,
                            mnk: shape,
                            scatter: all,
                        },
                    )
                }
                None => coop.as_ref().unwrap().record(
                    gpu,
                    &linear::Launch {
                        epi,
                        x,
                        w: w16,
                        bias: b,
                        gamma: b,
                        y,
                        mnk: shape,
                        scatter: all,
                    },
                ),
            };
            let s = time(gpu, &d, iters);
            println!(
                "gemm {name:9} batch {batch}: {m}x{k}->{n} {vname:18} {:8.3} ms  {:8.1} GFLOP/s",
                s * 1e3,
                2.0 * (m * n * k) as f64 / s / 1e9
            );
            if !check {
                return Vec::new();
            }
            vec![out(
                "y",
                gpu.download(y, m * n).unwrap(),
                want.clone(),
                c.tol,
            )]
        },
    );
}

fn bench_attention(gpu: &Gpu, rng: &mut Rng, batch: usize, iters: usize, check: bool) {
    let att = attention::Attention::new(gpu, 64).unwrap();
    let m = VITB_TOKENS * batch;
    let qkv_v = rng.vec(m * 2304, 1.0);
    let qkv = gpu.upload("qkv", &qkv_v).unwrap();
    let out_b = gpu.storage("o", (m * 768 * 4) as u64).unwrap();
    // ViT-B/16 at 512²: CLS + 4 registers + 32×32 patches, RoPE fused
    let rs = cases::vitb_attention(batch, 12, 1).shape;
    let (cos_v, sin_v) = rope::tables(32, 32, 64, 100.0);
    let (cos, sin) = (
        gpu.upload("cos", &cos_v).unwrap(),
        gpu.upload("sin", &sin_v).unwrap(),
    );
    let want = if check {
        let mut rotated = qkv_v.clone();
        rope::cpu(&rs, &cos_v, &sin_v, &mut rotated);
        attention::cpu(&rotated, rs.batch, rs.tokens, rs.heads, rs.head_dim)
    } else {
        Vec::new()
    };
    // the key range in 1 (no merge) to 8 ranges (partials + merge): the data to set
    // `attention::splits_for`'s target from; "(auto)" marks the student's choice
    let auto = att.splits_for(&rs);
    let flops = 4.0 * (batch * 12 * 1029 * 1029 * 64) as f64;
    let table: Vec<Case<Att>> = [1usize, 2, 3, 4, 6, 8]
        .into_iter()
        .map(|splits| {
            let a = cases::vitb_attention(batch, 12, splits);
            case(
                format!("ViT-B batch {batch}, {splits} key ranges"),
                a,
                cases::SOFTMAX_SUM,
            )
        })
        .collect();
    drive("bench attention", &table, check, |c, check| {
        let splits = c.shape.splits;
        let part = gpu
            .storage("partials", att.scratch_bytes(&rs, splits).max(4))
            .unwrap();
        let ds = att.record_split(gpu, &rs, [&qkv, &cos, &sin, &out_b], Some((&part, splits)));
        let refs: Vec<&ops::Dispatch> = ds.iter().collect();
        let s = time_all(gpu, &refs, iters);
        println!(
            "attention 12 heads x 1029 x 64 batch {batch}, {splits} key ranges{}:  {:8.3} ms  {:8.1} GFLOP/s",
            if splits == auto { " (auto)" } else { "" },
            s * 1e3,
            flops / s / 1e9
        );
        if !check {
            return Vec::new();
        }
        vec![out(
            "o",
            gpu.download(&out_b, m * 768).unwrap(),
            want.clone(),
            c.tol,
        )]
    });
}

/// The teacher readout at K = 256, C = 2560 on one 8192-token chunk (the default), then the
/// k-means assignment (`travpro bank`) on the same tokens and bank.
fn bench_teacher_and_kmeans(gpu: &Gpu, rng: &mut Rng, iters: usize, check: bool) {
    let op = teacher::Teacher::new(gpu).unwrap();
    let (n, k, c) = CHUNK_NKC;
    let up = |name: &str, v: &[f32]| gpu.upload(name, v).unwrap();
    let tokens_v = rng.vec(n * c, 1.0);
    let mean_v = rng.vec(c, 0.1);
    let std_v = vec![1.0; c];
    let bank_v = rng.vec(k * c, 0.5);
    let scores_v = rng.vec(k, 1.0);
    let tokens = up("tokens", &tokens_v);
    let mean = up("mean", &mean_v);
    let std = up("std", &std_v);
    let bank = up("bank", &bank_v);
    let scores = up("scores", &scores_v);
    let dhat = gpu.storage("dhat", (n * 4) as u64).unwrap();
    let alpha = gpu.storage("alpha", (n * k * 4) as u64).unwrap();
    let scalars = teacher::Scalars {
        log_tau: -2.0,
        map_mean: 0.0,
        map_std: 1.0,
    };
    let want = if check {
        let nkc = (n, k, c);
        teacher::cpu(&tokens_v, &mean_v, &std_v, &bank_v, &scores_v, nkc, scalars).0
    } else {
        Vec::new()
    };
    // C = 2560 terms per dot product: the bound for sums over ≤ 3072 terms
    assert!(c <= 3072);
    let table = vec![
        case(
            format!("{n} tokens K={k} C={c}"),
            false,
            cases::F32_LONG_SUM,
        ),
        case(
            format!("{n} tokens K={k} C={c} +alpha"),
            true,
            cases::F32_LONG_SUM,
        ),
    ];
    drive("bench teacher", &table, check, |cs, check| {
        let a = cs.shape.then_some(&alpha);
        let launch = teacher::Launch {
            tokens: &tokens,
            mean: &mean,
            std: &std,
            bank: &bank,
            scores: &scores,
            dhat: &dhat,
            alpha: a,
            nkc: (n, k, c),
            scalars,
        };
        let d = op.record(gpu, &launch);
        let s = time(gpu, &d, iters);
        println!(
            "teacher {n} tokens K={k} C={c}{}:  {:8.3} ms  {:8.0} tokens/s  {:8.1} GB/s of f32 tokens  {:8.1} GFLOP/s",
            if a.is_some() { " +alpha" } else { "" },
            s * 1e3,
            n as f64 / s,
            (n * c * 4) as f64 / s / 1e9,
            2.0 * (n * k * c) as f64 / s / 1e9
        );
        if !check {
            return Vec::new();
        }
        vec![out(
            "d̂",
            gpu.download(&dhat, n).unwrap(),
            want.clone(),
            cs.tol,
        )]
    });
    // the k-means assignment (`travpro bank`) at K = 256, C = 2560 on one 8192-token chunk
    let km = kmeans::Scores::new(gpu).unwrap();
    let hn_v = rng.vec(k, 1.0);
    let hn = up("half norms", &hn_v);
    let best = gpu.storage("best", (n * 2 * 4) as u64).unwrap();
    let table = vec![case(
        format!("assign {n} tokens K={k} C={c}"),
        (),
        Tol::rel(
            1e-5,
            "unused: the best score's bound is 1e-5 of the largest |score|",
        ),
    )];
    drive("bench kmeans", &table, check, |_, check| {
        let d = km.record_assign(gpu, &tokens, &bank, &hn, &best, (n, k, c));
        let s = time(gpu, &d, iters);
        println!(
            "kmeans assign {n} tokens K={k} C={c}:  {:8.3} ms  {:8.0} tokens/s  {:8.1} GFLOP/s",
            s * 1e3,
            n as f64 / s,
            2.0 * (n * k * c) as f64 / s / 1e9
        );
        if !check {
            return Vec::new();
        }
        // each token's best score against the reference's row maximum, to 1e-5 of the largest
        // |score| (tests/bank.rs)
        let want = kmeans::cpu_scores(&tokens_v, &bank_v, &hn_v, (n, k, c));
        let scale = want.iter().map(|v| v.abs()).fold(0.0, f64::max);
        let tops = want
            .chunks(k)
            .map(|row| row.iter().cloned().fold(f64::NEG_INFINITY, f64::max) as f32)
            .collect();
        let got = gpu.download(&best, n * 2).unwrap();
        let best_scores = got.chunks(2).map(|p| p[0]).collect();
        let near_top = Tol::abs(1e-5 * scale, "best score: 1e-5 of the largest |score|");
        vec![out("best score", best_scores, tops, near_top)]
    });
}

fn main() {
    let iters: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(3);
    let check = std::env::var("BENCH_CHECK").is_ok_and(|v| v == "1");
    let gpu = Gpu::new().expect("no GPU adapter");
    println!(
        "adapter: {}; {iters} iterations each{}",
        gpu.describe(),
        if check { "; outputs checked" } else { "" }
    );
    let batches: Vec<usize> = std::env::var("BENCH_BATCHES")
        .unwrap_or_else(|_| "1,8".into())
        .split(',')
        .filter_map(|b| b.parse().ok())
        .collect();
    let mut rng = Rng::new(1);
    for &batch in &batches {
        bench_gemms(&gpu, &mut rng, batch, iters, check);
        bench_attention(&gpu, &mut rng, batch, iters, check);
    }
    bench_teacher_and_kmeans(&gpu, &mut rng, iters, check);
}
