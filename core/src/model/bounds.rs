//! Bounds on every size a model file states. The CPU-side sizing of a student's GPU buffers,
//! which needs a [`super::config::ModelConfig`] (whose validation uses these bounds), is
//! [`super::sizes`].
//!
//! Every size, count and shape read from a file is checked against a bound here before it
//! reaches an allocation, a loop or a slice (the guide's Bounds page, docs/src/reference/bounds.md, lists them). The bounds are wide
//! enough for every DINOv3 ViT (ViT-7B: hidden 4096, 40 layers, 32 heads, intermediate 8192) and
//! small enough that the products of [`super::sizes`] cannot overflow a `u64`.

use anyhow::{bail, Result};

/// hidden_size (D)
pub const MAX_HIDDEN: usize = 8192;
/// num_hidden_layers
pub const MAX_LAYERS: usize = 256;
/// num_attention_heads
pub const MAX_HEADS: usize = 256;
/// intermediate_size
pub const MAX_INTERMEDIATE: usize = 65536;
/// patch_size
pub const MAX_PATCH: usize = 64;
/// num_register_tokens
pub const MAX_REGISTERS: usize = 64;
/// heads metadata image_h, image_w
pub const MAX_IMAGE_SIDE: usize = 4096;
/// grid_h ≤ this × image_h / patch_size (and likewise for w): pooling windows may overlap
pub const GRID_PER_PATCH: usize = 4;
/// C′, the projection width
pub const MAX_PROJ: usize = 8192;
/// LoRA r (and every rank_pattern value)
pub const MAX_LORA_RANK: usize = 4096;
/// prototype bank K (files `teacher` reads and banks `bank` builds: one bound; labels travel
/// as f32, exact to 2²⁴, far above it)
pub const MAX_BANK_K: usize = 65_536;
/// prototype bank C and a token file's C
pub const MAX_TOKEN_C: usize = 65536;
/// dimensions of a `.npy` header's shape
pub const MAX_NPY_DIMS: usize = 8;

/// `value` within `lo..=hi`, or an error naming the field and the bound.
pub fn check_range(field: &str, value: usize, lo: usize, hi: usize) -> Result<()> {
    if value < lo || value > hi {
        bail!("{field} = {value} is outside travpro's bound {lo}..={hi}");
    }
    Ok(())
}

/// The product of `dims`, or an error naming `what` when it overflows.
pub fn checked_product(what: &str, dims: &[usize]) -> Result<usize> {
    dims.iter().try_fold(1usize, |a, &d| {
        a.checked_mul(d)
            .ok_or_else(|| anyhow::anyhow!("{what}: shape {dims:?} overflows"))
    })
}
