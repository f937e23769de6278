//! A batch's plan: its activation tensors and every launch recorded once, in the paper's order:
//! [`Student::record_embed`], one [`Student::record_block`] per layer, [`Student::record_heads`].

use super::blocks::Block;
use super::kernels::up_epilogue;
use super::Student;
use crate::ops::linear::{Epilogue, GemmArgs, Scatter};
use crate::ops::{embed, pool, rope, Cost, DType, Dispatch, Family, GpuTensor};
use anyhow::Result;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

/// One batch's activations (rows = batch · tokens, or batch · output cells).
pub(super) struct Activations {
    /// normalized images [B, 3, H, W]
    pub(super) image: GpuTensor,
    /// [B·patches, C·p·p]
    pub(super) patches: GpuTensor,
    /// the residual stream [B·N, D]: CLS, registers, patches row-major, per image
    pub(super) x: GpuTensor,
    /// LayerNorm's output [B·N, D]
    pub(super) xn: GpuTensor,
    /// [B·N, 3D]
    pub(super) qkv: GpuTensor,
    /// attention's output [B·N, D]
    pub(super) att: GpuTensor,
    /// the MLP's hidden activation [B·N, I]
    pub(super) hidden: GpuTensor,
    /// the gated MLP's gate | up [B·N, 2I]
    pub(super) gate_up: Option<GpuTensor>,
    /// patch tokens pooled to the output grid [B·cells, D]
    pub(super) pooled: GpuTensor,
    /// φ [B·cells, C′]
    pub(super) phi: GpuTensor,
    /// π [B·cells]
    pub(super) pi: GpuTensor,
    /// d [B·cells]
    pub(super) d: GpuTensor,
    /// the split-key attention's partials, when the key range is split
    pub(super) partials: Option<wgpu::Buffer>,
}

/// What each launch of a batch's plan needs: sizes, the attention's split, the cost units.
pub(super) struct Batch {
    pub(super) size: usize,
    /// token rows, batch · tokens
    pub(super) m: usize,
    /// output cells, batch · grid_h · grid_w
    pub(super) cells: usize,
    pub(super) rope: rope::Shape,
    /// key ranges of the attention (1: not split)
    pub(super) splits: usize,
    /// bytes per weight element, for the counted memory traffic
    pub(super) wb: usize,
}

impl Batch {
    pub(super) fn ln_cost(&self, d: usize) -> Cost {
        Cost::pass(self.m * d, 8.0)
    }
}

/// Activation buffers and the recorded dispatches for one batch size.
pub(super) struct Plan {
    pub(super) acts: Activations,
    pub(super) readback: wgpu::Buffer,
    pub(super) dispatches: Vec<Dispatch>,
    /// raw frames' bytes and one frame launch per image (grown only for a bigger batch of bytes)
    pub(super) staging: Option<Staging>,
    /// submitted, not yet read back
    pub(super) busy: bool,
}

impl Plan {
    /// Every launch of a batch in order: the frame launches (when frames were staged), then the
    /// model's.
    pub(super) fn launches(&self) -> impl Iterator<Item = &Dispatch> {
        let staged = self.staging.iter().flat_map(|s| s.dispatches.iter());
        staged.chain(self.dispatches.iter())
    }
}

pub(super) struct Staging {
    pub(super) buf: wgpu::Buffer,
    pub(super) bytes: usize,
    pub(super) dispatches: Vec<Dispatch>,
    /// unified memory: `buf` is mapped for writing (set by the map callback)
    pub(super) mapped: Arc<AtomicBool>,
    /// unified memory: a `map_async` for writing was asked and has not completed yet
    pub(super) map_requested: bool,
}

