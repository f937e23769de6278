//! The student's weights on the GPU, one struct per block of the paper's model, named after the
//! checkpoint's (transformers DINOv3ViTModel) tensors: `embeddings`, `layer.{l}` with its
//! `attention` and `mlp`, the final `norm`, then the heads (`proj`, `nonground`, `preference`).

use crate::gpu::Gpu;
use crate::model::config::ModelConfig;
use crate::model::weights::StudentWeights;
use crate::ops::{rope, Affine, DType, GpuTensor};
use anyhow::Result;

/// `layer.{l}.attention`: q, k, v in one projection, then o_proj after the attention.
pub(super) struct Attention {
    /// [3D, D]: rows q_proj | k_proj | v_proj, and their bias (zeros where the config has none)
    pub(super) qkv: Affine,
    pub(super) o_proj: Affine,
}

/// `layer.{l}.mlp`: up (or gate and up), the activation, down.
pub(super) struct Mlp {
    /// up_proj [I, D], or gate_proj | up_proj [2I, D] for the gated MLP
    pub(super) up: Affine,
    pub(super) down_proj: Affine,
}

/// `layer.{l}`: x += γ₁ ⊙ attention(norm1(x)); x += γ₂ ⊙ mlp(norm2(x)).
pub(super) struct Block {
    pub(super) norm1: Affine,
    pub(super) attention: Attention,
    /// γ₁ [D]
    pub(super) layer_scale1: GpuTensor,
    pub(super) norm2: Affine,
    pub(super) mlp: Mlp,
    /// γ₂ [D]
    pub(super) layer_scale2: GpuTensor,
}

/// `embeddings`: the patch embedding as a GEMM, and the CLS and register tokens.
pub(super) struct Embeddings {
    /// weight [D, C·p·p] (the convolution's kernel as a matrix), bias [D]
    pub(super) patch_embeddings: Affine,
    /// [1 + registers, D]: cls_token, then register_tokens
    pub(super) prefix: GpuTensor,
}

/// RoPE tables of the patch grid ([`rope::tables`]), [hp·wp, head_dim] each.
pub(super) struct Rope {
    pub(super) cos: GpuTensor,
    pub(super) sin: GpuTensor,
}

/// The paper's heads on the pooled tokens: φ = GELU(proj·x), π = σ(nonground·φ), d = preference·φ.
pub(super) struct HeadWeights {
    /// weight [C′, D], bias [C′]
    pub(super) proj: Affine,
    /// weight [3, C′]: nonground, preference, residual (the active site; zeros when none);
    /// bias [4]: b_n, b_p, b_r, 0
    pub(super) heads: Affine,
}

/// Every weight on the GPU, named after the checkpoint's tensors.
pub(super) struct Weights {
    pub(super) embeddings: Embeddings,
    pub(super) layers: Vec<Block>,
    /// the final LayerNorm
    pub(super) norm: Affine,
    pub(super) heads: HeadWeights,
    pub(super) rope: Rope,
}

/// Uploads a student's weights at a GEMM precision (the GEMM weights f32 or f16, the rest f32).
pub(super) struct Uploader<'a> {
    pub(super) gpu: &'a Gpu,
    pub(super) weights: &'a StudentWeights,
    pub(super) gemm: DType,
}

