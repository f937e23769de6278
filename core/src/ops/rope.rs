//! 2-D rotary position embedding (DINOv3) on the q and k of patch tokens, in place in the fused
//! qkv buffer. Kernel: `shaders/rope.wgsl`. The cos/sin tables are built once per model by
//! [`tables`], exactly as transformers' `DINOv3ViTRotaryEmbedding` does (in f32).

use super::{grid_1d, Access, Dispatch, GpuTensor, Kernel, KernelSource};
use crate::gpu::Gpu;
use anyhow::Result;

const SRC: &str = include_str!("../../shaders/rope.wgsl");

crate::uniform! {
    pub struct Params {
        pub b: u32,
        pub n: u32,
        pub r1: u32,
        pub np: u32,
        pub heads: u32,
        pub hd: u32,
        pub d: u32,
        pub _pad: u32,
    }
}

pub fn source() -> KernelSource {
    let access = [Access::Read, Access::Read, Access::ReadWrite];
    KernelSource::new::<Params>("rope", SRC, "main", &access)
}

/// Where RoPE applies: `batch` sequences of `tokens` rows, the first `prefix` of which are
/// CLS/registers, the rest a `hp`×`wp` patch grid; `heads` heads of width `head_dim`.
#[derive(Clone, Copy, Debug)]
pub struct Shape {
    pub batch: usize,
    pub tokens: usize,
    pub prefix: usize,
    pub hp: usize,
    pub wp: usize,
    pub heads: usize,
    pub head_dim: usize,
}

impl Shape {
    fn params(&self) -> Params {
        Params {
            b: self.batch as u32,
            n: self.tokens as u32,
            r1: self.prefix as u32,
            np: (self.hp * self.wp) as u32,
            heads: self.heads as u32,
            hd: self.head_dim as u32,
            d: (self.heads * self.head_dim) as u32,
            _pad: 0,
        }
    }
}

/// cos and sin tables [hp·wp, head_dim]:
/// `inv[j] = 1/θ^(4j/head_dim)`, coords `(i + 0.5)/n · 2 − 1`, angles `2π·coord·inv` (rows then
/// columns), tiled twice. Computed in f32 as transformers does.
pub fn tables(hp: usize, wp: usize, head_dim: usize, theta: f64) -> (Vec<f32>, Vec<f32>) {
    let q = head_dim / 4;
    // torch.arange(0, 1, 4 / head_dim) in f32, then base ** that in f32
    let inv: Vec<f32> = (0..q)
        .map(|j| {
            let e = (j as f32) * (4.0f32 / head_dim as f32);
            1.0f32 / (theta as f32).powf(e)
        })
        .collect();
    let mut cos = vec![0f32; hp * wp * head_dim];
    let mut sin = vec![0f32; hp * wp * head_dim];
    let two_pi = 2.0f32 * std::f32::consts::PI;
    for r in 0..hp {
        for c in 0..wp {
            let y = ((r as f32 + 0.5) / hp as f32) * 2.0 - 1.0;
            let x = ((c as f32 + 0.5) / wp as f32) * 2.0 - 1.0;
            let t = (r * wp + c) * head_dim;
            for (j, &f) in inv.iter().enumerate() {
                for (k, coord) in [(j, y), (q + j, x)] {
                    let a = two_pi * coord * f;
                    for rep in [0, head_dim / 2] {
                        cos[t + rep + k] = a.cos();
                        sin[t + rep + k] = a.sin();
                    }
                }
            }
        }
    }
    (cos, sin)
}

pub struct Rope {
    kernel: Kernel,
}

impl Rope {
    pub fn new(gpu: &Gpu) -> Result<Rope> {
        Ok(Rope {
            kernel: source().compile(gpu)?,
        })
    }

    pub fn record(
        &self,
        gpu: &Gpu,
        s: &Shape,
        cos: &GpuTensor,
        sin: &GpuTensor,
        qkv: &GpuTensor,
    ) -> Dispatch {
        let hd = s.head_dim;
        cos.assert_shape("rope: cos", &[s.hp * s.wp, hd]);
        sin.assert_shape("rope: sin", &[s.hp * s.wp, hd]);
        qkv.assert_shape("rope: qkv", &[s.batch * s.tokens, 3 * s.heads * hd]);
        let (cos, sin, qkv) = (&cos.buffer, &sin.buffer, &qkv.buffer);
        let n = s.batch * s.hp * s.wp * s.heads * s.head_dim;
        self.kernel
            .dispatch(gpu, &s.params(), &[cos, sin, qkv], grid_1d(n, 256))
    }
}

/// CPU reference, in place on `qkv` [B·N, 3·D].
pub fn cpu(s: &Shape, cos: &[f32], sin: &[f32], qkv: &mut [f32]) {
    let d = s.heads * s.head_dim;
    let half = s.head_dim / 2;
    for b in 0..s.batch {
        for patch in 0..s.hp * s.wp {
            let row = b * s.tokens + s.prefix + patch;
            for which in 0..2 {
                for h in 0..s.heads {
                    let base = row * 3 * d + which * d + h * s.head_dim;
                    let v: Vec<f32> = qkv[base..base + s.head_dim].to_vec();
                    for i in 0..s.head_dim {
                        let rot = if i < half { -v[i + half] } else { v[i - half] };
                        let t = patch * s.head_dim + i;
                        qkv[base + i] = v[i] * cos[t] + rot * sin[t];
                    }
                }
            }
        }
    }
}
