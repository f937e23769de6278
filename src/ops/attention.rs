//! Multi-head softmax attention over all tokens of each image (no mask), online softmax, no N×N
//! matrix. Kernel: `shaders/attention.wgsl` (head dim and key-tile size substituted at build).

use super::{Access, Dispatch, Kernel};
use crate::gpu::Gpu;
use anyhow::{bail, Result};

const SRC: &str = include_str!("../../shaders/attention.wgsl");
const QUERIES_PER_GROUP: usize = 64;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable, Default, Debug)]
pub struct Params {
    pub b: u32,
    pub n: u32,
    pub heads: u32,
    pub d: u32,
    pub scale: f32,
    pub _pad: [u32; 3],
}

pub struct Attention {
    kernel: Kernel,
    head_dim: usize,
}

impl Attention {
    /// Builds the kernel for one head dim, with the largest key tile (≤ 32) whose K and V fit the
    /// adapter's workgroup memory.
    pub fn new(gpu: &Gpu, head_dim: usize) -> Result<Attention> {
        if head_dim == 0 || head_dim > 512 {
            bail!("attention: head_dim {head_dim} is not supported (1..=512)");
        }
        let budget = gpu.limits.max_compute_workgroup_storage_size as usize;
        let mut tk = 32;
        while tk > 1 && 2 * tk * head_dim * 4 > budget {
            tk /= 2;
        }
        let src = SRC
            .replace("{{HD}}", &head_dim.to_string())
            .replace("{{TK}}", &tk.to_string());
        let access = [Access::Read, Access::ReadWrite];
        let kernel = Kernel::new(
            gpu,
            &format!("attention_hd{head_dim}"),
            &src,
            "main",
            &[],
            &access,
        )?;
        Ok(Attention { kernel, head_dim })
    }

    /// `qkv` [B·N, 3·D] → `out` [B·N, D].
    pub fn record(
        &self,
        gpu: &Gpu,
        qkv: &wgpu::Buffer,
        out: &wgpu::Buffer,
        batch: usize,
        tokens: usize,
        heads: usize,
    ) -> Dispatch {
        let params = Params {
            b: batch as u32,
            n: tokens as u32,
            heads: heads as u32,
            d: (heads * self.head_dim) as u32,
            scale: (self.head_dim as f32).powf(-0.5),
            _pad: [0; 3],
        };
        let grid = [
            tokens.div_ceil(QUERIES_PER_GROUP) as u32,
            heads as u32,
            batch as u32,
        ];
        self.kernel.dispatch(gpu, &params, &[qkv, out], grid)
    }
}

/// CPU reference (f64 softmax).
pub fn cpu(qkv: &[f32], batch: usize, tokens: usize, heads: usize, head_dim: usize) -> Vec<f32> {
    let d = heads * head_dim;
    let scale = (head_dim as f64).powf(-0.5);
    let mut out = vec![0f32; batch * tokens * d];
    let mut s = vec![0f64; tokens];
    for b in 0..batch {
        for h in 0..heads {
            for i in 0..tokens {
                let q = &qkv[(b * tokens + i) * 3 * d + h * head_dim..][..head_dim];
                let mut mx = f64::MIN;
                for (j, sj) in s.iter_mut().enumerate() {
                    let k = &qkv[(b * tokens + j) * 3 * d + d + h * head_dim..][..head_dim];
                    *sj = q
                        .iter()
                        .zip(k)
                        .map(|(&a, &c)| a as f64 * c as f64)
                        .sum::<f64>()
                        * scale;
                    mx = mx.max(*sj);
                }
                let mut l = 0f64;
                let mut acc = vec![0f64; head_dim];
                for (j, sj) in s.iter().enumerate() {
                    let p = (sj - mx).exp();
                    l += p;
                    let v = &qkv[(b * tokens + j) * 3 * d + 2 * d + h * head_dim..][..head_dim];
                    for (a, &vv) in acc.iter_mut().zip(v) {
                        *a += p * vv as f64;
                    }
                }
                let o = &mut out[(b * tokens + i) * d + h * head_dim..][..head_dim];
                for (oo, a) in o.iter_mut().zip(acc) {
                    *oo = (a / l) as f32;
                }
            }
        }
    }
    out
}
