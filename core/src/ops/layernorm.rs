//! LayerNorm over the last dimension (torch.nn.LayerNorm). Kernel: `shaders/layernorm.wgsl`.

use super::tensor::{Affine, GpuTensor};
use super::{grid_rows, Access, Dispatch, Kernel, KernelSource};
use crate::gpu::Gpu;
use anyhow::Result;

const SRC: &str = include_str!("../../shaders/layernorm.wgsl");

crate::uniform! {
    pub struct Params {
        pub rows: u32,
        pub d: u32,
        pub eps: f32,
        pub _pad: u32,
    }
}

pub fn source() -> KernelSource {
    let access = [Access::Read, Access::Read, Access::Read, Access::ReadWrite];
    KernelSource::new::<Params>("layernorm", SRC, "main", &access)
}

pub struct LayerNorm {
    kernel: Kernel,
}

impl LayerNorm {
    pub fn new(gpu: &Gpu) -> Result<LayerNorm> {
        Ok(LayerNorm {
            kernel: source().compile(gpu)?,
        })
    }

    /// Records `y = layernorm(x) · weight + bias` row by row: x and y [rows, d], the
    /// affine's weight and bias \[d\]. Panics when the shapes disagree.
    pub fn record(
        &self,
        gpu: &Gpu,
        x: &GpuTensor,
        affine: &Affine,
        y: &GpuTensor,
        eps: f32,
    ) -> Dispatch {
        let (rows, d) = (x.rows(), x.cols());
        let check = |t: &GpuTensor, what: &str, shape: &[usize]| {
            t.expect_shape(&format!("layernorm of x {:?}: {what}", x.shape), shape)
                .unwrap_or_else(|e| panic!("{e:#}"))
        };
        check(&affine.weight, "weight", &[d]);
        check(&affine.bias, "bias", &[d]);
        check(y, "y", &x.shape);
        let (x, weight, bias, y) = (
            &x.buffer,
            &affine.weight.buffer,
            &affine.bias.buffer,
            &y.buffer,
        );
        let params = Params {
            rows: rows as u32,
            d: d as u32,
            eps,
            _pad: 0,
        };
        self.kernel
            .dispatch(gpu, &params, &[x, weight, bias, y], grid_rows(rows))
    }
}

/// CPU reference (f64).
pub fn cpu(x: &[f32], weight: &[f32], bias: &[f32], rows: usize, d: usize, eps: f32) -> Vec<f32> {
    let mut y = vec![0f32; rows * d];
    for r in 0..rows {
        let row = &x[r * d..(r + 1) * d];
        let mean = row.iter().map(|&v| v as f64).sum::<f64>() / d as f64;
        let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / d as f64;
        let inv = 1.0 / (var + eps as f64).sqrt();
        for i in 0..d {
            y[r * d + i] =
                ((row[i] as f64 - mean) * inv * weight[i] as f64 + bias[i] as f64) as f32;
        }
    }
    y
}
