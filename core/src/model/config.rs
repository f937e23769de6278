//! Model configuration: the backbone's (transformers `DINOv3ViTConfig`, read from `config.json`),
//! the heads' (from `heads.safetensors` metadata), and the packed file's union of both.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use serde_json::Value;

/// The backbone fields travpro runs, with transformers' defaults for absent keys.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BackboneConfig {
    pub hidden_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub intermediate_size: usize,
    pub patch_size: usize,
    pub num_channels: usize,
    pub num_register_tokens: usize,
    pub rope_theta: f64,
    pub layer_norm_eps: f64,
    pub query_bias: bool,
    pub key_bias: bool,
    pub value_bias: bool,
    pub proj_bias: bool,
    pub mlp_bias: bool,
    pub use_gated_mlp: bool,
    pub hidden_act: String,
}

fn get_usize(v: &Value, key: &str, default: usize) -> Result<usize> {
    match v.get(key) {
        None | Some(Value::Null) => Ok(default),
        Some(x) => x
            .as_u64()
            .and_then(|u| usize::try_from(u).ok())
            .with_context(|| {
                format!("config.json: {key} must be a non-negative integer, found {x}")
            }),
    }
}

fn get_f64(v: &Value, key: &str, default: f64) -> Result<f64> {
    match v.get(key) {
        None | Some(Value::Null) => Ok(default),
        Some(x) => x
            .as_f64()
            .with_context(|| format!("config.json: {key} must be a number, found {x}")),
    }
}

fn get_bool(v: &Value, key: &str, default: bool) -> Result<bool> {
    match v.get(key) {
        None | Some(Value::Null) => Ok(default),
        Some(x) => x
            .as_bool()
            .with_context(|| format!("config.json: {key} must be true or false, found {x}")),
    }
}

/// `patch_size` (or `image_size`) is an int or a pair; travpro needs a square patch.
fn get_square(v: &Value, key: &str, default: usize) -> Result<usize> {
    match v.get(key) {
        None | Some(Value::Null) => Ok(default),
        Some(Value::Array(a)) if a.len() == 2 && a[0] == a[1] => a[0]
            .as_u64()
            .and_then(|u| usize::try_from(u).ok())
            .with_context(|| format!("config.json: {key} must hold integers")),
        Some(Value::Array(a)) => {
            bail!("config.json: {key} = {a:?} is not square; travpro supports square patches")
        }
        Some(x) => x
            .as_u64()
            .and_then(|u| usize::try_from(u).ok())
            .with_context(|| format!("config.json: {key} must be an integer, found {x}")),
    }
}

impl BackboneConfig {
    /// Parses a transformers `config.json` of a `dinov3_vit` model.
    pub fn from_hf_json(text: &str) -> Result<BackboneConfig> {
        let v: Value = serde_json::from_str(text).context("config.json is not valid JSON")?;
        if let Some(t) = v.get("model_type").and_then(Value::as_str) {
            if t != "dinov3_vit" {
                bail!("config.json: model_type is {t:?}; travpro runs \"dinov3_vit\" backbones");
            }
        }
        let c = BackboneConfig {
            hidden_size: get_usize(&v, "hidden_size", 384)?,
            num_hidden_layers: get_usize(&v, "num_hidden_layers", 12)?,
            num_attention_heads: get_usize(&v, "num_attention_heads", 6)?,
            intermediate_size: get_usize(&v, "intermediate_size", 1536)?,
            patch_size: get_square(&v, "patch_size", 16)?,
            num_channels: get_usize(&v, "num_channels", 3)?,
            num_register_tokens: get_usize(&v, "num_register_tokens", 0)?,
            rope_theta: get_f64(&v, "rope_theta", 100.0)?,
            layer_norm_eps: get_f64(&v, "layer_norm_eps", 1e-5)?,
            query_bias: get_bool(&v, "query_bias", true)?,
            key_bias: get_bool(&v, "key_bias", false)?,
            value_bias: get_bool(&v, "value_bias", true)?,
            proj_bias: get_bool(&v, "proj_bias", true)?,
            mlp_bias: get_bool(&v, "mlp_bias", true)?,
            use_gated_mlp: get_bool(&v, "use_gated_mlp", false)?,
            hidden_act: v
                .get("hidden_act")
                .and_then(Value::as_str)
                .unwrap_or("gelu")
                .to_string(),
        };
        c.validate()?;
        Ok(c)
    }