impl Student {
    /// A batch's activation tensors, each the size Student::new checked (checked arithmetic).
    fn activations(&self, batch: usize, partials: Option<wgpu::Buffer>) -> Result<Activations> {
        let (g, c) = (&self.gpu, &self.config);
        let b = &c.backbone;
        let (d, inter) = (b.hidden_size, b.intermediate_size);
        let (m, cells, np) = (
            batch * c.tokens(),
            batch * c.cells(),
            c.patch_grid().0 * c.patch_grid().1,
        );
        let sz = crate::model::sizes::plan_sizes(c, batch, 4)?;
        let t =
            |name: &str, shape: &[usize]| GpuTensor::storage(g, name, shape, sz.activation(name));
        let (h, w, ch, p) = (
            c.heads.image_h,
            c.heads.image_w,
            b.num_channels,
            b.patch_size,
        );
        Ok(Activations {
            image: t("image", &[batch, ch, h, w])?,
            patches: t("patches", &[batch * np, ch * p * p])?,
            x: t("x", &[m, d])?,
            xn: t("xn", &[m, d])?,
            qkv: t("qkv", &[m, 3 * d])?,
            att: t("att", &[m, d])?,
            hidden: t("mlp", &[m, inter])?,
            gate_up: match b.use_gated_mlp {
                true => Some(t("gate_up", &[m, 2 * inter])?),
                false => None,
            },
            pooled: t("pooled", &[cells, d])?,
            phi: t("phi", &[cells, c.heads.channels])?,
            pi: t("pi", &[cells])?,
            d: t("d", &[cells])?,
            partials,
        })
    }

    /// The attention's key ranges for `rs` (batch 1 gives too few workgroups for a big GPU:
    /// split the key range, as far as the partials fit one binding) and their partials buffer.
    fn attention_split(&self, rs: &rope::Shape) -> Result<(usize, Option<wgpu::Buffer>)> {
        let (a, g) = (&self.kernels.attention, &self.gpu);
        let mut splits = a.splits_for(rs);
        while splits > 1 && a.scratch_bytes(rs, splits) > g.max_binding() {
            splits -= 1;
        }
        let partials = match a.scratch_bytes(rs, splits) {
            0 => None,
            bytes => Some(g.storage("attention.partials", bytes)?),
        };
        Ok((splits, partials))
    }

    pub(super) fn build_plan(&self, batch: usize) -> Result<Plan> {
        let c = &self.config;
        let b = &c.backbone;
        let (hp, wp) = c.patch_grid();
        let rope = rope::Shape {
            batch,
            tokens: c.tokens(),
            prefix: c.prefix_tokens(),
            hp,
            wp,
            heads: b.num_attention_heads,
            head_dim: b.head_dim(),
        };
        let (splits, partials) = self.attention_split(&rope)?;
        let bt = Batch {
            size: batch,
            m: batch * c.tokens(),
            cells: batch * c.cells(),
            rope,
            splits,
            wb: DType::from(self.precision).size(),
        };
        let acts = self.activations(batch, partials)?;
        let sz = crate::model::sizes::plan_sizes(c, batch, 4)?;
        let readback = self.gpu.readback("readback", sz.activation("readback"));
        let mut ds = Vec::new();
        self.record_embed(&acts, &bt, &mut ds)?;
        for block in &self.w.layers {
            self.record_block(block, &acts, &bt, &mut ds)?;
        }
        self.record_heads(&acts, &bt, &mut ds)?;
        Ok(Plan {
            acts,
            readback,
            dispatches: ds,
            staging: None,
            busy: false,
        })
    }

