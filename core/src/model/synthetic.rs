//! Seeded synthetic students: every weight derived from its name by [`crate::seed`], so the
//! full-size parity test and benchmarks need no weight files. `tools/make_fixtures.py`
//! (`seeded_scale`, `make_vitb`) builds the identical model in PyTorch.

use super::config::{BackboneConfig, HeadsConfig, ModelConfig, FORMAT};
use super::lora::{merge, LoraConfig};
use super::weights::{expected_tensors, StudentWeights, Tensor};
use crate::seed;
use anyhow::Result;
use std::collections::BTreeMap;

/// (scale, offset) of the uniform draw for a tensor, by kind (twin of the generator's `seeded_scale`).
pub fn seeded_scale(name: &str, shape: &[usize]) -> (f32, f32) {
    let parts: Vec<&str> = name.split('.').collect();
    let parent = if parts.len() >= 2 {
        parts[parts.len() - 2]
    } else {
        ""
    };
    if name.ends_with("layer_scale1.lambda1") || name.ends_with("layer_scale2.lambda1") {
        (0.05, 0.1)
    } else if parent.contains("norm") && name.ends_with(".weight") {
        (0.2, 1.0)
    } else if name.ends_with(".bias") {
        (0.1, 0.0)
    } else if name.ends_with("cls_token") || name.ends_with("register_tokens") {
        (1.0, 0.0)
    } else {
        let fan_in: usize = shape[1..].iter().product();
        ((3.0 / fan_in as f32).sqrt(), 0.0)
    }
}

/// transformers' DINOv3 ViT-B/16 (LVD-1689M) at 512×512 with the paper's 15×28 grid.
pub fn vitb16_512_config(channels: usize) -> ModelConfig {
    ModelConfig {
        format: FORMAT.into(),
        backbone: BackboneConfig {
            hidden_size: 768,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            intermediate_size: 3072,
            patch_size: 16,
            num_channels: 3,
            num_register_tokens: 4,
            rope_theta: 100.0,
            layer_norm_eps: 1e-5,
            query_bias: true,
            key_bias: false,
            value_bias: true,
            proj_bias: true,
            mlp_bias: true,
            use_gated_mlp: false,
            hidden_act: "gelu".into(),
        },
        heads: HeadsConfig {
            grid_h: 15,
            grid_w: 28,
            image_h: 512,
            image_w: 512,
            channels,
        },
        lora: None,
    }
}

/// A student whose every tensor is `seed::tensor(name, …)`, with optional seeded LoRA on
/// q, k, v, o (rank `r`, `lora_alpha`) merged as PEFT checkpoints are.
pub fn seeded_weights(config: &ModelConfig, lora: Option<(usize, f64)>) -> Result<StudentWeights> {
    let mut tensors = BTreeMap::new();
    for (name, shape, required) in expected_tensors(config) {
        if !required {
            continue;
        }
        let (scale, offset) = seeded_scale(&name, &shape);
        let len = shape.iter().product();
        tensors.insert(
            name.clone(),
            Tensor::new(shape, seed::tensor(&name, len, scale, offset)),
        );
    }
    let mut w = StudentWeights {
        config: config.clone(),
        tensors,
    };
    if let Some((r, alpha)) = lora {
        let d = config.backbone.hidden_size;
        let mut ab = BTreeMap::new();
        for l in 0..config.backbone.num_hidden_layers {
            for p in ["q", "k", "v", "o"] {
                let module = format!("layer.{l}.attention.{p}_proj");
                let a = seed::tensor(
                    &format!("{module}.lora_A"),
                    r * d,
                    (3.0 / d as f32).sqrt(),
                    0.0,
                );
                let b = seed::tensor(&format!("{module}.lora_B"), d * r, 0.05, 0.0);
                ab.insert(
                    format!("base_model.model.model.{module}.lora_A.weight"),
                    Tensor::new(vec![r, d], a),
                );
                ab.insert(
                    format!("base_model.model.model.{module}.lora_B.weight"),
                    Tensor::new(vec![d, r], b),
                );
            }
        }
        let cfg = LoraConfig {
            r,
            lora_alpha: alpha,
            use_rslora: false,
            rank_pattern: vec![],
            alpha_pattern: vec![],
        };
        w.config.lora = Some(merge(&mut w.tensors, &cfg, &ab, "seeded LoRA")?);
    }
    w.validate()?;
    Ok(w)
}

/// The seeded 8-bit RGB test image (HWC) of `h`×`w`.
pub fn seeded_image(h: usize, w: usize) -> Vec<u8> {
    (0..(h * w * 3) as u64)
        .map(|i| (seed::unit("image", i) * 256.0) as u8)
        .collect()
}
