//! Weights on the host: the student's tensors under canonical names, their validation, and the
//! packed model file that `travpro convert` writes. Reading safetensors is [`super::tensor`];
//! assembling a student from a transformers directory, a PEFT LoRA and a heads file is
//! [`super::load`].
//!
//! Canonical tensor names are transformers' without any wrapper prefix
//! (`embeddings.cls_token`, `layer.3.attention.q_proj.weight`, `norm.weight`) plus the head file's
//! (`proj.weight`, `nonground.weight`, `preference.weight`, …).

use super::config::{ModelConfig, FORMAT};
pub use super::tensor::{Tensor, TensorFile};
use anyhow::{anyhow, bail, Context, Result};
use safetensors::Dtype;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// How weights are loaded.
#[derive(Clone, Debug)]
pub struct Load {
    /// scan every value for NaN/Inf before anything reaches the GPU (default on)
    pub check_finite: bool,
}

impl Default for Load {
    fn default() -> Self {
        Load { check_finite: true }
    }
}

/// All tensors of a student (merged backbone and heads) under canonical names, with its config.
#[derive(Clone, Debug)]
pub struct StudentWeights {
    pub config: ModelConfig,
    pub tensors: BTreeMap<String, Tensor>,
}

/// The shape every canonical tensor must have, and whether it must be present.
pub fn expected_tensors(c: &ModelConfig) -> Vec<(String, Vec<usize>, bool)> {
    let b = &c.backbone;
    let (d, i, r, p, ch) = (
        b.hidden_size,
        b.intermediate_size,
        b.num_register_tokens,
        b.patch_size,
        b.num_channels,
    );
    let cp = c.heads.channels;
    let mut v: Vec<(String, Vec<usize>, bool)> = vec![
        ("embeddings.cls_token".into(), vec![1, 1, d], true),
        ("embeddings.register_tokens".into(), vec![1, r, d], r > 0),
        (
            "embeddings.patch_embeddings.weight".into(),
            vec![d, ch, p, p],
            true,
        ),
        ("embeddings.patch_embeddings.bias".into(), vec![d], true),
        ("norm.weight".into(), vec![d], true),
        ("norm.bias".into(), vec![d], true),
        ("proj.weight".into(), vec![cp, d], true),
        ("proj.bias".into(), vec![cp], true),
        ("nonground.weight".into(), vec![1, cp], true),
        ("nonground.bias".into(), vec![1], true),
        ("preference.weight".into(), vec![1, cp], true),
        ("preference.bias".into(), vec![1], true),
    ];
    for l in 0..b.num_hidden_layers {
        let n = |s: &str| format!("layer.{l}.{s}");
        for s in ["norm1", "norm2"] {
            v.push((n(&format!("{s}.weight")), vec![d], true));
            v.push((n(&format!("{s}.bias")), vec![d], true));
        }
        for (proj, has_bias) in [
            ("q", b.query_bias),
            ("k", b.key_bias),
            ("v", b.value_bias),
            ("o", b.proj_bias),
        ] {
            v.push((
                n(&format!("attention.{proj}_proj.weight")),
                vec![d, d],
                true,
            ));
            if has_bias {
                v.push((n(&format!("attention.{proj}_proj.bias")), vec![d], true));
            }
        }
        v.push((n("layer_scale1.lambda1"), vec![d], true));
        v.push((n("layer_scale2.lambda1"), vec![d], true));
        let mut mlp = vec![
            ("up_proj", vec![i, d], vec![i]),
            ("down_proj", vec![d, i], vec![d]),
        ];
        if b.use_gated_mlp {
            mlp.push(("gate_proj", vec![i, d], vec![i]));
        }
        for (m, ws, bs) in mlp {
            v.push((n(&format!("mlp.{m}.weight")), ws, true));
            if b.mlp_bias {
                v.push((n(&format!("mlp.{m}.bias")), bs, true));
            }
        }
    }
    v
}

/// Every value of `tensors` finite, else an error naming `what` (the file they came from).
pub(crate) fn check_finite_in<'a, I>(tensors: I, what: &str) -> Result<()>
where
    I: IntoIterator<Item = (&'a String, &'a Tensor)>,
{
    for (name, t) in tensors {
        if let Some(i) = t.data.iter().position(|v| !v.is_finite()) {
            bail!(
                "{what}: tensor {name}: element {i} is {} (weights must be finite)",
                t.data[i]
            );
        }
    }
    Ok(())
}

impl StudentWeights {
    /// Checks names, shapes and finiteness ([`Self::validate_shapes`] and
    /// [`Self::check_finite`]).
    pub fn validate(&self) -> Result<()> {
        self.validate_shapes()?;
        self.check_finite()
    }

    /// Every value finite (the NaN/Inf scan; `--no-check-finite` skips it).
    pub fn check_finite(&self) -> Result<()> {
        for (name, t) in &self.tensors {
            if let Some(i) = t.data.iter().position(|v| !v.is_finite()) {
                bail!(
                    "tensor {name}: element {i} is {} (weights must be finite)",
                    t.data[i]
                );
            }
        }
        Ok(())
    }

