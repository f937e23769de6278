//! Multi-head softmax attention over all tokens of each image (no mask), online softmax, no N×N
//! matrix, with the 2-D RoPE of the patch tokens' q and k fused into the loads (the tables come
//! from [`rope::tables`]; [`rope::cpu`] followed by [`cpu`] is the reference). Kernel:
//! `shaders/attention.wgsl` (head dim, key-tile size and the access section chosen at build).

use super::{rope, Access, Dispatch, Kernel};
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
    /// prefix tokens (CLS + registers), never rotated
    pub r1: u32,
    pub _pad: [u32; 2],
}

/// Keeps the `//#vec4` or the `//#scalar` section of the kernel (up to `//#end`).
fn select_section(src: &str, vec4: bool) -> String {
    let mut out = String::with_capacity(src.len());
    let mut keep = true;
    for line in src.lines() {
        match line.trim() {
            "//#vec4" => keep = vec4,
            "//#scalar" => keep = !vec4,
            "//#end" => keep = true,
            _ if keep => {
                out.push_str(line);
                out.push('\n');
            }
            _ => {}
        }
    }
    out
}

pub struct Attention {
    kernel: Kernel,
    head_dim: usize,
    /// 16-byte loads (head_dim % 8 == 0) rather than scalar ones
    vec4: bool,
}

impl Attention {
    /// Builds the kernel for one head dim (a multiple of 4, as RoPE's quarters need), with the
    /// largest key tile (≤ 32) whose K and V fit the adapter's workgroup memory. Loads are vec4
    /// where `head_dim % 8 == 0` (rows, heads and rotate_half partners all 16-byte aligned),
    /// scalar otherwise. The module is built without runtime bounds checks: `record` checks the
    /// buffer sizes and the kernel guards every index by `tokens` (tests/attention.rs covers
    /// ragged sizes).
    pub fn new(gpu: &Gpu, head_dim: usize) -> Result<Attention> {
        if head_dim == 0 || head_dim > 512 || !head_dim.is_multiple_of(4) {
            bail!("attention: head_dim {head_dim} is not supported (a multiple of 4 in 4..=512)");
        }
        let budget = gpu.limits.max_compute_workgroup_storage_size as usize;
        let mut tk = 32;
        while tk > 1 && 2 * tk * head_dim * 4 > budget {
            tk /= 2;
        }
        let vec4 = head_dim.is_multiple_of(8);
        let src = select_section(SRC, vec4)
            .replace("{{HD}}", &head_dim.to_string())
            .replace("{{TK}}", &tk.to_string());
        let access = [Access::Read, Access::Read, Access::Read, Access::ReadWrite];
        let kernel = Kernel::new_trusted(
            gpu,
            &format!("attention_hd{head_dim}"),
            &src,
            "main",
            &[],
            &access,
        )?;
        Ok(Attention {
            kernel,
            head_dim,
            vec4,
        })
    }

    /// Whether the kernel loads vec4s (else scalars).
    pub fn vec4_loads(&self) -> bool {
        self.vec4
    }

    /// `qkv` [B·N, 3·D] → `out` [B·N, D], RoPE applied on the fly to the q and k of the
    /// `s.hp`×`s.wp` patch tokens behind the `s.prefix` CLS/register tokens; `cos`, `sin` are the
    /// [hp·wp, head_dim] tables of [`rope::tables`] (any buffer when there are no patch tokens).
    /// Panics when the shape does not add up or a buffer is too small (the kernel has no bounds
    /// checks).
    pub fn record(
        &self,
        gpu: &Gpu,
        s: &rope::Shape,
        qkv: &wgpu::Buffer,
        cos: &wgpu::Buffer,
        sin: &wgpu::Buffer,
        out: &wgpu::Buffer,
    ) -> Dispatch {
        assert_eq!(s.head_dim, self.head_dim, "attention: head_dim");
        assert_eq!(
            s.tokens,
            s.prefix + s.hp * s.wp,
            "attention: tokens = prefix + hp·wp"
        );
        let d = s.heads * s.head_dim;
        let f = 4u64;
        let rows = (s.batch * s.tokens) as u64;
        let table = (s.hp * s.wp * s.head_dim) as u64 * f;
        assert!(
            qkv.size() >= rows * 3 * d as u64 * f,
            "attention: qkv buffer"
        );
        assert!(out.size() >= rows * d as u64 * f, "attention: out buffer");
        assert!(
            cos.size() >= table && sin.size() >= table,
            "attention: rope tables"
        );
        let params = Params {
            b: s.batch as u32,
            n: s.tokens as u32,
            heads: s.heads as u32,
            d: d as u32,
            scale: (self.head_dim as f32).powf(-0.5),
            r1: s.prefix as u32,
            _pad: [0; 2],
        };
        let grid = [
            s.tokens.div_ceil(QUERIES_PER_GROUP) as u32,
            s.heads as u32,
            s.batch as u32,
        ];
        self.kernel
            .dispatch(gpu, &params, &[qkv, cos, sin, out], grid)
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
