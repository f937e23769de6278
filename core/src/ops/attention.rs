//! Multi-head softmax attention over all tokens of each image (no mask), online softmax, no N×N
//! matrix, with the 2-D RoPE of the patch tokens' q and k fused into the loads (the tables come
//! from [`rope::tables`]; [`rope::cpu`] followed by [`cpu`] is the reference). Kernel:
//! `shaders/attention.wgsl` (head dim, key-tile size and the access section chosen at build).

use super::{rope, Access, Dispatch, Kernel, KernelSource};
use crate::gpu::Gpu;
use anyhow::{bail, Result};

const SRC: &str = include_str!("../../shaders/attention.wgsl");
const QUERIES_PER_GROUP: usize = 64;

crate::uniform! {
    pub struct Params {
        pub b: u32,
        pub n: u32,
        pub heads: u32,
        pub d: u32,
        pub scale: f32,
        /// prefix tokens (CLS + registers), never rotated
        pub r1: u32,
        pub splits: u32,
        pub tps: u32,
    }
}

/// Split the key range until a launch has about this many workgroups (4 per SM of a 132-SM
/// GPU), so that batch 1 fills the device; never below [`MIN_TILES_PER_SPLIT`] key tiles a split.
pub const TARGET_WORKGROUPS: usize = 528;
/// The fewest key tiles one split of the key range holds.
pub const MIN_TILES_PER_SPLIT: usize = 4;
/// At most this many splits.
pub const MAX_SPLITS: usize = 8;

/// The most key ranges [`Attention::splits_for`] picks.
pub fn max_splits() -> usize {
    MAX_SPLITS
}

/// The kernel for one head dim and key tile, with vec4 or scalar loads, at `entry` (`main`, or
/// `merge` for the split key ranges' partials).
pub fn source(head_dim: usize, tk: usize, vec4: bool, entry: &'static str) -> KernelSource {
    let access = [
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
        Access::ReadWrite,
    ];
    KernelSource::new::<Params>("attention", SRC, entry, &access)
        .trusted()
        .either("vec4", "scalar", vec4)
        .define("HD", head_dim)
        .define("TK", tk)
}

/// Keys per workgroup-memory tile for `head_dim` on an adapter with `budget` bytes of workgroup
/// memory: the largest power of two ≤ 32 whose K and V tiles (2 · tk · head_dim f32) fit (1 at
/// least: then the compile reports the limit).
pub fn key_tile(head_dim: usize, budget: usize) -> usize {
    let mut tk = 32;
    while tk > 1 && 2 * tk * head_dim * 4 > budget {
        tk /= 2;
    }
    tk
}

