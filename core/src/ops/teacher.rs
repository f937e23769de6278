//! The teacher readout through a prototype bank, fused into one pass per 64-token block:
//! standardise, ℓ2-normalise, logits against the bank / τ, online softmax over K, the score dot
//! product and the map normalisation. Kernel: `shaders/teacher.wgsl`; `WRITE_ALPHA` = 1 builds the
//! variant that also writes the soft assignments α [N, K].

use super::{grid_1d, Access, Dispatch, Kernel, KernelSource};
use crate::gpu::Gpu;
use anyhow::Result;

const SRC: &str = include_str!("../../shaders/teacher.wgsl");

/// Tokens per workgroup (the kernel's `BN`).
pub const TOKENS_PER_GROUP: usize = 64;

crate::uniform! {
    pub struct Params {
        pub n: u32,
        pub k: u32,
        pub c: u32,
        pub _pad0: u32,
        pub inv_tau: f32,
        pub map_mean: f32,
        pub map_std: f32,
        pub _pad1: u32,
    }
}

/// The readout, with (`write_alpha`) or without the α output (override `WRITE_ALPHA`).
pub fn source(write_alpha: bool) -> KernelSource {
    let access = [
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
        Access::ReadWrite,
    ];
    KernelSource::new::<Params>("teacher", SRC, "main", &access)
        .constant("WRITE_ALPHA", if write_alpha { 1.0 } else { 0.0 })
}

/// The scalars of the readout.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Scalars {
    pub log_tau: f32,
    pub map_mean: f32,
    pub map_std: f32,
}

/// Both variants of the kernel (maps only; maps and α).
pub struct Teacher {
    plain: Kernel,
    with_alpha: Kernel,
    /// bound as α by the plain variant, which never touches it
    unused_alpha: wgpu::Buffer,
}

impl Teacher {
    pub fn new(gpu: &Gpu) -> Result<Teacher> {
        Ok(Teacher {
            plain: source(false).compile(gpu)?,
            with_alpha: source(true).compile(gpu)?,
            unused_alpha: gpu.storage("teacher unused alpha", 4)?,
        })
    }

    /// Records the readout of `n` tokens: `tokens` [n, C], `mean`/`std` \[C\], `bank` [K, C],
    /// `scores` \[K\] → `dhat` \[n\]; with `alpha` given, also α [n, K] into it.
    pub fn record(&self, gpu: &Gpu, l: &Launch) -> Dispatch {
        let (n, k, c) = l.nkc;
        let s = l.scalars;
        let (tokens, mean, std, bank, scores, dhat) =
            (l.tokens, l.mean, l.std, l.bank, l.scores, l.dhat);
        let params = Params {
            n: n as u32,
            k: k as u32,
            c: c as u32,
            _pad0: 0,
            inv_tau: (-(s.log_tau as f64)).exp() as f32,
            map_mean: s.map_mean,
            map_std: s.map_std,
            _pad1: 0,
        };
        let (kernel, a) = match l.alpha {
            Some(a) => (&self.with_alpha, a),
            None => (&self.plain, &self.unused_alpha),
        };
        kernel.dispatch(
            gpu,
            &params,
            &[tokens, mean, std, bank, scores, dhat, a],
            grid_1d(n, TOKENS_PER_GROUP),
        )
    }
}

/// One readout launch on raw buffers (see [`Teacher::record`]); `nkc` = (tokens, bank rows,
/// channels).
#[derive(Clone, Copy)]
pub struct Launch<'a> {
    pub tokens: &'a wgpu::Buffer,
    pub mean: &'a wgpu::Buffer,
    pub std: &'a wgpu::Buffer,
    pub bank: &'a wgpu::Buffer,
    pub scores: &'a wgpu::Buffer,
    pub dhat: &'a wgpu::Buffer,
    pub alpha: Option<&'a wgpu::Buffer>,
    pub nkc: (usize, usize, usize),
    pub scalars: Scalars,
}

/// CPU reference (f64 throughout): returns (d̂ \[n\], α [n, K]).
pub fn cpu(
    tokens: &[f32],
    mean: &[f32],
    std: &[f32],
    bank: &[f32],
    scores: &[f32],
    (n, k, c): (usize, usize, usize),
    s: Scalars,
) -> (Vec<f32>, Vec<f32>) {
    let mut dhat = vec![0f32; n];
    let mut alpha = vec![0f32; n * k];
    let inv_tau = (-(s.log_tau as f64)).exp();
    let mut z = vec![0f64; c];
    let mut logit = vec![0f64; k];
    for t in 0..n {
        let row = &tokens[t * c..(t + 1) * c];
        for i in 0..c {
            z[i] = (row[i] as f64 - mean[i] as f64) / std[i] as f64;
        }
        let norm = z.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-12);
        for (j, l) in logit.iter_mut().enumerate() {
            let b = &bank[j * c..(j + 1) * c];
            *l = z.iter().zip(b).map(|(a, &b)| a * b as f64).sum::<f64>() / norm * inv_tau;
        }
        let mx = logit.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let sum: f64 = logit.iter().map(|l| (l - mx).exp()).sum();
        let mut f = 0.0;
        for j in 0..k {
            let a = (logit[j] - mx).exp() / sum;
            alpha[t * k + j] = a as f32;
            f += a * scores[j] as f64;
        }
        dhat[t] = ((f - s.map_mean as f64) / s.map_std as f64) as f32;
    }
    (dhat, alpha)
}
