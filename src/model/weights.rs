//! Weights on the host: reading safetensors (f32/f16/bf16 → f32), the backbone's names, the PEFT
//! LoRA merge, the heads file, and the packed model file that `travpro convert` writes.
//!
//! Canonical tensor names are transformers' without any wrapper prefix
//! (`embeddings.cls_token`, `layer.3.attention.q_proj.weight`, `norm.weight`) plus the head file's
//! (`proj.weight`, `nonground.weight`, `preference.weight`, …).

use super::config::{BackboneConfig, HeadsConfig, LoraSummary, ModelConfig, FORMAT};
use anyhow::{anyhow, bail, Context, Result};
use safetensors::{Dtype, SafeTensors};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// A host tensor in f32.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl Tensor {
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Tensor {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        Tensor { shape, data }
    }
}

/// Named tensors and string metadata of one safetensors file.
pub struct TensorFile {
    pub tensors: BTreeMap<String, Tensor>,
    pub metadata: HashMap<String, String>,
}

fn to_f32(name: &str, dtype: Dtype, bytes: &[u8]) -> Result<Vec<f32>> {
    Ok(match dtype {
        Dtype::F32 => bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        Dtype::F16 => bytes
            .chunks_exact(2)
            .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        Dtype::BF16 => bytes
            .chunks_exact(2)
            .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        other => bail!("tensor {name}: dtype {other:?} is not supported (f32, f16, bf16)"),
    })
}

impl TensorFile {
    /// Parses a safetensors file held in memory.
    pub fn parse(bytes: &[u8], what: &str) -> Result<TensorFile> {
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| anyhow!("{what}: not a valid safetensors file: {e}"))?;
        let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| anyhow!("{what}: {e}"))?;
        let mut tensors = BTreeMap::new();
        for (name, view) in st.iter() {
            let data = to_f32(name, view.dtype(), view.data()).with_context(|| what.to_string())?;
            tensors.insert(name.to_string(), Tensor::new(view.shape().to_vec(), data));
        }
        Ok(TensorFile {
            tensors,
            metadata: meta.metadata().clone().unwrap_or_default(),
        })
    }

    /// Reads (memory-maps) and parses a safetensors file.
    pub fn read(path: &Path) -> Result<TensorFile> {
        let file =
            std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
        // SAFETY: the map is read-only and dropped before this function returns; a concurrent
        // truncation of the file is the only hazard, as with any mmap reader.
        let map = unsafe { memmap2::Mmap::map(&file) }
            .with_context(|| format!("reading {}", path.display()))?;
        TensorFile::parse(&map, &path.display().to_string())
    }
}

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
fn check_finite_in<'a, I>(tensors: I, what: &str) -> Result<()>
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

    /// Assembles a student from a transformers backbone directory (`config.json` and
    /// `*.safetensors`), an optional PEFT LoRA directory (merged here), and a heads file.
    pub fn from_parts(
        backbone_dir: &Path,
        lora_dir: Option<&Path>,
        heads_file: &Path,
    ) -> Result<StudentWeights> {
        Self::from_parts_with(backbone_dir, lora_dir, heads_file, &Load::default())
    }

    /// [`Self::from_parts`] with load options.
    pub fn from_parts_with(
        backbone_dir: &Path,
        lora_dir: Option<&Path>,
        heads_file: &Path,
        load: &Load,
    ) -> Result<StudentWeights> {
        let cfg_path = backbone_dir.join("config.json");
        let text = std::fs::read_to_string(&cfg_path)
            .with_context(|| format!("reading {}", cfg_path.display()))?;
        let backbone =
            BackboneConfig::from_hf_json(&text).with_context(|| cfg_path.display().to_string())?;
        let mut tensors = read_backbone_tensors(backbone_dir)?;
        let (heads_cfg, heads_tensors) = read_heads(heads_file, &backbone)?;
        if load.check_finite {
            // the scan names the file a bad value came from
            check_finite_in(&tensors, &backbone_dir.display().to_string())?;
            check_finite_in(&heads_tensors, &heads_file.display().to_string())?;
        }
        tensors.extend(heads_tensors);
        let mut w = StudentWeights {
            config: ModelConfig {
                format: FORMAT.into(),
                backbone,
                heads: heads_cfg,
                lora: None,
            },
            tensors,
        };
        // Drop the unused mask token (training only) so packed files stay minimal.
        w.tensors.remove("embeddings.mask_token");
        w.validate_shapes()?;
        if let Some(dir) = lora_dir {
            let summary = super::lora::merge_dir(&mut w, dir)?;
            w.config.lora = Some(summary);
            w.validate_shapes().context("after merging LoRA")?;
        }
        if load.check_finite {
            match lora_dir {
                Some(d) => w
                    .check_finite()
                    .with_context(|| format!("after merging the LoRA in {}", d.display()))?,
                None => w.check_finite()?,
            }
        }
        Ok(w)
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
        let out = safetensors::serialize(views, Some(meta))?;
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

/// Finds the wrapper prefix of a backbone checkpoint (`""`, `"model."`, `"backbone."`, …) from its
/// CLS token and returns the tensors renamed to canonical names. transformers 5 nests the layers
/// as `model.layer.N`; older versions as `encoder.layer.N` or `layer.N`: all map to `layer.N`.
pub fn canonical_backbone_names(
    raw: BTreeMap<String, Tensor>,
    what: &str,
) -> Result<BTreeMap<String, Tensor>> {
    let cls = raw
        .keys()
        .find(|k| k.ends_with("embeddings.cls_token"))
        .ok_or_else(|| {
            anyhow!("{what}: no tensor named …embeddings.cls_token; is this a DINOv3 checkpoint?")
        })?
        .clone();
    let prefix = cls.trim_end_matches("embeddings.cls_token").to_string();
    let mut out = BTreeMap::new();
    for (k, t) in raw {
        let Some(rest) = k.strip_prefix(&prefix) else {
            bail!("{what}: tensor {k} does not start with the checkpoint prefix {prefix:?}");
        };
        let name = if let Some(pos) = find_layer(rest) {
            rest[pos..].to_string()
        } else {
            rest.to_string()
        };
        if out.insert(name.clone(), t).is_some() {
            bail!("{what}: two tensors map to {name}");
        }
    }
    Ok(out)
}

/// Byte offset of `layer.<digits>.` in a name, at its start or after a dot.
pub(crate) fn find_layer(name: &str) -> Option<usize> {
    let mut start = 0;
    while let Some(i) = name[start..].find("layer.") {
        let pos = start + i;
        let after = &name[pos + 6..];
        let digits = after.bytes().take_while(|b| b.is_ascii_digit()).count();
        if (pos == 0 || name.as_bytes()[pos - 1] == b'.')
            && digits > 0
            && after.as_bytes().get(digits) == Some(&b'.')
        {
            return Some(pos);
        }
        start = pos + 6;
    }
    None
}

fn read_backbone_tensors(dir: &Path) -> Result<BTreeMap<String, Tensor>> {
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "safetensors"))
        .collect();
    files.sort();
    if files.is_empty() {
        bail!(
            "{}: no .safetensors weights in the backbone directory",
            dir.display()
        );
    }
    let mut raw = BTreeMap::new();
    for f in &files {
        for (k, t) in TensorFile::read(f)?.tensors {
            if raw.insert(k.clone(), t).is_some() {
                bail!("{}: tensor {k} appears in two files", dir.display());
            }
        }
    }
    canonical_backbone_names(raw, &dir.display().to_string())
}