pub struct Attention {
    kernel: Kernel,
    merge: Kernel,
    head_dim: usize,
    /// 16-byte loads (head_dim % 8 == 0) rather than scalar ones
    vec4: bool,
    /// keys per workgroup-memory tile
    tk: usize,
    /// bound as the partials when the key range is not split
    no_scratch: wgpu::Buffer,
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
        let tk = key_tile(
            head_dim,
            gpu.limits.max_compute_workgroup_storage_size as usize,
        );
        let vec4 = head_dim.is_multiple_of(8);
        let kernel = source(head_dim, tk, vec4, "main").compile(gpu)?;
        let merge = source(head_dim, tk, vec4, "merge").compile(gpu)?;
        Ok(Attention {
            kernel,
            merge,
            head_dim,
            vec4,
            tk,
            no_scratch: gpu.storage("attention.no_partials", 16)?,
        })
    }

    /// Whether the kernel loads vec4s (else scalars).
    pub fn vec4_loads(&self) -> bool {
        self.vec4
    }

    /// Keys per workgroup-memory tile.
    pub fn key_tile(&self) -> usize {
        self.tk
    }

    /// How many key ranges `record_split` uses for shape `s`: enough for about
    /// [`TARGET_WORKGROUPS`] workgroups, each range at least [`MIN_TILES_PER_SPLIT`] tiles.
    pub fn splits_for(&self, s: &rope::Shape) -> usize {
        key_ranges(s, self.tk, MIN_TILES_PER_SPLIT)
    }

    /// Bytes of the partials buffer for `splits` key ranges (0 for one range).
    pub fn scratch_bytes(&self, s: &rope::Shape, splits: usize) -> u64 {
        if splits <= 1 {
            return 0;
        }
        (s.batch * s.heads * s.tokens * splits * (self.head_dim + 2) * 4) as u64
    }

    /// One launch, the key range not split: `qkv` [B·N, 3·D] → `out` [B·N, D], RoPE applied on
    /// the fly to the q and k of the `s.hp`×`s.wp` patch tokens behind the `s.prefix`
    /// CLS/register tokens; `cos`, `sin` are the [hp·wp, head_dim] tables of [`rope::tables`]
    /// (when there are no patch tokens, any buffers of at least 16 bytes).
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
        let mut v = self.record_split(gpu, s, [qkv, cos, sin, out], None);
        v.pop().expect("one launch")
    }

    /// `split` = (scratch, splits): `splits` key ranges (1: one launch, like
    /// [`Attention::record`]; more: the partial launch then the merge, with `scratch` holding
    /// [`Attention::scratch_bytes`]); `None`: one launch. `bufs` are qkv, cos, sin, out as for
    /// [`Attention::record`].
    pub fn record_split(
        &self,
        gpu: &Gpu,
        s: &rope::Shape,
        bufs: [&wgpu::Buffer; 4],
        split: Option<(&wgpu::Buffer, usize)>,
    ) -> Vec<Dispatch> {
        let kernel = (&self.kernel, self.tk, "attention");
        self.record_with(gpu, kernel, s, bufs, split)
    }

    /// [`Attention::record_split`] for `kernel` = (a kernel with this one's bindings and
    /// uniform that writes the same partials, its keys per tile, its name for messages): this
    /// kernel, or another (`ops::coop_attention`) that shares the checks and the merge.
    pub(crate) fn record_with(
        &self,
        gpu: &Gpu,
        (kernel, tk, what): (&Kernel, usize, &str),
        s: &rope::Shape,
        [qkv, cos, sin, out]: [&wgpu::Buffer; 4],
        split: Option<(&wgpu::Buffer, usize)>,
    ) -> Vec<Dispatch> {
        let (scratch, splits) = match split {
            Some((p, n)) => (Some(p), n),
            None => (None, 1),
        };
        assert_eq!(s.head_dim, self.head_dim, "{what}: head_dim");
        assert_eq!(
            s.tokens,
            s.prefix + s.hp * s.wp,
            "{what}: tokens = prefix + hp·wp"
        );
        let tiles = s.tokens.div_ceil(tk);
        let splits = splits.clamp(1, tiles.max(1));
        let tps = tiles.div_ceil(splits);
        let d = s.heads * s.head_dim;
        let f = 4u64;
        let rows = (s.batch * s.tokens) as u64;
        let table = (s.hp * s.wp * s.head_dim) as u64 * f;
        assert!(qkv.size() >= rows * 3 * d as u64 * f, "{what}: qkv buffer");
        assert!(out.size() >= rows * d as u64 * f, "{what}: out buffer");
        assert!(
            cos.size() >= table.max(16) && sin.size() >= table.max(16),
            "{what}: rope tables (at least 16 bytes: bound as vec4 arrays)"
        );
        let part = if splits > 1 {
            let p = scratch
                .unwrap_or_else(|| panic!("{what}: split key ranges need a partials buffer"));
            assert!(
                p.size() >= self.scratch_bytes(s, splits),
                "{what}: partials buffer"
            );
            p
        } else {
            &self.no_scratch
        };
        let params = Params {
            b: s.batch as u32,
            n: s.tokens as u32,
            heads: s.heads as u32,
            d: d as u32,
            scale: (self.head_dim as f32).powf(-0.5),
            r1: s.prefix as u32,
            splits: splits as u32,
            tps: tps as u32,
        };
        let grid = [
            s.tokens.div_ceil(QUERIES_PER_GROUP) as u32,
            s.heads as u32,
            (s.batch * splits) as u32,
        ];
        let bufs = [qkv, cos, sin, out, part];
        let mut v = vec![kernel.dispatch(gpu, &params, &bufs, grid)];
        if splits > 1 {
            let tokens = s.batch * s.heads * s.tokens;
            let g = super::grid_1d(tokens, 64);
            v.push(self.merge.dispatch(gpu, &params, &bufs, g));
        }
        v
    }
}

/// Key ranges for `s` with `tk` keys per tile: enough for about [`TARGET_WORKGROUPS`] workgroups
/// of [`QUERIES_PER_GROUP`] queries, each range at least `min_tiles` tiles, at most
/// [`MAX_SPLITS`] (shared by both attention kernels).
pub(crate) fn key_ranges(s: &rope::Shape, tk: usize, min_tiles: usize) -> usize {
    let groups = s.tokens.div_ceil(QUERIES_PER_GROUP) * s.heads * s.batch;
    let by_len = (s.tokens.div_ceil(tk) / min_tiles).max(1);
    TARGET_WORKGROUPS
        .div_ceil(groups.max(1))
        .clamp(1, MAX_SPLITS)
        .min(by_len)
}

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