    /// Tokens [CLS, registers…, patches row-major] per image into x: patchify, the patch
    /// embedding GEMM scattered behind each image's prefix rows, then the prefix tokens.
    fn record_embed(&self, a: &Activations, bt: &Batch, ds: &mut Vec<Dispatch>) -> Result<()> {
        let (g, k, c) = (&self.gpu, &self.kernels, &self.config);
        let b = &c.backbone;
        let (batch, d, p) = (bt.size, b.hidden_size, b.patch_size);
        let (n, r1, np) = (bt.rope.tokens, bt.rope.prefix, bt.rope.hp * bt.rope.wp);
        let pk = b.num_channels * p * p;
        let f_pe = Family::PatchEmbed;
        let es = embed::Shape {
            batch,
            channels: b.num_channels,
            height: c.heads.image_h,
            width: c.heads.image_w,
            patch: p,
            prefix: r1,
            hidden: d,
        };
        let pixels = batch * np * pk;
        ds.push(
            k.embed
                .record_patchify(g, &es, &a.image, &a.patches)
                .tagged(f_pe, Cost::pass(pixels, 0.0)),
        );
        let into_seq = Scatter {
            rows_per_group: np,
            group_stride: n,
            group_offset: r1,
        };
        let patch = GemmArgs {
            epi: Epilogue::Bias,
            x: &a.patches,
            affine: &self.w.embeddings.patch_embeddings,
            gamma: None,
            y: &a.x,
            scatter: into_seq,
        };
        let cost = Cost::gemm(batch * np, d, pk, bt.wb, false);
        ds.push(k.linear.record(g, patch)?.tagged(f_pe, cost));
        ds.push(
            k.embed
                .record_prefix(g, &es, &self.w.embeddings.prefix, &a.x)
                .tagged(f_pe, Cost::pass(batch * r1 * d, 0.0)),
        );
        Ok(())
    }

    /// One transformer layer on x: x += γ₁ ⊙ o_proj(attn(norm1 x)); x += γ₂ ⊙ mlp(norm2 x).
    fn record_block(
        &self,
        block: &Block,
        a: &Activations,
        bt: &Batch,
        ds: &mut Vec<Dispatch>,
    ) -> Result<()> {
        let (g, k) = (&self.gpu, &self.kernels);
        let (d, eps) = (
            self.config.backbone.hidden_size,
            self.config.backbone.layer_norm_eps as f32,
        );
        ds.push(
            k.layernorm
                .record(g, &a.x, &block.norm1, &a.xn, eps)
                .tagged(Family::LayerNorm, bt.ln_cost(d)),
        );
        self.record_attention(block, a, bt, ds)?;
        ds.push(
            k.layernorm
                .record(g, &a.x, &block.norm2, &a.xn, eps)
                .tagged(Family::LayerNorm, bt.ln_cost(d)),
        );
        self.record_mlp(block, a, bt, ds)
    }

    /// x += γ₁ ⊙ o_proj(attention(qkv(xn))), RoPE on the patch tokens' q and k inside the
    /// attention kernel.
    fn record_attention(
        &self,
        block: &Block,
        a: &Activations,
        bt: &Batch,
        ds: &mut Vec<Dispatch>,
    ) -> Result<()> {
        let (g, k) = (&self.gpu, &self.kernels);
        let (m, s, d) = (bt.m, &bt.rope, self.config.backbone.hidden_size);
        let all = Scatter::contiguous(m);
        let qkv = GemmArgs {
            epi: Epilogue::Bias,
            x: &a.xn,
            affine: &block.attention.qkv,
            gamma: None,
            y: &a.qkv,
            scatter: all,
        };
        let cost = Cost::gemm(m, 3 * d, d, bt.wb, false);
        ds.push(k.linear.record(g, qkv)?.tagged(Family::Qkv, cost));
        let att_cost = Cost {
            flops: 4.0 * (s.batch * s.heads * s.tokens * s.tokens * s.head_dim) as f64,
            bytes: 4.0 * (m * 4 * d) as f64,
        };
        let partial_len = (k.attention.scratch_bytes(s, bt.splits) / 4) as usize;
        let split = a.partials.as_ref().map(|p| (p, bt.splits));
        let io = (&a.qkv, &self.w.rope, &a.att);
        for (i, l) in k.attention.record(g, s, io, split)?.into_iter().enumerate() {
            // the partial launch carries the work; the merge reads and writes the partials
            let cost = if i == 0 {
                att_cost
            } else {
                Cost::pass(partial_len, 4.0)
            };
            ds.push(l.tagged(Family::Attention, cost));
        }
        let o = GemmArgs {
            epi: Epilogue::Residual,
            x: &a.att,
            affine: &block.attention.o_proj,
            gamma: Some(&block.layer_scale1),
            y: &a.x,
            scatter: all,
        };
        let cost = Cost::gemm(m, d, d, bt.wb, true);
        ds.push(k.linear.record(g, o)?.tagged(Family::OutProj, cost));
        Ok(())
    }