    /// Checks names and shapes: every required tensor present with its shape, no tensor the
    /// config does not explain.
    pub fn validate_shapes(&self) -> Result<()> {
        self.config.validate()?;
        let expected = expected_tensors(&self.config);
        for (name, shape, required) in &expected {
            match self.tensors.get(name) {
                Some(t) if t.shape != *shape => {
                    bail!("tensor {name}: shape {:?}, expected {:?}", t.shape, shape)
                }
                Some(_) => {}
                None if *required => bail!("tensor {name} (shape {shape:?}) is missing"),
                None => {}
            }
        }
        for name in self.tensors.keys() {
            if !expected.iter().any(|(n, _, _)| n == name) && name != "embeddings.mask_token" {
                bail!("tensor {name} is not part of this configuration (unexpected tensor)");
            }
        }
        Ok(())
    }

    pub fn get(&self, name: &str) -> &Tensor {
        self.tensors
            .get(name)
            .unwrap_or_else(|| panic!("validated weights lack {name}"))
    }

    /// A tensor's data, or zeros of `len` when absent (biases the config declares off).
    pub fn get_or_zeros(&self, name: &str, len: usize) -> Vec<f32> {
        self.tensors
            .get(name)
            .map(|t| t.data.clone())
            .unwrap_or_else(|| vec![0.0; len])
    }

    /// Reads a packed model file written by [`StudentWeights::write_packed`].
    pub fn read_packed(path: &Path) -> Result<StudentWeights> {
        Self::read_packed_with(path, &Load::default())
    }

    /// [`Self::read_packed`] with load options.
    pub fn read_packed_with(path: &Path, load: &Load) -> Result<StudentWeights> {
        let f = TensorFile::read(path)?;
        Self::from_packed_file(f, &path.display().to_string(), load)
    }

    /// Parses a packed model held in memory (the embedded demo model).
    pub fn parse_packed(bytes: &[u8], what: &str) -> Result<StudentWeights> {
        Self::from_packed_file(TensorFile::parse(bytes, what)?, what, &Load::default())
    }

    fn from_packed_file(f: TensorFile, what: &str, load: &Load) -> Result<StudentWeights> {
        let json = f.metadata.get("travpro").ok_or_else(|| {
            anyhow!("{what}: no `travpro` metadata; this is not a packed travpro model (make one with `travpro convert`)")
        })?;
        let config: ModelConfig = serde_json::from_str(json)
            .with_context(|| format!("{what}: bad `travpro` metadata"))?;
        if config.format != FORMAT {
            bail!(
                "{what}: model format {:?}, this travpro reads {FORMAT:?}",
                config.format
            );
        }
        let w = StudentWeights {
            config,
            tensors: f.tensors,
        };
        w.validate_shapes().with_context(|| what.to_string())?;
        if load.check_finite {
            w.check_finite().with_context(|| what.to_string())?;
        }
        Ok(w)
    }

    /// Writes one packed file: merged tensors in `dtype` and the full configuration as metadata.
    pub fn write_packed(&self, path: &Path, dtype: Dtype) -> Result<()> {
        let mut meta = HashMap::new();
        meta.insert("travpro".to_string(), serde_json::to_string(&self.config)?);
        meta.insert("format".to_string(), "pt".to_string());
        let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = self
            .tensors
            .iter()
            .map(|(n, t)| {
                let b = match dtype {
                    Dtype::F16 => t
                        .data
                        .iter()
                        .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
                        .collect(),
                    _ => t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
                };
                (n.clone(), b, t.shape.clone())
            })
            .collect();
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = bytes
            .iter()
            .map(|(n, b, s)| {
                Ok((
                    n.clone(),
                    safetensors::tensor::TensorView::new(dtype, s.clone(), b)?,
                ))
            })
            .collect::<Result<_, safetensors::SafeTensorError>>()?;
        let out = super::tensor::serialize(views, meta)?;
        crate::util::write_atomic(path, &out)
    }

    /// A stable fingerprint of the weights and config (FNV-1a over names, shapes and bits).
    pub fn fingerprint(&self) -> String {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |bytes: &[u8]| {
            for b in bytes {
                h ^= *b as u64;
                h = h.wrapping_mul(0x0000_0100_0000_01b3);
            }
        };
        eat(serde_json::to_string(&self.config.backbone)
            .unwrap_or_default()
            .as_bytes());
        for (n, t) in &self.tensors {
            eat(n.as_bytes());
            for v in &t.data {
                eat(&v.to_le_bytes());
            }
        }
        format!("{h:016x}")
    }
}

/// Writes f32 tensors `(name, shape, data)` and string metadata as a safetensors file
/// (atomically).
pub fn write_f32_tensors(
    path: &Path,
    tensors: &[(&str, Vec<usize>, &[f32])],
    metadata: HashMap<String, String>,
) -> Result<()> {
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, _, d)| d.iter().flat_map(|v| v.to_le_bytes()).collect())
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
        .iter()
        .zip(&bytes)
        .map(|((n, s, _), b)| {
            Ok((
                n.to_string(),
                safetensors::tensor::TensorView::new(Dtype::F32, s.clone(), b)?,
            ))
        })
        .collect::<Result<_, safetensors::SafeTensorError>>()?;
    let out = super::tensor::serialize(views, metadata)?;
    crate::util::write_atomic(path, &out)
}