    /// Rejects configurations travpro does not run, with the reason.
    pub fn validate(&self) -> Result<()> {
        // the stated bounds first (docs/src/reference/bounds.md): every later product stays small
        use super::bounds::*;
        for (field, v, lo, hi) in [
            ("hidden_size", self.hidden_size, 1, MAX_HIDDEN),
            ("num_hidden_layers", self.num_hidden_layers, 1, MAX_LAYERS),
            (
                "num_attention_heads",
                self.num_attention_heads,
                1,
                MAX_HEADS,
            ),
            (
                "intermediate_size",
                self.intermediate_size,
                1,
                MAX_INTERMEDIATE,
            ),
            ("patch_size", self.patch_size, 1, MAX_PATCH),
            (
                "num_register_tokens",
                self.num_register_tokens,
                0,
                MAX_REGISTERS,
            ),
        ] {
            check_range(&format!("config: {field}"), v, lo, hi)?;
        }
        if self.hidden_size == 0 || self.num_attention_heads == 0 || self.num_hidden_layers == 0 {
            bail!(
                "config: hidden_size, num_attention_heads and num_hidden_layers must be positive"
            );
        }
        if !self.hidden_size.is_multiple_of(self.num_attention_heads) {
            bail!(
                "config: hidden_size {} is not divisible by num_attention_heads {}",
                self.hidden_size,
                self.num_attention_heads
            );
        }
        if !self.head_dim().is_multiple_of(4) {
            bail!(
                "config: head dim {} must be a multiple of 4 for 2-D RoPE",
                self.head_dim()
            );
        }
        if self.patch_size == 0 || self.num_channels == 0 || self.intermediate_size == 0 {
            bail!("config: patch_size, num_channels and intermediate_size must be positive");
        }
        if self.num_channels != 3 {
            bail!(
                "config: num_channels {} is not supported (RGB images: 3)",
                self.num_channels
            );
        }
        if !(self.layer_norm_eps > 0.0 && self.rope_theta > 0.0) {
            bail!("config: layer_norm_eps and rope_theta must be positive");
        }
        self.activation()?;
        Ok(())
    }

    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }

    /// The MLP activation: exact GELU or SiLU.
    pub fn activation(&self) -> Result<crate::ops::glu::Act> {
        match self.hidden_act.as_str() {
            "gelu" => Ok(crate::ops::glu::Act::Gelu),
            "silu" | "swish" => Ok(crate::ops::glu::Act::Silu),
            other => bail!("config: hidden_act {other:?} is not supported (gelu, silu)"),
        }
    }
}

/// The heads' configuration (from `heads.safetensors` metadata and shapes).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeadsConfig {
    pub grid_h: usize,
    pub grid_w: usize,
    pub image_h: usize,
    pub image_w: usize,
    /// C′, the projection width.
    pub channels: usize,
}

/// Declared where it is built, the LoRA merge.
pub use super::lora::LoraSummary;

/// Everything needed to build the student; stored as JSON under the `travpro` metadata key of a
/// packed model file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub format: String,
    pub backbone: BackboneConfig,
    pub heads: HeadsConfig,
    pub lora: Option<LoraSummary>,
}

pub const FORMAT: &str = "travpro-model-1";

impl ModelConfig {
    pub fn patch_grid(&self) -> (usize, usize) {
        (
            self.heads.image_h / self.backbone.patch_size,
            self.heads.image_w / self.backbone.patch_size,
        )
    }
    pub fn prefix_tokens(&self) -> usize {
        1 + self.backbone.num_register_tokens
    }
    pub fn tokens(&self) -> usize {
        let (hp, wp) = self.patch_grid();
        self.prefix_tokens() + hp * wp
    }
    pub fn cells(&self) -> usize {
        self.heads.grid_h * self.heads.grid_w
    }

    pub fn validate(&self) -> Result<()> {
        self.backbone.validate()?;
        let h = &self.heads;
        let p = self.backbone.patch_size;
        use super::bounds::*;
        check_range("heads: image_h", h.image_h, 1, MAX_IMAGE_SIDE)?;
        check_range("heads: image_w", h.image_w, 1, MAX_IMAGE_SIDE)?;
        check_range("heads: C′ (proj.weight rows)", h.channels, 1, MAX_PROJ)?;
        if h.image_h < p || h.image_w < p {
            bail!(
                "heads: image {}x{} is smaller than one {p}x{p} patch",
                h.image_h,
                h.image_w
            );
        }
        if !h.image_h.is_multiple_of(p) || !h.image_w.is_multiple_of(p) {
            bail!(
                "heads: image_h {} and image_w {} must be multiples of the patch size {p}",
                h.image_h,
                h.image_w
            );
        }
        if h.grid_h == 0 || h.grid_w == 0 || h.channels == 0 {
            bail!("heads: grid_h, grid_w and C′ must be positive");
        }
        // pooling windows may overlap, up to GRID_PER_PATCH cells per patch and side
        let (hp, wp) = self.patch_grid();
        check_range("heads: grid_h", h.grid_h, 1, GRID_PER_PATCH * hp)?;
        check_range("heads: grid_w", h.grid_w, 1, GRID_PER_PATCH * wp)?;
        Ok(())
    }
}
