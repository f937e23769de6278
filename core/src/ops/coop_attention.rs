//! Flash attention on cooperative matrices (tensor cores; `wgpu_cooperative_matrix`): the
//! interface and semantics of [`Attention::record_split`] (fused RoPE on the patch tokens' q and
//! k, split key ranges whose partials the portable kernel's `merge` combines) with f16 operands
//! and f32 accumulation. Kernel: `shaders/attention_coop.wgsl` (64 queries × one head × one image
//! per workgroup, four subgroups of 16 queries, key tiles of 16, Q kept in registers as
//! HD/16 A matrices, S and O through workgroup memory).
//!
//! q (RoPE applied, times the scale), k (RoPE applied), v and the softmax weights are rounded to
//! f16, so |x| must stay below 65504; [`cpu_f16`] is the matching reference.

use super::attention::Attention;
use super::attention::Params;
use super::{rope, Access, Dispatch, Kernel, KernelSource};
use crate::gpu::Gpu;
use anyhow::{bail, Result};

const SRC: &str = include_str!("../../shaders/attention_coop.wgsl");
/// keys per tile (one 16×16 matrix); 64 queries per workgroup, as the portable kernel
const TK: usize = 16;
/// the portable kernel's 4 tiles of 32 keys per range, in tiles of 16
const MIN_TILES_PER_SPLIT: usize = 8;

/// Workgroup memory the kernel declares for `head_dim`: KVs (32 × (HD + 8) f16), Ss (64 × 20
/// f32), Ps (64 × 24 f16), Os (64 × (HD + 4) f32) = 320·HD + 9728 bytes (30 208 at 64, 35 328 at
/// 80; 112 is the largest head dim within NVIDIA's 48 KiB).
pub fn workgroup_bytes(head_dim: usize) -> u32 {
    let hd = head_dim as u32;
    32 * (hd + 8) * 2 + 64 * 20 * 4 + 64 * 24 * 2 + 64 * (hd + 4) * 4
}

/// The kernel for one head dim (a multiple of 16) and workgroup size. `emulated`: the matrix
/// steps as scalar loops (see [`CoopAttention::emulated`]). The matrix steps over the head dim
/// are unrolled into the defines `QDECL`, `QLOAD` and `QK` (one cooperative matrix per 16 dims:
/// WGSL has no arrays of them).
pub fn source(head_dim: usize, workgroup: u32, emulated: bool) -> KernelSource {
    let blocks = head_dim / 16;
    let (mut decl, mut load, mut qk) = (String::new(), String::new(), String::new());
    for i in 0..blocks {
        decl += &format!("    var qa{i} = coop_mat16x16<f16, A>();\n");
        load += &format!(
            "            qa{i} = coopLoadT<coop_mat16x16<f16, A>>(&KVs[qb + {}u], KS);\n",
            16 * i
        );
        // B = Kᵀ (dims × keys): K [keys][dims] read column-major
        qk += &format!(
            "            s = coopMultiplyAdd(qa{i}, coopLoad<coop_mat16x16<f16, B>>(&KVs[{}u], KS), s);\n",
            16 * i
        );
    }
    let access = [
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
        Access::ReadWrite,
    ];
    let mut src = KernelSource::new::<Params>("attention_coop", SRC, "main", &access)
        .trusted()
        .either("emul", "coop", emulated)
        .define("HD", head_dim)
        .define("WG", workgroup);
    if !emulated {
        src = src
            .define("QDECL", decl.trim_end())
            .define("QLOAD", load.trim_end())
            .define("QK", qk.trim_end());
    }
    src
}

/// The complete module as the device receives it (directives, shared math, kernel): for
/// validating the WGSL without a device that can run it.
pub fn full_wgsl(head_dim: usize, workgroup: u32, emulated: bool) -> String {
    source(head_dim, workgroup, emulated)
        .full_wgsl()
        .unwrap_or_else(|e| panic!("{e:#}"))
}

/// The cooperative-matrix attention kernel for one head dim, with the portable kernel's merge.
pub struct CoopAttention {
    kernel: Kernel,
    /// the portable kernel: its checks, partials and `merge` entry point
    portable: Attention,
    workgroup: u32,
}

impl CoopAttention {
    /// Builds the kernel; an error (not a panic) where the device was not opened with
    /// cooperative matrices ([`Gpu::coop_matrix`]), `SHADER_F16` and `SUBGROUP`, where
    /// `head_dim` is not a multiple of 16, or where the adapter lacks the workgroup memory
    /// ([`workgroup_bytes`]).
    pub fn new(gpu: &Gpu, head_dim: usize) -> Result<CoopAttention> {
        if !gpu.coop_matrix() {
            bail!(
                "cooperative-matrix attention: adapter {:?} offers no 16×16×16 f16×f16→f32 \
                 cooperative matrix (or TRAVPRO_COOP_MATRIX=0)",
                gpu.info.name
            );
        }
        let sg = gpu.info.subgroup_max_size;
        if sg == 0 {
            bail!("cooperative-matrix attention: the adapter reports no subgroup size");
        }
        if 4 * sg < 64 {
            // the softmax runs one invocation per query row: 64 rows need 64 invocations
            bail!(
                "cooperative-matrix attention: subgroups of at most {sg} give workgroups under \
                 64 invocations"
            );
        }
        CoopAttention::build(gpu, head_dim, 4 * sg, false)
    }

