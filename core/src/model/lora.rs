//! PEFT LoRA, merged at load: `W += s · B·A` for every adapted module, `s = lora_alpha / r`
//! (`lora_alpha / √r` with `use_rslora`), per-module `rank_pattern` / `alpha_pattern` resolved as
//! PEFT's `get_pattern_key` does (`re.match(rf"(.*\.)?({key})$", module_name)`, first key wins).
//! DoRA, `lora_bias`, `fan_in_fan_out` and non-linear targets are refused, never skipped.

use super::tensor::{find_layer, Tensor, TensorFile};
use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;

/// The parts of `adapter_config.json` the merge needs.
#[derive(Debug, Clone)]
pub struct LoraConfig {
    pub r: usize,
    pub lora_alpha: f64,
    pub use_rslora: bool,
    pub rank_pattern: Vec<(String, usize)>,
    pub alpha_pattern: Vec<(String, f64)>,
}

fn pattern_map<T>(
    v: &Value,
    key: &str,
    conv: impl Fn(&Value) -> Option<T>,
) -> Result<Vec<(String, T)>> {
    match v.get(key) {
        None | Some(Value::Null) => Ok(vec![]),
        Some(Value::Object(m)) => m
            .iter()
            .map(|(k, x)| {
                conv(x).map(|t| (k.clone(), t)).ok_or_else(|| {
                    anyhow!("adapter_config.json: {key}[{k:?}] = {x} is not a number")
                })
            })
            .collect(),
        Some(x) => bail!("adapter_config.json: {key} must be an object, found {x}"),
    }
}

impl LoraConfig {
    pub fn from_json(text: &str) -> Result<LoraConfig> {
        let v: Value =
            serde_json::from_str(text).context("adapter_config.json is not valid JSON")?;
        let peft_type = v.get("peft_type").and_then(Value::as_str).unwrap_or("LORA");
        if !peft_type.eq_ignore_ascii_case("lora") {
            bail!("adapter_config.json: peft_type {peft_type:?} is unsupported (only LORA)");
        }
        let flag = |k: &str| v.get(k).and_then(Value::as_bool).unwrap_or(false);
        if flag("use_dora") {
            bail!("adapter_config.json: use_dora = true: DoRA adapters are unsupported (merge them in PEFT first)");
        }
        if flag("lora_bias") {
            bail!("adapter_config.json: lora_bias = true is unsupported (merge it in PEFT first)");
        }
        if flag("fan_in_fan_out") {
            bail!(
                "adapter_config.json: fan_in_fan_out = true is unsupported (DINOv3 uses nn.Linear)"
            );
        }
        let r = v
            .get("r")
            .and_then(Value::as_u64)
            .ok_or_else(|| anyhow!("adapter_config.json: r is missing"))?;
        let r = usize::try_from(r).unwrap_or(usize::MAX);
        let lora_alpha = v.get("lora_alpha").and_then(Value::as_f64).unwrap_or(8.0);
        if !lora_alpha.is_finite() {
            bail!("adapter_config.json: lora_alpha = {lora_alpha} is not finite");
        }
        use super::bounds::{check_range, MAX_LORA_RANK};
        check_range("adapter_config.json: r", r, 1, MAX_LORA_RANK)?;
        let rank_pattern = pattern_map(&v, "rank_pattern", |x| {
            x.as_u64().and_then(|u| usize::try_from(u).ok())
        })?;
        for (k, rk) in &rank_pattern {
            check_range(
                &format!("adapter_config.json: rank_pattern[{k:?}]"),
                *rk,
                1,
                MAX_LORA_RANK,
            )?;
        }
        Ok(LoraConfig {
            r,
            lora_alpha,
            use_rslora: flag("use_rslora"),
            rank_pattern,
            alpha_pattern: pattern_map(&v, "alpha_pattern", Value::as_f64)?,
        })
    }

    /// PEFT's `get_pattern_key`: the first pattern that matches the end of `module` after an
    /// optional dotted prefix.
    fn pattern<T: Copy>(patterns: &[(String, T)], module: &str) -> Result<Option<T>> {
        for (key, val) in patterns {
            let re = regex::Regex::new(&format!(r"^(.*\.)?({key})$")).map_err(|e| {
                anyhow!("adapter_config.json: pattern {key:?} is not a valid regex: {e}")
            })?;
            if re.is_match(module) {
                return Ok(Some(*val));
            }
        }
        Ok(None)
    }

    /// (r, scaling) for one module name as PEFT sees it.
    pub fn scaling(&self, module: &str) -> Result<(usize, f64)> {
        let r = Self::pattern(&self.rank_pattern, module)?.unwrap_or(self.r);
        let alpha = Self::pattern(&self.alpha_pattern, module)?.unwrap_or(self.lora_alpha);
        if r == 0 {
            bail!("LoRA module {module}: rank 0");
        }
        let s = if self.use_rslora {
            alpha / (r as f64).sqrt()
        } else {
            alpha / r as f64
        };
        Ok((r, s))
    }
}