fn meta_usize(meta: &HashMap<String, String>, key: &str, what: &str) -> Result<usize> {
    let v = meta
        .get(key)
        .ok_or_else(|| anyhow!("{what}: metadata {key} is missing"))?;
    v.trim()
        .parse()
        .map_err(|_| anyhow!("{what}: metadata {key} = {v:?} is not a positive integer"))
}

/// Reads `heads.safetensors`: tensors and the grid/image metadata.
pub fn read_heads(
    path: &Path,
    backbone: &BackboneConfig,
) -> Result<(HeadsConfig, BTreeMap<String, Tensor>)> {
    let what = path.display().to_string();
    let f = TensorFile::read(path)?;
    let proj = f
        .tensors
        .get("proj.weight")
        .ok_or_else(|| anyhow!("{what}: tensor proj.weight is missing"))?;
    if proj.shape.len() != 2 || proj.shape[1] != backbone.hidden_size {
        bail!(
            "{what}: tensor proj.weight: shape {:?}, expected [C′, {}]",
            proj.shape,
            backbone.hidden_size
        );
    }
    let cfg = HeadsConfig {
        grid_h: meta_usize(&f.metadata, "grid_h", &what)?,
        grid_w: meta_usize(&f.metadata, "grid_w", &what)?,
        image_h: meta_usize(&f.metadata, "image_h", &what)?,
        image_w: meta_usize(&f.metadata, "image_w", &what)?,
        channels: proj.shape[0],
    };
    let known = [
        "proj.weight",
        "proj.bias",
        "nonground.weight",
        "nonground.bias",
        "preference.weight",
        "preference.bias",
    ];
    for k in f.tensors.keys() {
        if !known.contains(&k.as_str()) {
            bail!(
                "{what}: unexpected tensor {k} (a heads file holds {})",
                known.join(", ")
            );
        }
    }
    Ok((cfg, f.tensors))
}

impl LoraSummary {
    pub(crate) fn new(modules: usize, r: usize, lora_alpha: f64, use_rslora: bool) -> LoraSummary {
        LoraSummary {
            modules,
            r,
            lora_alpha,
            use_rslora,
        }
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
    let out = safetensors::serialize(views, Some(metadata))?;
    crate::util::write_atomic(path, &out)
}
