//! The `travpro` command line: `info`, `convert`, `score`.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use std::path::PathBuf;
use std::process::ExitCode;
use travpro::gpu::{self, Gpu};
use travpro::model::{Site, Student, StudentWeights};
use travpro::pipeline::{inputs, output::SaveSet, score};

#[derive(Parser)]
#[command(
    name = "travpro",
    version,
    about = "TravPro terrain-preference inference on any GPU (wgpu)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum DType {
    F32,
    F16,
}

#[derive(Subcommand)]
enum Command {
    /// List GPU adapters with their backend, features and limits (honours WGPU_BACKEND, WGPU_ADAPTER_NAME).
    Info,
    /// Pack a transformers backbone + PEFT LoRA (merged) + heads file into one model file.
    Convert {
        /// transformers DINOv3ViTModel directory (config.json, *.safetensors)
        #[arg(long)]
        backbone: PathBuf,
        /// PEFT LoRA directory (adapter_config.json, adapter_model.safetensors); omit for a plain backbone
        #[arg(long)]
        lora: Option<PathBuf>,
        /// heads.safetensors (proj, nonground, preference; grid and image size in its metadata)
        #[arg(long)]
        heads: PathBuf,
        /// storage type of the packed weights
        #[arg(long, value_enum, default_value = "f32")]
        dtype: DType,
        /// output model file
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Score images: writes the preference map d, the non-ground map π and an overlay per image.
    Score {
        /// packed model (from `travpro convert`); default: the embedded untrained demo model
        #[arg(long)]
        model: Option<PathBuf>,
        /// site adapter (residual.weight, residual.bias): d′ = d + residual(φ)
        #[arg(long)]
        adapter: Option<PathBuf>,
        /// output directory (mirrors the inputs' relative paths)
        #[arg(short, long)]
        output: PathBuf,
        /// comma-separated outputs: preference, nonground, png, features
        #[arg(long, default_value = "preference,nonground,png")]
        save: SaveSet,
        /// images per GPU batch
        #[arg(long, default_value_t = 4)]
        batch: usize,
        /// no progress bar
        #[arg(long, short)]
        quiet: bool,
        /// image files or directories (walked recursively for .png, .jpg, .jpeg)
        #[arg(required = true)]
        inputs: Vec<PathBuf>,
    },
}

/// Usage or model error: exit 2. Some inputs failed: exit 1.
enum Failure {
    Fatal(anyhow::Error),
    Inputs,
}

impl From<anyhow::Error> for Failure {
    fn from(e: anyhow::Error) -> Failure {
        Failure::Fatal(e)
    }
}

fn load_model(path: Option<&PathBuf>) -> Result<StudentWeights> {
    match path {
        Some(p) => StudentWeights::read_packed(p),
        None => {
            eprintln!("travpro: no --model given: using the embedded demo model (untrained: its maps mean nothing)");
            StudentWeights::parse_packed(travpro::DEMO_MODEL, "embedded demo model")
        }
    }
}

fn run(cli: Cli) -> Result<(), Failure> {
    match cli.command {
        Command::Info => {
            print!("{}", gpu::info_report());
            Ok(())
        }
        Command::Convert {
            backbone,
            lora,
            heads,
            dtype,
            output,
        } => {
            let w = StudentWeights::from_parts(&backbone, lora.as_deref(), &heads)?;
            let dt = match dtype {
                DType::F32 => safetensors::Dtype::F32,
                DType::F16 => safetensors::Dtype::F16,
            };
            w.write_packed(&output, dt)?;
            let b = &w.config.backbone;
            let h = &w.config.heads;
            println!(
                "wrote {}: ViT D={} L={} heads={} registers={} patch={}, input {}x{}, grid {}x{}, C'={}, {}",
                output.display(),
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
        Command::Score {
            model,
            adapter,
            output,
            save,
            batch,
            quiet,
            inputs,
        } => {
            if batch == 0 {
                return Err(anyhow::anyhow!("--batch must be at least 1").into());
            }
            let (jobs, walk_problems) = inputs::collect(&inputs, &output)?;
            let weights = load_model(model.as_ref())?;
            let site = match &adapter {
                Some(p) => {
                    let s = Site::read(p, weights.config.heads.channels)?;
                    if let Some(fp) = s.metadata.get("model") {
                        let ours = weights.fingerprint();
                        if *fp != ours {
                            eprintln!("travpro: warning: {} was fit on another model ({fp}); this one is {ours}", p.display());
                        }
                    }
                    Some(s)
                }
                None => None,
            };
            let gpu = Gpu::new()?;
            let mut student =
                Student::new(gpu.clone(), &weights).context("loading the model onto the GPU")?;
            student.set_site(site.as_ref())?;
            std::fs::create_dir_all(&output).with_context(|| {
                format!("{}: cannot create the output directory", output.display())
            })?;
            for p in &walk_problems {
                eprintln!("travpro: skipped {p}");
            }
            if jobs.is_empty() {
                eprintln!("travpro: no images found in the inputs");
            }
            let opts = score::ScoreOptions {
                save,
                batch,
                progress: !quiet,
            };
            let summary = score::score(&mut student, &jobs, &opts);
            let failed = summary.failed.len() + walk_problems.len();
            println!(
                "scored {} images in {:.2} s ({:.2} images/s) on {}{}",
                summary.scored,
                summary.seconds,
                summary.images_per_second(),
                gpu.describe(),
                if failed > 0 {
                    format!("; {failed} failed")
                } else {
                    String::new()
                }
            );
            if failed > 0 {
                Err(Failure::Inputs)
            } else {
                Ok(())
            }
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(Failure::Inputs) => ExitCode::from(1),
        Err(Failure::Fatal(e)) => {
            eprintln!("travpro: error: {e:#}");
            ExitCode::from(2)
        }
    }
}
