//! Adaptive average pooling of the patch-token map to the output grid, with PyTorch's
//! `adaptive_avg_pool2d` windows. Kernel: `shaders/pool.wgsl`.

use super::{grid_1d, Access, Dispatch, GpuTensor, Kernel, KernelSource};
use crate::gpu::Gpu;
use anyhow::Result;

const SRC: &str = include_str!("../../shaders/pool.wgsl");

crate::uniform! {
    pub struct Params {
        pub b: u32,
        pub n: u32,
        pub r1: u32,
        pub hp: u32,
        pub wp: u32,
        pub gh: u32,
        pub gw: u32,
        pub d: u32,
    }
}

pub fn source() -> KernelSource {
    KernelSource::new::<Params>("pool", SRC, "main", &[Access::Read, Access::ReadWrite])
}

/// `batch` sequences of `tokens` rows of width `d`: `prefix` rows, then an `hp`×`wp` patch map,
/// pooled to `gh`×`gw`.
#[derive(Clone, Copy, Debug)]
pub struct Shape {
    pub batch: usize,
    pub tokens: usize,
    pub prefix: usize,
    pub hp: usize,
    pub wp: usize,
    pub gh: usize,
    pub gw: usize,
    pub d: usize,
}

/// The window `[start, end)` of output index `i` of `out` cells over `len` inputs.
pub fn window(i: usize, len: usize, out: usize) -> (usize, usize) {
    ((i * len) / out, ((i + 1) * len).div_ceil(out))
}

pub struct Pool {
    kernel: Kernel,
}

impl Pool {
    pub fn new(gpu: &Gpu) -> Result<Pool> {
        Ok(Pool {
            kernel: source().compile(gpu)?,
        })
    }

    /// `src` [B·N, D] → `dst` [B·gh·gw, D].
    pub fn record(&self, gpu: &Gpu, s: &Shape, src: &GpuTensor, dst: &GpuTensor) -> Dispatch {
        src.assert_shape("pool: tokens", &[s.batch * s.tokens, s.d]);
        dst.assert_shape("pool: cells", &[s.batch * s.gh * s.gw, s.d]);
        let (src, dst) = (&src.buffer, &dst.buffer);
        let params = Params {
            b: s.batch as u32,
            n: s.tokens as u32,
            r1: s.prefix as u32,
            hp: s.hp as u32,
            wp: s.wp as u32,
            gh: s.gh as u32,
            gw: s.gw as u32,
            d: s.d as u32,
        };
        self.kernel.dispatch(
            gpu,
            &params,
            &[src, dst],
            grid_1d(s.batch * s.gh * s.gw * s.d, 256),
        )
    }
}

/// CPU reference.
pub fn cpu(s: &Shape, src: &[f32]) -> Vec<f32> {
    let mut out = vec![0f32; s.batch * s.gh * s.gw * s.d];
    for b in 0..s.batch {
        for i in 0..s.gh {
            let (r0, r1) = window(i, s.hp, s.gh);
            for j in 0..s.gw {
                let (c0, c1) = window(j, s.wp, s.gw);
                let cnt = ((r1 - r0) * (c1 - c0)) as f64;
                for d in 0..s.d {
                    let mut acc = 0f64;
                    for r in r0..r1 {
                        for c in c0..c1 {
                            acc += src[(b * s.tokens + s.prefix + r * s.wp + c) * s.d + d] as f64;
                        }
                    }
                    out[((b * s.gh + i) * s.gw + j) * s.d + d] = (acc / cnt) as f32;
                }
            }
        }
    }
    out
}
