//! Kernel throughput at the ViT-B/16 @ 512² shapes and of the teacher readout and the k-means
//! assignment at K = 256, C = 2560, on whatever adapter the environment selects: `cargo bench --bench kernels
//! [-- ITERS]`. GPU time per launch from timestamp queries (the fastest of ITERS), or wall-clock
//! per submit + wait where the adapter has no timestamps. On lavapipe these numbers are for information only:
//! lavapipe is a correctness device.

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

fn main() {
    let iters: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(3);
    let gpu = Gpu::new().expect("no GPU adapter");
    println!("adapter: {}; {iters} iterations each", gpu.describe());
    // GEMM variants: the old 64×64 kernel, the tiled template (auto tile and 128×128) at f32 and
    // at f16 weights, and the cooperative-matrix kernel where the adapter offers it
    use linear::{Precision, Tile};
    let mut variants: Vec<(String, Option<linear::Linear>)> = Vec::new();
    for (p, t) in [
        (Precision::F32, Tile::Legacy64),
        (Precision::F32, Tile::Auto),
        (Precision::F32, Tile::T128x128),
        (Precision::F16, Tile::Auto),
    ] {
        if p.supported(&gpu) {
            let l = linear::Linear::with_config(&gpu, p, t).unwrap();
            variants.push((format!("{p} {t:?}"), Some(l)));
        }
    }
    let coop = coop::CoopLinear::new(&gpu).ok();
    if coop.is_some() {
        variants.push(("f16 coop".into(), None));
    }
    let batches: Vec<usize> = std::env::var("BENCH_BATCHES")
        .unwrap_or_else(|_| "1,8".into())
        .split(',')
        .filter_map(|b| b.parse().ok())
        .collect();
    let mut rng = Rng::new(1);
    for &batch in &batches {
        let m = 1029 * batch;
        for (name, n, k) in [
            ("qkv", 2304, 768),
            ("o_proj", 768, 768),
            ("mlp_up", 3072, 768),
            ("mlp_down", 768, 3072),
        ] {
            let wv = rng.vec(n * k, 0.05);
            let x = gpu.upload("x", &rng.vec(m * k, 1.0)).unwrap();
            let w32 = gpu.upload("w", &wv).unwrap();
            let w16 = gpu.upload_f16("w16", &wv).unwrap();
            let b = gpu.upload("b", &rng.vec(n, 0.1)).unwrap();
            let y = gpu.storage("y", (m * n * 4) as u64).unwrap();
            let shape = (m, n, k);
            let all = linear::Scatter::contiguous(m);
            let epi = linear::Epilogue::Bias;
            for (vname, lin) in &variants {
                let d = match lin {
                    Some(l) => {
                        let w = if l.precision() == Precision::F16 {
                            &w16
                        } else {
                            &w32
                        };
                        l.record(
                            &gpu,
                            &linear::Launch {
                                epi,
                                x: &x,
                                w,
                                bias: &b,
                                gamma: &b,
                                y: &y,
                                mnk: shape,
                                scatter: all,
                            },
                        )
                    }
                    None => coop.as_ref().unwrap().record(
                        &gpu,
                        &linear::Launch {
                            epi,
                            x: &x,
                            w: &w16,
                            bias: &b,
                            gamma: &b,
                            y: &y,
                            mnk: shape,
                            scatter: all,
                        },
                    ),
                };
                let s = time(&gpu, &d, iters);
                println!(
                    "gemm {name:9} batch {batch}: {m}x{k}->{n} {vname:18} {:8.3} ms  {:8.1} GFLOP/s",
                    s * 1e3,
                    2.0 * (m * n * k) as f64 / s / 1e9
                );
            }
        }
        let att = attention::Attention::new(&gpu, 64).unwrap();
        let qkv = gpu.upload("qkv", &rng.vec(m * 2304, 1.0)).unwrap();
        let out = gpu.storage("o", (m * 768 * 4) as u64).unwrap();
        // ViT-B/16 at 512²: CLS + 4 registers + 32×32 patches, RoPE fused
        let rs = rope::Shape {
            batch,
            tokens: 1029,
            prefix: 5,
            hp: 32,
            wp: 32,
            heads: 12,
            head_dim: 64,
        };
        let (cos, sin) = rope::tables(32, 32, 64, 100.0);
        let (cos, sin) = (
            gpu.upload("cos", &cos).unwrap(),
            gpu.upload("sin", &sin).unwrap(),
        );
        // the key range in 1 (no merge) to 8 ranges (partials + merge): the data to set
        // `attention::splits_for`'s target from; "(auto)" marks the student's choice
        let auto = att.splits_for(&rs);
        let flops = 4.0 * (batch * 12 * 1029 * 1029 * 64) as f64;
        for splits in [1usize, 2, 3, 4, 6, 8] {
            let part = gpu
                .storage("partials", att.scratch_bytes(&rs, splits).max(4))
                .unwrap();
            let ds = att.record_split(&gpu, &rs, [&qkv, &cos, &sin, &out], Some((&part, splits)));
            let refs: Vec<&ops::Dispatch> = ds.iter().collect();
            let s = time_all(&gpu, &refs, iters);
            println!(
                "attention 12 heads x 1029 x 64 batch {batch}, {splits} key ranges{}:  {:8.3} ms  {:8.1} GFLOP/s",
                if splits == auto { " (auto)" } else { "" },
                s * 1e3,
                flops / s / 1e9
            );
        }
    }
    // the teacher readout at K = 256, C = 2560 on one 8192-token chunk (the default)
    let op = teacher::Teacher::new(&gpu).unwrap();
    let (n, k, c) = (8192, 256, 2560);
    let up = |name: &str, v: &[f32]| gpu.upload(name, v).unwrap();
    let tokens = up("tokens", &rng.vec(n * c, 1.0));
    let mean = up("mean", &rng.vec(c, 0.1));
    let std = up("std", &vec![1.0; c]);
    let bank = up("bank", &rng.vec(k * c, 0.5));
    let scores = up("scores", &rng.vec(k, 1.0));
    let dhat = gpu.storage("dhat", (n * 4) as u64).unwrap();
    let alpha = gpu.storage("alpha", (n * k * 4) as u64).unwrap();
    let scalars = teacher::Scalars {
        log_tau: -2.0,
        map_mean: 0.0,
        map_std: 1.0,
    };
    for a in [None, Some(&alpha)] {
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
        let d = op.record(&gpu, &launch);
        let s = time(&gpu, &d, iters);
        println!(
            "teacher {n} tokens K={k} C={c}{}:  {:8.3} ms  {:8.0} tokens/s  {:8.1} GB/s of f32 tokens  {:8.1} GFLOP/s",
            if a.is_some() { " +alpha" } else { "" },
            s * 1e3,
            n as f64 / s,
            (n * c * 4) as f64 / s / 1e9,
            2.0 * (n * k * c) as f64 / s / 1e9
        );
    }
    // the k-means assignment (`travpro bank`) at K = 256, C = 2560 on one 8192-token chunk
    let km = kmeans::Scores::new(&gpu).unwrap();
    let hn = up("half norms", &rng.vec(k, 1.0));
    let best = gpu.storage("best", (n * 2 * 4) as u64).unwrap();
    let d = km.record_assign(&gpu, &tokens, &bank, &hn, &best, (n, k, c));
    let s = time(&gpu, &d, iters);
    println!(
        "kmeans assign {n} tokens K={k} C={c}:  {:8.3} ms  {:8.0} tokens/s  {:8.1} GFLOP/s",
        s * 1e3,
        n as f64 / s,
        2.0 * (n * k * c) as f64 / s / 1e9
    );
}
