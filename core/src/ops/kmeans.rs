//! Scores of tokens against a bank, score_k(z) = zᵀB_k − hn_k, one 64-token block per workgroup
//! (the teacher's GEMM tile). Kernel: `shaders/kmeans.wgsl`. `MODE` = 0 builds the k-means
//! assignment (argmax_k with hn = ½‖B_k‖², ties to the smallest k: out [N, 2] = (score, k));
//! `MODE` = 1 writes every score (out [N, K]): k-means++ distances and the readout's logits
//! (hn = 0). Tokens arrive standardised and ℓ2-normalised.

use super::{grid_1d, Access, Dispatch, Kernel, KernelSource};
use crate::gpu::Gpu;
use anyhow::Result;

const SRC: &str = include_str!("../../shaders/kmeans.wgsl");

/// Tokens per workgroup (the kernel's `BN`).
pub const TOKENS_PER_GROUP: usize = 64;

crate::uniform! {
    pub struct Params {
        pub n: u32,
        pub k: u32,
        pub c: u32,
        pub _pad0: u32,
    }
}

/// The assignment (`all` false: best score and its k) or every score (override `MODE`).
pub fn source(all: bool) -> KernelSource {
    let access = [Access::Read, Access::Read, Access::Read, Access::ReadWrite];
    KernelSource::new::<Params>("kmeans", SRC, "main", &access)
        .constant("MODE", if all { 1.0 } else { 0.0 })
}

/// Both variants of the kernel.
pub struct Scores {
    assign: Kernel,
    all: Kernel,
}

impl Scores {
    pub fn new(gpu: &Gpu) -> Result<Scores> {
        Ok(Scores {
            assign: source(false).compile(gpu)?,
            all: source(true).compile(gpu)?,
        })
    }

    /// Records the assignment of `n` tokens: `tokens` [n, C], `bank` [K, C], `hn` \[K\] →
    /// `out` [n, 2] (best score, its k as f32).
    pub fn record_assign(
        &self,
        gpu: &Gpu,
        tokens: &wgpu::Buffer,
        bank: &wgpu::Buffer,
        hn: &wgpu::Buffer,
        out: &wgpu::Buffer,
        (n, k, c): (usize, usize, usize),
    ) -> Dispatch {
        self.record(&self.assign, gpu, [tokens, bank, hn, out], (n, k, c))
    }

    /// Records every score: → `out` [n, K].
    pub fn record_all(
        &self,
        gpu: &Gpu,
        tokens: &wgpu::Buffer,
        bank: &wgpu::Buffer,
        hn: &wgpu::Buffer,
        out: &wgpu::Buffer,
        (n, k, c): (usize, usize, usize),
    ) -> Dispatch {
        self.record(&self.all, gpu, [tokens, bank, hn, out], (n, k, c))
    }

    fn record(
        &self,
        kernel: &Kernel,
        gpu: &Gpu,
        b: [&wgpu::Buffer; 4],
        (n, k, c): (usize, usize, usize),
    ) -> Dispatch {
        let params = Params {
            n: n as u32,
            k: k as u32,
            c: c as u32,
            _pad0: 0,
        };
        kernel.dispatch(gpu, &params, &b, grid_1d(n, TOKENS_PER_GROUP))
    }
}

/// CPU reference (f64 dot products): every score [n, K].
pub fn cpu_scores(
    tokens: &[f32],
    bank: &[f32],
    hn: &[f32],
    (n, k, c): (usize, usize, usize),
) -> Vec<f64> {
    let mut out = vec![0f64; n * k];
    for t in 0..n {
        let z = &tokens[t * c..(t + 1) * c];
        for j in 0..k {
            let b = &bank[j * c..(j + 1) * c];
            out[t * k + j] = z
                .iter()
                .zip(b)
                .map(|(&a, &b)| a as f64 * b as f64)
                .sum::<f64>()
                - hn[j] as f64;
        }
    }
    out
}

/// CPU reference of the assignment: (best score, k) per token, ties to the smallest k.
pub fn cpu_assign(
    tokens: &[f32],
    bank: &[f32],
    hn: &[f32],
    (n, k, c): (usize, usize, usize),
) -> Vec<(f64, usize)> {
    let s = cpu_scores(tokens, bank, hn, (n, k, c));
    (0..n)
        .map(|t| {
            let row = &s[t * k..(t + 1) * k];
            let mut best = (f64::NEG_INFINITY, 0);
            for (j, &v) in row.iter().enumerate() {
                if v > best.0 {
                    best = (v, j);
                }
            }
            best
        })
        .collect()
}
