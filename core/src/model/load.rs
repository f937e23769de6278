//! Assembling a student from its parts: a transformers `DINOv3ViTModel` directory (`config.json`,
//! `*.safetensors`, names canonicalised), an optional PEFT LoRA (merged by [`super::lora`] into
//! the backbone's tensors), and a heads file. Sits above [`super::weights`] and [`super::lora`],
//! which do not know it.

use super::config::{BackboneConfig, HeadsConfig, ModelConfig, FORMAT};
use super::tensor::{find_layer, Tensor, TensorFile};
use super::weights::{check_finite_in, Load, StudentWeights};
use anyhow::{anyhow, bail, Context, Result};
use safetensors::SafeTensors;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

impl StudentWeights {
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
        // before any tensor is read: the checkpoint's headers hold the layers the config names
        check_layer_count(backbone_dir, &cfg_path, backbone.num_hidden_layers)?;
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
            let summary = super::lora::merge_dir(&mut w.tensors, dir)?;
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

/// Reads only the safetensors headers of a backbone directory and refuses a config that names
/// more layers than the checkpoint holds (so the error comes before gigabytes are converted).
fn check_layer_count(dir: &Path, cfg_path: &Path, layers: usize) -> Result<()> {
    let mut held = 0usize;
    for f in backbone_files(dir)? {
        // mapped, dropped at the end of the iteration
        let map = crate::util::map_file(&f)?;
        let (_, meta) = SafeTensors::read_metadata(&map[..])
            .map_err(|e| anyhow!("{}: not a valid safetensors file: {e}", f.display()))?;
        for name in meta.tensors().keys() {
            if let Some(pos) = find_layer(name) {
                let digits = &name[pos + 6..];
                let end = digits.find('.').unwrap_or(digits.len());
                if let Ok(i) = digits[..end].parse::<usize>() {
                    held = held.max(i.saturating_add(1));
                }
            }
        }
    }
    if layers > held {
        bail!(
            "{}: num_hidden_layers = {layers}, but the checkpoint in {} holds {held} layers",
            cfg_path.display(),
            dir.display()
        );
    }
    Ok(())
}

fn backbone_files(dir: &Path) -> Result<Vec<std::path::PathBuf>> {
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
    Ok(files)
}

fn read_backbone_tensors(dir: &Path) -> Result<BTreeMap<String, Tensor>> {
    let files = backbone_files(dir)?;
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

/// The heads metadata within the bounds of docs/src/reference/bounds.md (image side, grid ≤ 4 × the patch grid, C′),
/// named by the file and key.
pub fn check_heads(h: &HeadsConfig, backbone: &BackboneConfig, what: &str) -> Result<()> {
    use super::bounds::*;
    let p = backbone.patch_size.max(1);
    check_range(
        &format!("{what}: metadata image_h"),
        h.image_h,
        p,
        MAX_IMAGE_SIDE,
    )?;
    check_range(
        &format!("{what}: metadata image_w"),
        h.image_w,
        p,
        MAX_IMAGE_SIDE,
    )?;
    let (hp, wp) = (h.image_h / p, h.image_w / p);
    check_range(
        &format!("{what}: metadata grid_h"),
        h.grid_h,
        1,
        GRID_PER_PATCH * hp,
    )?;
    check_range(
        &format!("{what}: metadata grid_w"),
        h.grid_w,
        1,
        GRID_PER_PATCH * wp,
    )?;
    check_range(
        &format!("{what}: C′ (proj.weight rows)"),
        h.channels,
        1,
        MAX_PROJ,
    )?;
    Ok(())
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
    check_heads(&cfg, backbone, &what)?;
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
