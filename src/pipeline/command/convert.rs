//! `travpro convert`: a transformers backbone + PEFT LoRA (merged) + heads file packed into one
//! model file.

use crate::model::weights::Load;
use crate::model::StudentWeights;
use crate::pipeline::inputs;
use anyhow::Result;
use std::path::{Path, PathBuf};

/// `convert`'s inputs and flags.
#[derive(Clone, Debug)]
pub struct ConvertRun {
    /// transformers DINOv3ViTModel directory
    pub backbone: PathBuf,
    /// PEFT LoRA directory
    pub lora: Option<PathBuf>,
    /// heads.safetensors
    pub heads: PathBuf,
    /// storage type of the packed weights
    pub dtype: safetensors::Dtype,
    /// scan the weights for NaN/Inf
    pub check_finite: bool,
    /// output model file
    pub output: PathBuf,
}

/// Runs `convert` and prints what was packed.
pub fn run(o: &ConvertRun) -> Result<()> {
    let load = Load {
        check_finite: o.check_finite,
    };
    {
        let mut read: Vec<PathBuf> = vec![o.heads.clone()];
        for d in std::iter::once(&o.backbone).chain(o.lora.as_ref()) {
            if let Ok(entries) = std::fs::read_dir(d) {
                read.extend(entries.flatten().map(|e| e.path()));
            }
        }
        let read: Vec<&Path> = read.iter().map(|p| p.as_path()).collect();
        inputs::refuse_output_is_input(&o.output, &read)?;
    }
    let w = StudentWeights::from_parts_with(&o.backbone, o.lora.as_deref(), &o.heads, &load)?;
    w.write_packed(&o.output, o.dtype)?;
    let b = &w.config.backbone;
    let h = &w.config.heads;
    println!(
        "wrote {}: ViT D={} L={} heads={} registers={} patch={}, input {}x{}, grid {}x{}, C'={}, {}",
        o.output.display(),
        b.hidden_size,
        b.num_hidden_layers,
        b.num_attention_heads,
        b.num_register_tokens,
        b.patch_size,
        h.image_h,
        h.image_w,
        h.grid_h,
        h.grid_w,
        h.channels,
        match &w.config.lora {
            Some(l) => format!("LoRA merged into {} modules", l.modules),
            None => "no LoRA".to_string(),
        }
    );
    Ok(())
}
