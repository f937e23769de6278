//! The CPU-side sizing of a student's GPU buffers. [`plan_sizes`] derives the bytes of every
//! buffer a batch needs from the configuration alone; [`crate::model::Student`] sizes its buffers
//! with it and refuses, before any upload, a model one of whose buffers cannot be bound on the
//! adapter ([`check_fits`]). The bounds of [`super::bounds`] keep every product below a `u64`.

use super::config::ModelConfig;
use anyhow::{bail, Result};

/// Bytes of every GPU buffer of a student: its weights (at `weight_bytes` per GEMM-weight
/// element: 4 for f32, 2 for f16) and the activations of a batch of `batch`.
#[derive(Clone, Debug, PartialEq)]
pub struct PlanSizes {
    pub weights: Vec<(&'static str, u64)>,
    pub activations: Vec<(&'static str, u64)>,
}

impl PlanSizes {
    /// Bytes of the largest activation buffer.
    pub fn largest_activation(&self) -> u64 {
        self.activations.iter().map(|a| a.1).max().unwrap_or(0)
    }
    /// One activation buffer's bytes by name (0 when the plan has no such buffer).
    pub fn activation(&self, name: &str) -> u64 {
        self.activations
            .iter()
            .find(|a| a.0 == name)
            .map_or(0, |a| a.1)
    }
}

/// Buffer sizes for `c` (which must pass [`ModelConfig::validate`]) and a batch of `batch`,
/// in checked arithmetic. Not listed, because each is sized to fit rather than checked: the
/// attention kernel's split-key scratch (`attention.partials`: the split count is lowered until
/// it fits one binding, none at one split), the frame staging buffer (at most
/// `Student::max_frame_bytes`; larger frames are shrunk on the CPU first) and the site-head
/// rows (3·C′ + 4 floats, below `phi`'s C′ per cell).
pub fn plan_sizes(c: &ModelConfig, batch: usize, weight_bytes: u64) -> Result<PlanSizes> {
    let b = &c.backbone;
    let mul = |what: &'static str, parts: &[u64]| -> Result<(&'static str, u64)> {
        parts
            .iter()
            .try_fold(1u64, |a, &p| a.checked_mul(p))
            .map(|v| (what, v))
            .ok_or_else(|| anyhow::anyhow!("buffer {what}: size overflows (batch {batch})"))
    };
    let u = |v: usize| v as u64;
    let (d, inter, p, ch) = (
        u(b.hidden_size),
        u(b.intermediate_size),
        u(b.patch_size),
        u(b.num_channels),
    );
    let (hp, wp) = c.patch_grid();
    let (np, n) = (u(hp) * u(wp), u(c.tokens()));
    let bt = u(batch);
    let cells = u(c.heads.grid_h) * u(c.heads.grid_w);
    let cp = u(c.heads.channels);
    let hd = u(b.head_dim());
    let mlp = if b.use_gated_mlp { 2 } else { 1 } * inter;
    let f = 4u64;
    let weights = vec![
        mul("patch_embeddings.weight", &[d, ch * p * p, weight_bytes])?,
        mul("qkv.weight", &[3 * d, d, weight_bytes])?,
        mul("o_proj.weight", &[d, d, weight_bytes])?,
        mul("up_proj.weight", &[mlp, d, weight_bytes])?,
        mul("down_proj.weight", &[d, inter, weight_bytes])?,
        mul("proj.weight", &[cp, d, weight_bytes])?,
        mul("rope.cos", &[np, hd, f])?,
        mul("rope.sin", &[np, hd, f])?,
    ];
    let mut activations = vec![
        mul(
            "image",
            &[bt, ch, u(c.heads.image_h), u(c.heads.image_w), f],
        )?,
        mul("patches", &[bt, np, ch * p * p, f])?,
        mul("x", &[bt, n, d, f])?,
        mul("xn", &[bt, n, d, f])?,
        mul("qkv", &[bt, n, 3 * d, f])?,
        mul("att", &[bt, n, d, f])?,
        mul("mlp", &[bt, n, inter, f])?,
        mul("pooled", &[bt, cells, d, f])?,
        mul("phi", &[bt, cells, cp, f])?,
        mul("pi", &[bt, cells, f])?,
        mul("d", &[bt, cells, f])?,
        mul("readback", &[bt, cells, 2 + cp, f])?,
    ];
    if b.use_gated_mlp {
        activations.push(mul("gate_up", &[bt, n, 2 * inter, f])?);
    }
    Ok(PlanSizes {
        weights,
        activations,
    })
}

/// Refuses a model one of whose buffers (weights, or a batch of one's activations) is larger
/// than one storage binding of the adapter (`max_binding` bytes), naming the buffer.
pub fn check_fits(c: &ModelConfig, weight_bytes: u64, max_binding: u64) -> Result<()> {
    let s = plan_sizes(c, 1, weight_bytes)?;
    for (what, kind) in [(&s.weights, "weight"), (&s.activations, "activation")] {
        for (name, bytes) in what {
            if *bytes > max_binding {
                bail!(
                    "the model cannot run on this adapter: its {kind} buffer {name} needs {bytes} \
                     bytes for one image, more than one storage binding ({max_binding} bytes, \
                     max_storage_buffer_binding_size)"
                );
            }
        }
    }
    Ok(())
}
