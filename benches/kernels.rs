//! Kernel throughput at the ViT-B/16 @ 512² shapes, on whatever adapter the environment selects:
//! `cargo bench --bench kernels [-- ITERS]`. Wall-clock per dispatch (submit + wait), so small
//! kernels include launch overhead; issue 5 adds timestamp queries. On lavapipe these numbers
//! are for information only: lavapipe is a correctness device.

use std::time::Instant;
use travpro::gpu::Gpu;
use travpro::ops::{self, attention, linear};
use travpro::seed::Rng;

fn time(gpu: &Gpu, d: &ops::Dispatch, iters: usize) -> f64 {
    let once = || {
        ops::run(gpu, std::slice::from_ref(d));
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

fn main() {
    let iters: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(3);
    let gpu = Gpu::new().expect("no GPU adapter");
    println!("adapter: {}; {iters} iterations each", gpu.describe());
    let lin = linear::Linear::new(&gpu).unwrap();
    let mut rng = Rng::new(1);
    for batch in [1usize, 8] {
        let m = 1029 * batch;
        for (name, n, k) in [
            ("qkv", 2304, 768),
            ("o_proj", 768, 768),
            ("mlp_up", 3072, 768),
            ("mlp_down", 768, 3072),
        ] {
            let x = gpu.upload("x", &rng.vec(m * k, 1.0)).unwrap();
            let w = gpu.upload("w", &rng.vec(n * k, 0.05)).unwrap();
            let b = gpu.upload("b", &rng.vec(n, 0.1)).unwrap();
            let y = gpu.storage("y", (m * n * 4) as u64).unwrap();
            let d = lin.record(
                &gpu,
                linear::Epilogue::Bias,
                &x,
                &w,
                &b,
                &b,
                &y,
                (m, n, k),
                linear::Scatter::contiguous(m),
            );
            let s = time(&gpu, &d, iters);
            println!(
                "gemm {name:9} batch {batch}: {m}x{k}->{n}  {:8.3} ms  {:8.1} GFLOP/s",
                s * 1e3,
                2.0 * (m * n * k) as f64 / s / 1e9
            );
        }
        let att = attention::Attention::new(&gpu, 64).unwrap();
        let qkv = gpu.upload("qkv", &rng.vec(m * 2304, 1.0)).unwrap();
        let out = gpu.storage("o", (m * 768 * 4) as u64).unwrap();
        let d = att.record(&gpu, &qkv, &out, batch, 1029, 12);
        let s = time(&gpu, &d, iters);
        let flops = 4.0 * (batch * 12 * 1029 * 1029 * 64) as f64;
        println!(
            "attention 12 heads x 1029 x 64 batch {batch}:  {:8.3} ms  {:8.1} GFLOP/s",
            s * 1e3,
            flops / s / 1e9
        );
    }
}