impl Uploader<'_> {
    pub(super) fn tensor(&self, name: &str, data: &[f32], shape: &[usize]) -> Result<GpuTensor> {
        GpuTensor::upload(self.gpu, name, data, shape)
    }

    /// The checkpoint's tensor `name`, f32, as `shape`.
    pub(super) fn named(&self, name: &str, shape: &[usize]) -> Result<GpuTensor> {
        self.tensor(name, &self.weights.get(name).data, shape)
    }

    /// A LayerNorm's (or any f32) weight and bias [len]; the bias zeros when absent.
    pub(super) fn affine(&self, prefix: &str, len: usize) -> Result<Affine> {
        let bias = format!("{prefix}.bias");
        Ok(Affine {
            weight: self.named(&format!("{prefix}.weight"), &[len])?,
            bias: self.tensor(&bias, &self.weights.get_or_zeros(&bias, len), &[len])?,
        })
    }

    /// A GEMM's weight [n, k] at the GEMM precision and its bias [n], each uploaded under its
    /// name.
    pub(super) fn gemm(
        &self,
        weight: (&str, &[f32]),
        bias: (&str, &[f32]),
        (n, k): (usize, usize),
    ) -> Result<Affine> {
        Ok(Affine {
            weight: GpuTensor::upload_as(self.gpu, weight.0, weight.1, &[n, k], self.gemm)?,
            bias: self.tensor(bias.0, bias.1, &[n])?,
        })
    }

    /// The checkpoint's projection `prefix` (weight [n, k], bias [n] or zeros).
    pub(super) fn projection(&self, prefix: &str, nk: (usize, usize)) -> Result<Affine> {
        let (w, b) = (format!("{prefix}.weight"), format!("{prefix}.bias"));
        let bias = self.weights.get_or_zeros(&b, nk.0);
        self.gemm((&w, &self.weights.get(&w).data), (&b, &bias), nk)
    }

    /// Several projections of the same input stacked by rows (q | k | v, gate | up), uploaded
    /// as one GEMM `name`: weight [Σn, k], bias [Σn].
    pub(super) fn stacked(
        &self,
        name: &str,
        prefixes: &[String],
        (n, k): (usize, usize),
    ) -> Result<Affine> {
        let w: Vec<&[f32]> = prefixes
            .iter()
            .map(|p| &self.weights.get(&format!("{p}.weight")).data[..])
            .collect();
        let b: Vec<Vec<f32>> = prefixes
            .iter()
            .map(|p| self.weights.get_or_zeros(&format!("{p}.bias"), n))
            .collect();
        let b: Vec<&[f32]> = b.iter().map(|v| &v[..]).collect();
        let rows = n * prefixes.len();
        let bias = format!("{name}.bias");
        self.gemm((name, &concat(&w)), (&bias, &concat(&b)), (rows, k))
    }

    pub(super) fn block(&self, c: &ModelConfig, l: usize) -> Result<Block> {
        let b = &c.backbone;
        let (d, inter) = (b.hidden_size, b.intermediate_size);
        let n = |s: &str| format!("layer.{l}.{s}");
        let qkv = ["q_proj", "k_proj", "v_proj"].map(|p| n(&format!("attention.{p}")));
        let up = if b.use_gated_mlp {
            let gu = [n("mlp.gate_proj"), n("mlp.up_proj")];
            self.stacked("gate_up", &gu, (inter, d))?
        } else {
            self.projection(&n("mlp.up_proj"), (inter, d))?
        };
        Ok(Block {
            norm1: self.affine(&n("norm1"), d)?,
            attention: Attention {
                qkv: self.stacked("qkv", &qkv, (d, d))?,
                o_proj: self.projection(&n("attention.o_proj"), (d, d))?,
            },
            layer_scale1: self.named(&n("layer_scale1.lambda1"), &[d])?,
            norm2: self.affine(&n("norm2"), d)?,
            mlp: Mlp {
                up,
                down_proj: self.projection(&n("mlp.down_proj"), (d, inter))?,
            },
            layer_scale2: self.named(&n("layer_scale2.lambda1"), &[d])?,
        })
    }

    pub(super) fn weights(&self, c: &ModelConfig) -> Result<Weights> {
        let (g, w, b) = (self.gpu, self.weights, &c.backbone);
        let (d, hd, cp) = (b.hidden_size, b.head_dim(), c.heads.channels);
        let pk = b.num_channels * b.patch_size * b.patch_size;
        let layers = (0..b.num_hidden_layers)
            .map(|l| self.block(c, l))
            .collect::<Result<Vec<_>>>()?;
        let prefix = concat(&[
            &w.get("embeddings.cls_token").data,
            &w.get_or_zeros("embeddings.register_tokens", 0),
        ]);
        let (hp, wp) = c.patch_grid();
        let (cos, sin) = rope::tables(hp, wp, hd, b.rope_theta);
        Ok(Weights {
            embeddings: Embeddings {
                patch_embeddings: self.projection("embeddings.patch_embeddings", (d, pk))?,
                prefix: self.tensor("prefix", &prefix, &[c.prefix_tokens(), d])?,
            },
            layers,
            norm: self.affine("norm", d)?,
            heads: HeadWeights {
                proj: self.projection("proj", (cp, d))?,
                heads: Affine {
                    weight: GpuTensor::storage(g, "head_w", &[3, cp], (3 * cp * 4) as u64)?,
                    bias: GpuTensor::storage(g, "head_b", &[4], 16)?,
                },
            },
            rope: Rope {
                cos: self.tensor("rope.cos", &cos, &[hp * wp, hd])?,
                sin: self.tensor("rope.sin", &sin, &[hp * wp, hd])?,
            },
        })
    }
}

pub(super) fn concat(parts: &[&[f32]]) -> Vec<f32> {
    parts.iter().flat_map(|p| p.iter().copied()).collect()
}
