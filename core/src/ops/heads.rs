//! The two heads at every cell: `π = σ(nonground·φ + b)` and `d = preference·φ + b`, plus the
//! site adapter's `residual·φ + b` when one is active. Kernel: `shaders/heads.wgsl`.

use super::tensor::{Affine, GpuTensor};
use super::{grid_1d, Access, Dispatch, Kernel, KernelSource};
use crate::gpu::Gpu;
use anyhow::Result;

const SRC: &str = include_str!("../../shaders/heads.wgsl");

crate::uniform! {
    pub struct Params {
        pub cells: u32,
        pub c: u32,
        pub _pad: [u32; 2],
    }
}

pub fn source() -> KernelSource {
    let access = [
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
        Access::ReadWrite,
    ];
    KernelSource::new::<Params>("heads", SRC, "main", &access)
}

pub struct Heads {
    kernel: Kernel,
}

impl Heads {
    pub fn new(gpu: &Gpu) -> Result<Heads> {
        Ok(Heads {
            kernel: source().compile(gpu)?,
        })
    }

    /// `phi` [cells, C′], `head.weight` [3, C′] (nonground, preference, residual),
    /// `head.bias` \[4\] (b_n, b_p, b_r, 0) → `pi`, `d` \[cells\]. Panics when the shapes disagree.
    pub fn record(
        &self,
        gpu: &Gpu,
        phi: &GpuTensor,
        head: &Affine,
        pi: &GpuTensor,
        d: &GpuTensor,
    ) -> Dispatch {
        let (cells, c) = (phi.rows(), phi.cols());
        let check = |t: &GpuTensor, what: &str, shape: &[usize]| {
            t.expect_shape(&format!("heads of phi {:?}: {what}", phi.shape), shape)
                .unwrap_or_else(|e| panic!("{e:#}"))
        };
        check(&head.weight, "weight", &[3, c]);
        check(&head.bias, "bias", &[4]);
        check(pi, "pi", &[cells]);
        check(d, "d", &[cells]);
        let (phi, w, b) = (&phi.buffer, &head.weight.buffer, &head.bias.buffer);
        let (pi, d) = (&pi.buffer, &d.buffer);
        let params = Params {
            cells: cells as u32,
            c: c as u32,
            _pad: [0; 2],
        };
        self.kernel
            .dispatch(gpu, &params, &[phi, w, b, pi, d], grid_1d(cells, 64))
    }
}

/// CPU reference: returns (π, d′).
pub fn cpu(phi: &[f32], w: &[f32], b: &[f32], cells: usize, c: usize) -> (Vec<f32>, Vec<f32>) {
    let mut pi = vec![0f32; cells];
    let mut d = vec![0f32; cells];
    for i in 0..cells {
        let f = &phi[i * c..(i + 1) * c];
        let dot = |row: usize| {
            f.iter()
                .zip(&w[row * c..(row + 1) * c])
                .map(|(&a, &x)| a as f64 * x as f64)
                .sum::<f64>()
        };
        let n = dot(0) + b[0] as f64;
        pi[i] = (1.0 / (1.0 + (-n).exp())) as f32;
        d[i] = ((dot(1) + b[1] as f64) + (dot(2) + b[2] as f64)) as f32;
    }
    (pi, d)
}
