//! The kernels the student runs, compiled once: the GEMM (portable tiles or cooperative
//! matrices), the attention, and the per-token ops.

use super::blocks::Rope;
use super::{GemmPath, StudentOptions};
use crate::gpu::Gpu;
use crate::model::config::ModelConfig;
use crate::ops::frame::FrameOp;
use crate::ops::linear::{self, Epilogue, GemmArgs};
use crate::ops::{
    attention, coop, coop_attention, embed, glu, heads, layernorm, pool, rope, Dispatch, GpuTensor,
};
use anyhow::Result;

/// The GEMM behind every projection: portable tiles or cooperative matrices.
pub(super) enum GemmKernel {
    Portable(linear::Linear),
    Coop(coop::CoopLinear),
}

impl GemmKernel {
    /// Records one GEMM on tensors (shapes and the weights' element type checked).
    pub(super) fn record(&self, gpu: &Gpu, gemm: GemmArgs) -> Result<Dispatch> {
        match self {
            GemmKernel::Portable(l) => l.record_gemm(gpu, &gemm),
            GemmKernel::Coop(c) => c.record_gemm(gpu, &gemm),
        }
    }
}

/// The attention kernel: portable, or on cooperative matrices where the GEMM is (opt-in).
pub(super) enum AttentionKernel {
    Portable(attention::Attention),
    Coop(coop_attention::CoopAttention),
}

impl AttentionKernel {
    /// The cooperative-matrix kernel when the GEMM runs on cooperative matrices, the head dim is
    /// a multiple of 16 and it builds; the portable kernel otherwise.
    pub(super) fn new(gpu: &Gpu, head_dim: usize, coop_gemm: bool) -> Result<AttentionKernel> {
        if coop_gemm && head_dim.is_multiple_of(16) {
            match coop_attention::CoopAttention::new(gpu, head_dim) {
                Ok(c) => return Ok(AttentionKernel::Coop(c)),
                Err(e) => eprintln!("travpro: portable attention ({e:#})"),
            }
        }
        Ok(AttentionKernel::Portable(attention::Attention::new(
            gpu, head_dim,
        )?))
    }

    pub(super) fn splits_for(&self, s: &rope::Shape) -> usize {
        match self {
            AttentionKernel::Portable(a) => a.splits_for(s),
            AttentionKernel::Coop(a) => a.splits_for(s),
        }
    }

    pub(super) fn scratch_bytes(&self, s: &rope::Shape, splits: usize) -> u64 {
        match self {
            AttentionKernel::Portable(a) => a.scratch_bytes(s, splits),
            AttentionKernel::Coop(a) => a.scratch_bytes(s, splits),
        }
    }

    /// `qkv` [B·N, 3D] → `out` [B·N, D], RoPE from `rope` ([hp·wp, head_dim] each) on the
    /// patch tokens' q and k; an error when a tensor's shape is not `s`'s.
    pub(super) fn record(
        &self,
        gpu: &Gpu,
        s: &rope::Shape,
        (qkv, rope, out): (&GpuTensor, &Rope, &GpuTensor),
        split: Option<(&wgpu::Buffer, usize)>,
    ) -> Result<Vec<Dispatch>> {
        let (rows, d) = (s.batch * s.tokens, s.heads * s.head_dim);
        qkv.expect_shape("attention: qkv", &[rows, 3 * d])?;
        out.expect_shape("attention: out", &[rows, d])?;
        let table = [s.hp * s.wp, s.head_dim];
        rope.cos.expect_shape("attention: rope.cos", &table)?;
        rope.sin.expect_shape("attention: rope.sin", &table)?;
        let bufs = [&qkv.buffer, &rope.cos.buffer, &rope.sin.buffer, &out.buffer];
        match self {
            AttentionKernel::Portable(a) => Ok(a.record_split(gpu, s, bufs, split)),
            AttentionKernel::Coop(a) => Ok(a.record_split(gpu, s, bufs, split)),
        }
    }
}

pub(super) struct Kernels {
    pub(super) linear: GemmKernel,
    pub(super) layernorm: layernorm::LayerNorm,
    pub(super) embed: embed::Embed,
    pub(super) attention: AttentionKernel,
    pub(super) glu: Option<glu::Glu>,
    pub(super) pool: pool::Pool,
    pub(super) heads: heads::Heads,
    pub(super) frame: FrameOp,
}

impl Kernels {
    /// Compiles every kernel the student runs (`coop`: the GEMM on cooperative matrices), and
    /// every portable GEMM pipeline the plans will use (start-up, pipeline cache).
    pub(super) fn new(
        gpu: &Gpu,
        c: &ModelConfig,
        options: StudentOptions,
        coop: bool,
    ) -> Result<Kernels> {
        let (precision, b) = (options.precision, &c.backbone);
        let act = b.activation()?;
        let linear = match coop {
            true => {
                precision.check(gpu)?;
                match coop::CoopLinear::new(gpu) {
                    Ok(c) => GemmKernel::Coop(c),
                    // Auto: whatever keeps the coop kernel from building falls back
                    Err(_) if options.gemm == GemmPath::Auto => GemmKernel::Portable(
                        linear::Linear::with_config(gpu, precision, options.tile)?,
                    ),
                    Err(e) => return Err(e),
                }
            }
            false => {
                GemmKernel::Portable(linear::Linear::with_config(gpu, precision, options.tile)?)
            }
        };
        // the cooperative-matrix attention only where the GEMM resolved to cooperative matrices
        let coop_gemm = matches!(linear, GemmKernel::Coop(_));
        let kernels = Kernels {
            linear,
            layernorm: layernorm::LayerNorm::new(gpu)?,
            embed: embed::Embed::new(gpu)?,
            attention: AttentionKernel::new(gpu, b.head_dim(), coop_gemm)?,
            glu: if b.use_gated_mlp {
                Some(glu::Glu::new(gpu, act)?)
            } else {
                None
            },
            pool: pool::Pool::new(gpu)?,
            heads: heads::Heads::new(gpu)?,
            frame: FrameOp::new(gpu)?,
        };
        if let GemmKernel::Portable(l) = &kernels.linear {
            let (d, inter) = (b.hidden_size, b.intermediate_size);
            let (cp, pk) = (
                c.heads.channels,
                b.num_channels * b.patch_size * b.patch_size,
            );
            let up = if b.use_gated_mlp {
                (Epilogue::Bias, 2 * inter)
            } else {
                (up_epilogue(act), inter)
            };
            for (epi, n, k) in [
                (Epilogue::Bias, d, pk),
                (Epilogue::Bias, 3 * d, d),
                (Epilogue::Residual, d, d),
                (up.0, up.1, d),
                (Epilogue::Residual, d, inter),
                (Epilogue::Gelu, cp, d),
            ] {
                l.prepare(gpu, epi, n, k)?;
            }
        }
        Ok(kernels)
    }
}

/// The up projection's fused activation (the plain MLP: up → act → down).
pub(super) fn up_epilogue(act: glu::Act) -> Epilogue {
    match act {
        glu::Act::Gelu => Epilogue::Gelu,
        glu::Act::Silu => Epilogue::Silu,
    }
}