    /// The same kernel with the matrix steps (Q into registers, S = Q·Kᵀ, O += P·V) replaced by
    /// scalar loops over the same workgroup memory: for testing the staging, RoPE, the online
    /// softmax, the rescaling and the partials on any adapter with `SHADER_F16` and `SUBGROUP`.
    /// Not a fast path.
    pub fn emulated(gpu: &Gpu, head_dim: usize) -> Result<CoopAttention> {
        CoopAttention::build(gpu, head_dim, 64, true)
    }

    fn build(gpu: &Gpu, head_dim: usize, workgroup: u32, emulated: bool) -> Result<CoopAttention> {
        if head_dim == 0 || !head_dim.is_multiple_of(16) || head_dim > 512 {
            bail!(
                "cooperative-matrix attention: head_dim {head_dim} is not a multiple of 16 in \
                 16..=512"
            );
        }
        let need = wgpu::Features::SHADER_F16 | wgpu::Features::SUBGROUP;
        if !gpu.device.features().contains(need) {
            bail!("cooperative-matrix attention: the device lacks SHADER_F16 or SUBGROUP");
        }
        let bytes = workgroup_bytes(head_dim);
        if gpu.limits.max_compute_workgroup_storage_size < bytes {
            bail!(
                "cooperative-matrix attention: head_dim {head_dim} needs {bytes} bytes of \
                 workgroup memory, the adapter has {}",
                gpu.limits.max_compute_workgroup_storage_size
            );
        }
        if workgroup > gpu.limits.max_compute_invocations_per_workgroup {
            bail!(
                "cooperative-matrix attention: {workgroup} invocations per workgroup not allowed"
            );
        }
        let kernel = source(head_dim, workgroup, emulated).compile(gpu)?;
        Ok(CoopAttention {
            kernel,
            portable: Attention::new(gpu, head_dim)?,
            workgroup,
        })
    }

    /// Invocations per workgroup (4 × the adapter's largest subgroup size; 64 emulated).
    pub fn workgroup_size(&self) -> u32 {
        self.workgroup
    }

    /// Keys per tile (16).
    pub fn key_tile(&self) -> usize {
        TK
    }

    /// How many key ranges `record_split` uses for shape `s`: enough for about 528 workgroups,
    /// each range at least 8 tiles of 16 keys (the portable kernel's 4 tiles of 32, scaled).
    pub fn splits_for(&self, s: &rope::Shape) -> usize {
        super::attention::key_ranges(s, TK, MIN_TILES_PER_SPLIT)
    }

    /// Bytes of the partials buffer for `splits` key ranges (0 for one range): the portable
    /// kernel's layout [B, heads, N, splits, HD + 2].
    pub fn scratch_bytes(&self, s: &rope::Shape, splits: usize) -> u64 {
        self.portable.scratch_bytes(s, splits)
    }

    /// As [`Attention::record_split`]: `splits` key ranges (1: one launch; more: the partial
    /// launch then the portable kernel's merge, `scratch` holding
    /// [`CoopAttention::scratch_bytes`]). Panics when the shape does not add up or a buffer is
    /// too small (the kernel has no bounds checks).
    pub fn record_split(
        &self,
        gpu: &Gpu,
        s: &rope::Shape,
        bufs: [&wgpu::Buffer; 4],
        split: Option<(&wgpu::Buffer, usize)>,
    ) -> Vec<Dispatch> {
        let kernel = (&self.kernel, TK, "coop attention");
        self.portable.record_with(gpu, kernel, s, bufs, split)
    }
}

/// CPU reference for the kernel's roundings: RoPE ([`rope::cpu`]) on `qkv`, then q·scale, k and
/// v rounded to f16 (q divided by the scale again), then [`attention::cpu`](super::attention::cpu)
/// (f64). The kernel also rounds the softmax weights to f16 (normalised by their rounded sum), so
/// it differs from this by at most about 2·2⁻¹¹·max|v| plus f32 accumulation.
pub fn cpu_f16(s: &rope::Shape, qkv: &[f32], cos: &[f32], sin: &[f32]) -> Vec<f32> {
    let mut x = qkv.to_vec();
    rope::cpu(s, cos, sin, &mut x);
    let d = s.heads * s.head_dim;
    let scale = (s.head_dim as f32).powf(-0.5);
    let h = |v: f32| half::f16::from_f32(v.clamp(-65504.0, 65504.0)).to_f32();
    for row in x.chunks_mut(3 * d) {
        for (i, v) in row.iter_mut().enumerate() {
            *v = if i < d { h(*v * scale) / scale } else { h(*v) };
        }
    }
    super::attention::cpu(&x, s.batch, s.tokens, s.heads, s.head_dim)
}