/// The canonical base weight a PEFT module adapts, e.g.
/// `base_model.model.model.layer.3.attention.q_proj` → `layer.3.attention.q_proj.weight`.
fn target_weight(module: &str) -> Option<String> {
    let pos = find_layer(module)?;
    let rest = &module[pos..];
    let ok = [
        "attention.q_proj",
        "attention.k_proj",
        "attention.v_proj",
        "attention.o_proj",
        "mlp.up_proj",
        "mlp.down_proj",
        "mlp.gate_proj",
    ]
    .iter()
    .any(|t| rest.ends_with(t) && rest.split('.').count() == 4);
    ok.then(|| format!("{rest}.weight"))
}

/// PEFT's module name for matching patterns: the saved key without `base_model.model.`.
fn peft_module_name(module: &str) -> &str {
    module.strip_prefix("base_model.model.").unwrap_or(module)
}

/// What a LoRA merge did (kept in the packed file for provenance).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LoraSummary {
    pub modules: usize,
    pub r: usize,
    pub lora_alpha: f64,
    pub use_rslora: bool,
}

/// Merges the adapter tensors into the backbone tensors `base` (canonical names) in place.
/// Returns what was merged.
pub fn merge(
    base: &mut BTreeMap<String, Tensor>,
    cfg: &LoraConfig,
    tensors: &BTreeMap<String, Tensor>,
    what: &str,
) -> Result<LoraSummary> {
    let mut count = 0;
    for key in tensors.keys() {
        if key.contains("lora_magnitude_vector") {
            bail!("{what}: tensor {key}: DoRA adapters are unsupported");
        }
        if key.contains("lora_B.bias") || key.contains("lora_A.bias") {
            bail!("{what}: tensor {key}: LoRA biases (lora_bias) are unsupported");
        }
        if key.contains("lora_embedding")
            || !(key.ends_with(".lora_A.weight") || key.ends_with(".lora_B.weight"))
        {
            bail!("{what}: tensor {key} is not a LoRA A/B weight of a linear layer (unsupported)");
        }
    }
    for (key, a) in tensors
        .iter()
        .filter(|(k, _)| k.ends_with(".lora_A.weight"))
    {
        let module = key.trim_end_matches(".lora_A.weight");
        let bkey = format!("{module}.lora_B.weight");
        let b = tensors
            .get(&bkey)
            .ok_or_else(|| anyhow!("{what}: {key} has no matching {bkey}"))?;
        let target = target_weight(module)
            .ok_or_else(|| anyhow!("{what}: LoRA on {module} is unsupported (targets: attention q/k/v/o_proj, mlp up/down/gate_proj)"))?;
        let base = base.get_mut(&target).ok_or_else(|| {
            anyhow!("{what}: {module} adapts {target}, which the backbone does not have")
        })?;
        let (out_f, in_f) = (base.shape[0], base.shape[1]);
        if base.data.len() != out_f * in_f || a.data.len() != a.shape.iter().product::<usize>() {
            bail!("{what}: {target}: data disagrees with its shape");
        }
        let (r, scale) = cfg.scaling(peft_module_name(module))?;
        if a.shape != [r, in_f] {
            bail!("{what}: tensor {key}: shape {:?}, expected [{r}, {in_f}] (r from adapter_config.json, in from {target})", a.shape);
        }
        if b.shape != [out_f, r] {
            bail!(
                "{what}: tensor {bkey}: shape {:?}, expected [{out_f}, {r}]",
                b.shape
            );
        }
        // W[o, i] += s · Σ_k B[o, k]·A[k, i]   (f64 accumulation)
        for o in 0..out_f {
            let brow = &b.data[o * r..(o + 1) * r];
            let wrow = &mut base.data[o * in_f..(o + 1) * in_f];
            for (i, wv) in wrow.iter_mut().enumerate() {
                let mut acc = 0f64;
                for (k, &bv) in brow.iter().enumerate() {
                    acc += bv as f64 * a.data[k * in_f + i] as f64;
                }
                *wv = (*wv as f64 + scale * acc) as f32;
            }
        }
        count += 1;
    }
    if count == 0 {
        bail!("{what}: no LoRA A/B weights found");
    }
    Ok(LoraSummary {
        modules: count,
        r: cfg.r,
        lora_alpha: cfg.lora_alpha,
        use_rslora: cfg.use_rslora,
    })
}

/// Reads a PEFT adapter directory (`adapter_config.json` + `adapter_model.safetensors`) and merges
/// it into `base`.
pub fn merge_dir(base: &mut BTreeMap<String, Tensor>, dir: &Path) -> Result<LoraSummary> {
    let cfg_path = dir.join("adapter_config.json");
    let text = std::fs::read_to_string(&cfg_path)
        .with_context(|| format!("reading {}", cfg_path.display()))?;
    let cfg = LoraConfig::from_json(&text).with_context(|| cfg_path.display().to_string())?;
    let st = dir.join("adapter_model.safetensors");
    if !st.exists() {
        if dir.join("adapter_model.bin").exists() {
            bail!("{}: adapter_model.bin (pickle) is unsupported; save the adapter with safe_serialization=True", dir.display());
        }
        bail!("{}: adapter_model.safetensors is missing", dir.display());
    }
    let f = TensorFile::read(&st)?;
    merge(base, &cfg, &f.tensors, &st.display().to_string())
}
