//! `--input-size HxW`: the student at another resolution than its training one. DINOv3's RoPE takes
//! any patch grid and the output grid stays, so only the model's input (and with it the patch grid
//! that the pooling windows divide into the output grid) changes: the knob that trades resolution
//! for rate on small GPUs.

use super::StudentWeights;
use anyhow::{anyhow, bail, Result};

/// The largest side accepted (32 768 patch tokens a side at patch 16 would not fit any GPU plan
/// long before this bound matters; it keeps the arithmetic far from overflow).
pub const MAX_INPUT_SIDE: usize = 8192;

/// A model input size, height × width in pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct InputSize {
    pub h: usize,
    pub w: usize,
}

impl std::str::FromStr for InputSize {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<InputSize> {
        let bad = || anyhow!("input size {s:?}: expected HxW in pixels, e.g. 384x384");
        let (h, w) = s.split_once(['x', 'X', '×']).ok_or_else(bad)?;
        let (h, w) = (
            h.trim().parse().map_err(|_| bad())?,
            w.trim().parse().map_err(|_| bad())?,
        );
        Ok(InputSize { h, w })
    }
}

impl std::fmt::Display for InputSize {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{}", self.h, self.w)
    }
}

impl InputSize {
    /// Sets the student's input to this size: a multiple of the patch size, at least one patch,
    /// at most [`MAX_INPUT_SIDE`] a side.
    pub fn apply(self, weights: &mut StudentWeights) -> Result<()> {
        let p = weights.config.backbone.patch_size;
        let (h, w) = (self.h, self.w);
        if h == 0 || w == 0 || h > MAX_INPUT_SIDE || w > MAX_INPUT_SIDE {
            bail!("input size {self}: each side must be 1 to {MAX_INPUT_SIDE} pixels");
        }
        if !h.is_multiple_of(p) || !w.is_multiple_of(p) {
            bail!("input size {self}: both sides must be multiples of the patch size {p}");
        }
        weights.config.heads.image_h = h;
        weights.config.heads.image_w = w;
        weights.config.validate()
    }
}