    /// x += γ₂ ⊙ down(act(up(xn))), or down(act(gate)·up) for the gated MLP.
    fn record_mlp(
        &self,
        block: &Block,
        a: &Activations,
        bt: &Batch,
        ds: &mut Vec<Dispatch>,
    ) -> Result<()> {
        let (g, k, b) = (&self.gpu, &self.kernels, &self.config.backbone);
        let (m, d, inter) = (bt.m, b.hidden_size, b.intermediate_size);
        let all = Scatter::contiguous(m);
        let mlp_width = if b.use_gated_mlp { 2 * inter } else { inter };
        let up_cost = Cost::gemm(m, mlp_width, d, bt.wb, false);
        let gated = k.glu.as_ref().zip(a.gate_up.as_ref());
        let (epi, y) = match gated {
            Some((_, gu)) => (Epilogue::Bias, gu),
            None => (up_epilogue(b.activation()?), &a.hidden),
        };
        let up = GemmArgs {
            epi,
            x: &a.xn,
            affine: &block.mlp.up,
            gamma: None,
            y,
            scatter: all,
        };
        ds.push(k.linear.record(g, up)?.tagged(Family::Mlp, up_cost));
        if let Some((glu, gu)) = gated {
            ds.push(
                glu.record(g, gu, &a.hidden)
                    .tagged(Family::Mlp, Cost::pass(m * inter, 6.0)),
            );
        }
        let down = GemmArgs {
            epi: Epilogue::Residual,
            x: &a.hidden,
            affine: &block.mlp.down_proj,
            gamma: Some(&block.layer_scale2),
            y: &a.x,
            scatter: all,
        };
        let cost = Cost::gemm(m, d, inter, bt.wb, true);
        ds.push(k.linear.record(g, down)?.tagged(Family::Mlp, cost));
        Ok(())
    }

    /// The final LayerNorm, patch tokens pooled to the grid, φ = GELU(proj), then π and d.
    fn record_heads(&self, a: &Activations, bt: &Batch, ds: &mut Vec<Dispatch>) -> Result<()> {
        let (g, k, c) = (&self.gpu, &self.kernels, &self.config);
        let b = &c.backbone;
        let (d, cp, cells, s) = (b.hidden_size, c.heads.channels, bt.cells, &bt.rope);
        let f_h = Family::Heads;
        ds.push(
            k.layernorm
                .record(g, &a.x, &self.w.norm, &a.xn, b.layer_norm_eps as f32)
                .tagged(Family::LayerNorm, bt.ln_cost(d)),
        );
        let ps = pool::Shape {
            batch: bt.size,
            tokens: s.tokens,
            prefix: s.prefix,
            hp: s.hp,
            wp: s.wp,
            gh: c.heads.grid_h,
            gw: c.heads.grid_w,
            d,
        };
        ds.push(
            k.pool
                .record(g, &ps, &a.xn, &a.pooled)
                .tagged(f_h, Cost::pass(bt.size * s.hp * s.wp * d, 1.0)),
        );
        let proj = GemmArgs {
            epi: Epilogue::Gelu,
            x: &a.pooled,
            affine: &self.w.heads.proj,
            gamma: None,
            y: &a.phi,
            scatter: Scatter::contiguous(cells),
        };
        let cost = Cost::gemm(cells, cp, d, bt.wb, false);
        ds.push(k.linear.record(g, proj)?.tagged(f_h, cost));
        ds.push(
            k.heads
                .record(g, &a.phi, &self.w.heads.heads, &a.pi, &a.d)
                .tagged(f_h, Cost::pass(cells * cp, 6.0)),
        );
        Ok(())
    }
}
