//! The site adapter: `d′ = d + wᵀφ + b`, C′ + 1 numbers per site (`residual.weight [1, C′]`,
//! `residual.bias [1]`), fit on site while the student stays frozen.

use super::weights::TensorFile;
use anyhow::{anyhow, bail, Result};
use std::collections::HashMap;
use std::path::Path;

#[derive(Clone, Debug, PartialEq)]
pub struct Site {
    /// w ∈ ℝ^C′
    pub weight: Vec<f32>,
    /// b
    pub bias: f32,
    pub metadata: HashMap<String, String>,
}

impl Site {
    /// Reads a site file and checks it against the model's C′.
    pub fn read(path: &Path, channels: usize) -> Result<Site> {
        let bytes = std::fs::read(path)
            .map_err(|e| anyhow!("{}: cannot read the site file: {e}", path.display()))?;
        Site::from_bytes(&bytes, &path.display().to_string(), channels)
    }

    /// A site file's bytes (named `what` in errors), checked against the model's C′: the way in
    /// where there are no files (a browser, a message).
    pub fn from_bytes(bytes: &[u8], what: &str, channels: usize) -> Result<Site> {
        let f = TensorFile::parse(bytes, what)?;
        let w = f
            .tensors
            .get("residual.weight")
            .ok_or_else(|| anyhow!("{what}: tensor residual.weight is missing"))?;
        let b = f
            .tensors
            .get("residual.bias")
            .ok_or_else(|| anyhow!("{what}: tensor residual.bias is missing"))?;
        if w.shape != [1, channels] {
            bail!("{what}: tensor residual.weight: shape {:?}, expected [1, {channels}] (the model's C′)", w.shape);
        }
        if b.shape != [1] {
            bail!(
                "{what}: tensor residual.bias: shape {:?}, expected [1]",
                b.shape
            );
        }
        for k in f.tensors.keys() {
            if k != "residual.weight" && k != "residual.bias" {
                bail!("{what}: unexpected tensor {k} (a site file holds residual.weight and residual.bias)");
            }
        }
        if w.data.iter().chain(&b.data).any(|v| !v.is_finite()) {
            bail!("{what}: residual weights must be finite");
        }
        Ok(Site {
            weight: w.data.clone(),
            bias: b.data[0],
            metadata: f.metadata,
        })
    }
}

impl Site {
    /// Writes a site file (`residual.weight [1, C′]`, `residual.bias [1]`, string metadata).
    pub fn write(&self, path: &Path) -> Result<()> {
        let w: Vec<u8> = self.weight.iter().flat_map(|v| v.to_le_bytes()).collect();
        let b: Vec<u8> = self.bias.to_le_bytes().to_vec();
        let views = vec![
            (
                "residual.bias".to_string(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![1], &b)?,
            ),
            (
                "residual.weight".to_string(),
                safetensors::tensor::TensorView::new(
                    safetensors::Dtype::F32,
                    vec![1, self.weight.len()],
                    &w,
                )?,
            ),
        ];
        let bytes = super::tensor::serialize(views, self.metadata.clone())?;
        crate::util::write_atomic(path, &bytes)
    }
}
