//! Token embedding: unfold the image into patch rows (the patch-embed Conv2d becomes one GEMM,
//! see [`super::linear`]) and write the CLS and register tokens. Kernel: `shaders/embed.wgsl`.

use super::{grid_1d, Access, Dispatch, GpuTensor, Kernel, KernelSource};
use crate::gpu::Gpu;
use anyhow::Result;

const SRC: &str = include_str!("../../shaders/embed.wgsl");

crate::uniform! {
    pub struct Params {
        pub b: u32,
        pub c: u32,
        pub h: u32,
        pub w: u32,
        pub p: u32,
        pub hp: u32,
        pub wp: u32,
        pub n: u32,
        pub r1: u32,
        pub d: u32,
        pub _pad: [u32; 2],
    }
}

/// The kernel at `entry` (`patchify` or `prefix`).
pub fn source(entry: &'static str) -> KernelSource {
    KernelSource::new::<Params>("embed", SRC, entry, &[Access::Read, Access::ReadWrite])
}

/// The shapes both kernels need.
#[derive(Clone, Copy, Debug)]
pub struct Shape {
    pub batch: usize,
    pub channels: usize,
    pub height: usize,
    pub width: usize,
    pub patch: usize,
    /// prefix tokens: 1 (CLS) + registers
    pub prefix: usize,
    pub hidden: usize,
}

impl Shape {
    pub fn hp(&self) -> usize {
        self.height / self.patch
    }
    pub fn wp(&self) -> usize {
        self.width / self.patch
    }
    pub fn tokens(&self) -> usize {
        self.prefix + self.hp() * self.wp()
    }
    fn params(&self) -> Params {
        Params {
            b: self.batch as u32,
            c: self.channels as u32,
            h: self.height as u32,
            w: self.width as u32,
            p: self.patch as u32,
            hp: self.hp() as u32,
            wp: self.wp() as u32,
            n: self.tokens() as u32,
            r1: self.prefix as u32,
            d: self.hidden as u32,
            _pad: [0; 2],
        }
    }
}

pub struct Embed {
    patchify: Kernel,
    prefix: Kernel,
}

impl Embed {
    pub fn new(gpu: &Gpu) -> Result<Embed> {
        Ok(Embed {
            patchify: source("patchify").compile(gpu)?,
            prefix: source("prefix").compile(gpu)?,
        })
    }

    /// `image` [B, C, H, W] → `patches` [B·Hp·Wp, C·P·P].
    pub fn record_patchify(
        &self,
        gpu: &Gpu,
        s: &Shape,
        image: &GpuTensor,
        patches: &GpuTensor,
    ) -> Dispatch {
        let (np, cpp) = (s.batch * s.hp() * s.wp(), s.channels * s.patch * s.patch);
        image.assert_shape("patchify: image", &[s.batch, s.channels, s.height, s.width]);
        patches.assert_shape("patchify: patches", &[np, cpp]);
        let (image, patches) = (&image.buffer, &patches.buffer);
        self.patchify
            .dispatch(gpu, &s.params(), &[image, patches], grid_1d(np * cpp, 256))
    }

    /// `prefix_tokens` [1 + R, D] → the first 1 + R rows of every sequence in `x` [B, N, D].
    pub fn record_prefix(
        &self,
        gpu: &Gpu,
        s: &Shape,
        prefix_tokens: &GpuTensor,
        x: &GpuTensor,
    ) -> Dispatch {
        prefix_tokens.assert_shape("prefix: tokens", &[s.prefix, s.hidden]);
        x.assert_shape("prefix: x", &[s.batch * s.tokens(), s.hidden]);
        let (prefix_tokens, x) = (&prefix_tokens.buffer, &x.buffer);
        let n = s.batch * s.prefix * s.hidden;
        self.prefix
            .dispatch(gpu, &s.params(), &[prefix_tokens, x], grid_1d(n, 256))
    }
}

/// CPU reference of `patchify`.
pub fn cpu_patchify(s: &Shape, image: &[f32]) -> Vec<f32> {
    let (hp, wp, p, c) = (s.hp(), s.wp(), s.patch, s.channels);
    let cols = c * p * p;
    let mut out = vec![0f32; s.batch * hp * wp * cols];
    for b in 0..s.batch {
        for pr in 0..hp {
            for pc in 0..wp {
                let row = (b * hp + pr) * wp + pc;
                for ch in 0..c {
                    for ky in 0..p {
                        for kx in 0..p {
                            let src =
                                ((b * c + ch) * s.height + pr * p + ky) * s.width + pc * p + kx;
                            out[row * cols + (ch * p + ky) * p + kx] = image[src];
                        }
                    }
                }
            }
        }
    }
    out
}

/// CPU reference of `prefix`: writes the prefix rows of `x` [B, N, D].
pub fn cpu_prefix(s: &Shape, prefix_tokens: &[f32], x: &mut [f32]) {
    let n = s.tokens();
    for b in 0..s.batch {
        let dst = b * n * s.hidden;
        x[dst..dst + s.prefix * s.hidden].copy_from_slice(&prefix_tokens[..s.prefix * s.hidden]);
    }
}
