//! The `travpro` command line: `info`, `convert`, `score`, `eval`, `adapt`, `teacher`, `teacher-norm`.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use std::path::PathBuf;
use std::process::ExitCode;
use travpro::gpu::{self, Gpu};
use travpro::model::adapt::{self, AdaptOptions};
use travpro::model::teacher::DEFAULT_CHUNK_TOKENS;
use travpro::model::weights::Load;
use travpro::model::InputSize;
use travpro::model::{
    Bank, GemmPath, PrecisionChoice, Site, Student, StudentOptions, StudentWeights, Teacher, Tile,
};
use travpro::pipeline::evaluate::{self, Request};
use travpro::pipeline::output::{self, SaveSet};
use travpro::pipeline::pairs;
use travpro::pipeline::{bag, bench, inputs, score, teacher, tokens};

#[derive(Parser)]
#[command(
    name = "travpro",
    version,
    about = "TravPro terrain-preference inference on any GPU (wgpu)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// GPU adapter number, as `travpro info` numbers them under the same WGPU_BACKEND
    /// (default: WGPU_ADAPTER_NAME, else the first discrete, integrated, other, virtual, CPU
    /// adapter by WGPU_POWER_PREF)
    #[arg(long, global = true, value_name = "N")]
    gpu: Option<usize>,
}

/// Where the model comes from, and how it is checked.
#[derive(clap::Args)]
struct ModelArg {
    /// packed model (from `travpro convert`); default: the embedded untrained demo model
    #[arg(long)]
    model: Option<PathBuf>,
    /// skip the NaN/Inf scan of the weights at load (shapes and bounds are always checked)
    #[arg(long)]
    no_check_finite: bool,
    /// GEMM precision: f32, f16 (f16 weights, f32 accumulation; needs SHADER_F16) or auto
    #[arg(long, default_value = "f32")]
    precision: PrecisionChoice,
    /// run the student at HxW pixels (multiples of the patch size) instead of the model's own
    /// input size: the same output grid at another resolution
    #[arg(long, value_name = "HxW")]
    input_size: Option<InputSize>,
}

impl ModelArg {
    /// The student on `gpu` at the asked precision.
    fn student(&self, gpu: std::sync::Arc<Gpu>, weights: &StudentWeights) -> Result<Student> {
        let precision = self.precision.resolve(&gpu);
        Student::with_precision(gpu, weights, precision).context("loading the model onto the GPU")
    }

    fn load(&self) -> Result<StudentWeights> {
        let opts = Load {
            check_finite: !self.no_check_finite,
        };
        let mut w = match &self.model {
            Some(p) => StudentWeights::read_packed_with(p, &opts)?,
            None => {
                eprintln!("travpro: no --model given: using the embedded demo model (untrained: its maps mean nothing)");
                StudentWeights::parse_packed(travpro::DEMO_MODEL, "embedded demo model")?
            }
        };
        if let Some(size) = self.input_size {
            size.apply(&mut w)?;
        }
        Ok(w)
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum DType {
    F32,
    F16,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum TeacherSave {
    Alpha,
}

/// `score`'s options for ROS 2 bags (.mcap inputs).
#[derive(clap::Args, Debug)]
struct BagArgs {
    /// bag topic to score (repeatable; default: every sensor_msgs/msg/Image and
    /// CompressedImage topic)
    #[arg(long = "topic", value_name = "TOPIC")]
    topics: Vec<String>,
    /// score every N-th message of each topic
    #[arg(long, default_value_t = 1, value_name = "N")]
    every: usize,
    /// skip messages logged less than this many seconds after the bag's first message
    #[arg(long, value_name = "SECONDS")]
    start: Option<f64>,
    /// stop at messages logged this many seconds after the bag's first message
    #[arg(long, value_name = "SECONDS")]
    end: Option<f64>,
    /// also write the maps (32FC1 Image) and overlays (png CompressedImage) of every bag message
    /// into this MCAP file, with the camera message's header
    #[arg(long, value_name = "FILE")]
    mcap_out: Option<PathBuf>,
}

impl BagArgs {
    fn options(&self) -> Result<bag::BagOptions> {
        if self.every == 0 {
            anyhow::bail!("--every must be at least 1");
        }
        for (name, v) in [("--start", self.start), ("--end", self.end)] {
            if v.is_some_and(|v| !v.is_finite() || v < 0.0) {
                anyhow::bail!("{name} must be a number of seconds >= 0");
            }
        }
        if let (Some(s), Some(e)) = (self.start, self.end) {
            if e <= s {
                anyhow::bail!("--end ({e}) must be after --start ({s})");
            }
        }
        Ok(bag::BagOptions {
            topics: self.topics.clone(),
            every: self.every,
            start: self.start,
            end: self.end,
        })
    }
}

#[derive(Subcommand)]
enum Command {
    /// List GPU adapters (numbered as --gpu takes them) with their backend, features and limits,
    /// and mark the one a command would use (honours --gpu, WGPU_BACKEND, WGPU_ADAPTER_NAME,
    /// WGPU_POWER_PREF).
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
        /// skip the NaN/Inf scan of the weights
        #[arg(long)]
        no_check_finite: bool,
        /// output model file
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Score images: writes the preference map d, the non-ground map π and an overlay per image.
    Score {
        #[command(flatten)]
        model: ModelArg,
        /// site adapter (residual.weight, residual.bias): d′ = d + residual(φ)
        #[arg(long)]
        adapter: Option<PathBuf>,
        /// output directory (mirrors the inputs' relative paths)
        #[arg(short, long)]
        output: PathBuf,
        /// comma-separated outputs: preference, nonground, png, features
        #[arg(long, default_value = "preference,nonground,png")]
        save: SaveSet,
        /// overlay colour scale: per-image (each image's min..max of d) or fixed:LO,HI (one
        /// scale for every image, so overlays compare)
        #[arg(
            long,
            default_value = "per-image",
            value_name = "per-image|fixed:LO,HI"
        )]
        scale: output::Scale,
        /// no legend band (colour bar and π ramp) below the overlay
        #[arg(long)]
        no_legend: bool,
        /// images per GPU batch
        #[arg(long, default_value_t = 4)]
        batch: usize,
        /// no progress bar
        #[arg(long, short)]
        quiet: bool,
        /// skip images whose requested outputs all exist (resume a killed job)
        #[arg(long)]
        skip_existing: bool,
        /// score only shard K of N (0 <= K < N): a stable split by output path, for array jobs
        #[arg(long, value_name = "K/N")]
        shard: Option<inputs::Shard>,
        /// stop at the first image that fails
        #[arg(long)]
        fail_fast: bool,
        #[command(flatten)]
        bags: BagArgs,
        /// image files or directories (walked recursively for .png, .jpg, .jpeg), and ROS 2
        /// bags (.mcap files)
        #[arg(required = true)]
        inputs: Vec<PathBuf>,
    },
    /// Check travpro on this adapter: parity with PyTorch on embedded fixtures (f32; f16 and
    /// cooperative matrices where offered), then a timed forward. Exit 0 only if every check that
    /// ran passed.
    Selftest {
        /// parity checks and a demo-model timing only (seconds, even on a CPU driver)
        #[arg(long)]
        quick: bool,
        /// the model timed: a packed model file, `demo`, or `vitb16-512` (synthetic DINOv3
        /// ViT-B/16 at 512²; the default without --quick)
        #[arg(long)]
        model: Option<String>,
        /// time the model at HxW pixels instead of its own input size
        #[arg(long, value_name = "HxW")]
        input_size: Option<InputSize>,
        /// print the report as JSON
        #[arg(long)]
        json: bool,
    },
    /// Benchmark the student: startup, latency p50/p90, images/s, GPU time and GFLOP/s per kernel family.
    ///
    /// Defaults: the ViT-B/16 model at 512² (`--model vitb16-512`: minutes on a CPU adapter such
    /// as lavapipe; `--model demo` for a quick look) and `--precision auto` (f16 where the
    /// adapter has SHADER_F16, lavapipe included), unlike score/eval/adapt, which default to f32.
    Bench {
        /// a packed model file, `demo` (the embedded one), or a named synthetic configuration
        /// with seeded random weights: `vitb16-512` (DINOv3 ViT-B/16 at 512², grid 15×28, C′ 64;
        /// the default)
        #[arg(long)]
        model: Option<String>,
        /// time the model at HxW pixels (multiples of the patch size) instead of its own input
        #[arg(long, value_name = "HxW")]
        input_size: Option<InputSize>,
        /// batch sizes, comma-separated
        #[arg(long, default_value = "1", value_delimiter = ',')]
        batch: Vec<usize>,
        /// f32, f16 (needs SHADER_F16) or auto (f16 where the adapter has it; the bench's
        /// default, where score/eval/adapt default to f32)
        #[arg(long, default_value = "auto")]
        precision: PrecisionChoice,
        /// GEMM kernels: portable, coop (cooperative matrices, f16) or auto (coop where offered
        /// and the precision is f16, else portable)
        #[arg(long, default_value = "portable")]
        gemm: GemmPath,
        /// portable GEMM tile: auto, legacy64, 64x64, 128x64 or 128x128
        #[arg(long, default_value = "auto", value_parser = parse_tile)]
        tile: Tile,
        /// timed batches per batch size
        #[arg(long, default_value_t = 10)]
        iters: usize,
        /// untimed batches first
        #[arg(long, default_value_t = 2)]
        warmup: usize,
        /// profiled runs per batch size (timestamps per launch; the fastest of each is kept)
        #[arg(long, default_value_t = 3)]
        profile_reps: usize,
        /// skip the startup measurement (it compiles every kernel twice)
        #[arg(long)]
        no_startup: bool,
        /// print the report as JSON
        #[arg(long)]
        json: bool,
    },
    /// Pairwise ranking accuracy on ordered region pairs, and the pixel AUROC of π.
    Eval {
        #[command(flatten)]
        model: ModelArg,
        /// site adapter whose d′ is evaluated
        #[arg(long)]
        adapter: Option<PathBuf>,
        /// pair file (JSONL: {"pos": REGION, "neg": REGION, "relation": "..."})
        #[arg(long, required_unless_present = "nonground")]
        pairs: Option<PathBuf>,
        /// non-ground file (JSONL: {"image": PATH, "mask": PNG}, non-zero = non-ground)
        #[arg(long)]
        nonground: Option<PathBuf>,
        /// print one JSON object instead of the table
        #[arg(long)]
        json: bool,
        /// images per GPU batch
        #[arg(long, default_value_t = 4)]
        batch: usize,
        /// refuse image and mask paths outside this directory
        #[arg(long)]
        root: Option<PathBuf>,
    },
    /// Fit a site adapter d′ = d + wᵀφ + b from a few target pairs (the student stays frozen).
    Adapt {
        #[command(flatten)]
        model: ModelArg,
        /// TRAIN pairs (JSONL), the only ones with a gradient
        #[arg(long)]
        pairs: PathBuf,
        /// VAL pairs (JSONL): pick the step to keep
        #[arg(long)]
        val: PathBuf,
        /// output site file
        #[arg(short, long)]
        output: PathBuf,
        /// weight β of the penalty ⟨(wᵀφ + b)²⟩ over the target frames' cells
        #[arg(long, default_value_t = 0.1)]
        beta: f64,
        /// AdamW learning rate
        #[arg(long, default_value_t = 0.05)]
        lr: f64,
        /// AdamW steps
        #[arg(long, default_value_t = 300)]
        steps: usize,
        /// AdamW decoupled weight decay
        #[arg(long, default_value_t = 0.0)]
        weight_decay: f64,
        /// TRAIN pairs per step, sampled with --seed (default: all pairs every step)
        #[arg(long)]
        batch_pairs: Option<usize>,
        /// seed of the pair sampling
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// print the result and the VAL curve as JSON
        #[arg(long)]
        json: bool,
        /// images per GPU batch
        #[arg(long, default_value_t = 4)]
        batch: usize,
        /// refuse image and mask paths outside this directory
        #[arg(long)]
        root: Option<PathBuf>,
    },
    /// Teacher maps d̂ from VLM patch tokens through a prototype bank: OUT/<stem>.teacher.npy.
    Teacher {
        /// bank.safetensors: bank [K, C], token_mean [C], token_std [C], scores [K], log_tau,
        /// map_mean, map_std [1]
        #[arg(long)]
        bank: PathBuf,
        /// output directory (mirrors the inputs' relative paths)
        #[arg(short, long)]
        output: PathBuf,
        /// extra outputs: alpha (the soft assignments, <stem>.alpha.npy [.., K])
        #[arg(long, value_enum, value_delimiter = ',')]
        save: Vec<TeacherSave>,
        /// prototype usage, effective number of prototypes and the Bhattacharyya matrix
        /// between inputs: OUT/stats.json and a table
        #[arg(long)]
        stats: bool,
        /// directory of ground masks (npy bool [h, w] or [N, h, w], same relative stem as the
        /// tokens): the statistics count ground tokens only
        #[arg(long)]
        ground_masks: Option<PathBuf>,
        /// tokens per GPU chunk (bounds memory; lowered to what the adapter binds)
        #[arg(long, default_value_t = DEFAULT_CHUNK_TOKENS)]
        chunk_tokens: usize,
        /// skip inputs whose outputs all exist (resume a killed job; not with --stats)
        #[arg(long, conflicts_with = "stats")]
        skip_existing: bool,
        /// process only shard K of N (0 <= K < N), split by output path (not with --stats)
        #[arg(long, value_name = "K/N", conflicts_with = "stats")]
        shard: Option<inputs::Shard>,
        /// stop at the first input that fails
        #[arg(long)]
        fail_fast: bool,
        /// token files (safetensors `tokens` or .npy, [h, w, C] or [N, h, w, C]) or directories
        /// (walked recursively for .safetensors, .npy)
        #[arg(required = true)]
        inputs: Vec<PathBuf>,
    },
    /// Corpus statistics for a bank: token_mean, token_std (ddof = 0) over all tokens; with
    /// --bank, also map_mean, map_std of f over ground tokens, written as a complete bank.
    TeacherNorm {
        /// output safetensors file
        #[arg(short, long)]
        output: PathBuf,
        /// a bank with bank [K, C], scores [K], log_tau [1] (its statistics, if any, are
        /// replaced): the output is then a complete bank
        #[arg(long)]
        bank: Option<PathBuf>,
        /// directory of ground masks: map_mean/map_std over ground tokens only
        #[arg(long)]
        ground_masks: Option<PathBuf>,
        /// tokens per chunk
        #[arg(long, default_value_t = DEFAULT_CHUNK_TOKENS)]
        chunk_tokens: usize,
        /// token files or directories
        #[arg(required = true)]
        inputs: Vec<PathBuf>,
    },
    /// Cluster ground tokens into a prototype bank (Lloyd's k-means on the GPU): a partial bank
    /// that fit-teacher completes.
    Bank(BankArgs),
    /// Fit the teacher's readout (u, log τ) to ordered region pairs, then m, σ_f: a complete bank.
    FitTeacher(FitTeacherArgs),
    /// Non-ground PNG masks → ground .npy masks at a token grid (majority vote, ties non-ground).
    GridMasks(GridMasksArgs),
    /// Write every kernel travpro builds (each op × variant, as the device receives it) into a
    /// directory, one `<key>.wgsl` each; no GPU needed.
    Kernels {
        /// output directory
        #[arg(long)]
        dump: PathBuf,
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

/// Reads a site file for `weights`, warning when it was fit on another model.
fn load_site(path: &std::path::Path, weights: &StudentWeights) -> Result<Site> {
    let s = Site::read(path, weights.config.heads.channels)?;
    if let Some(fp) = s.metadata.get("model") {
        let ours = weights.fingerprint();
        if *fp != ours {
            eprintln!(
                "travpro: warning: {} was fit on another model ({fp}); this one is {ours}",
                path.display()
            );
        }
    }
    Ok(s)
}

fn print_errors(errors: &[pairs::LineError]) {
    let mut sorted: Vec<&pairs::LineError> = errors.iter().collect();
    sorted.sort_by(|a, b| (&a.file, a.line).cmp(&(&b.file, b.line)));
    // one file read twice (the same --pairs and --val) reports each bad line once
    sorted.dedup_by(|a, b| a.file == b.file && a.line == b.line && a.message == b.message);
    for e in sorted {
        eprintln!("travpro: skipped {e}");
    }
}

/// Token files under the inputs, less any under the ground-mask directory.
fn token_jobs(
    inputs: &[PathBuf],
    out: &std::path::Path,
    masks: Option<&PathBuf>,
) -> Result<(Vec<inputs::Job>, Vec<String>)> {
    if let Some(m) = masks {
        if !m.is_dir() {
            anyhow::bail!("--ground-masks {}: not a directory", m.display());
        }
    }
    let (mut jobs, problems) = inputs::collect_with(inputs, out, inputs::TOKEN_EXTENSIONS)?;
    if let Some(m) = masks.and_then(|m| m.canonicalize().ok()) {
        jobs.retain(|j| !j.input.canonicalize().is_ok_and(|p| p.starts_with(&m)));
    }
    Ok((jobs, problems))
}

/// Whether `teacher-norm --bank` keeps the bank's token statistics: yes when the bank records
/// the hash of the statistics it was clustered with (`travpro bank`); a bank whose statistics
/// no longer match that hash is refused.
fn keep_bank_stats(b: &Bank) -> Result<bool> {
    match b.metadata.get("stats_hash") {
        None => Ok(false),
        Some(h) if *h == travpro::model::bank::stats_hash(&b.token_mean, &b.token_std) => Ok(true),
        Some(h) => anyhow::bail!(
            "the bank's token_mean/token_std do not match the stats_hash {h} it was clustered with"
        ),
    }
}

fn run_teacher_norm(
    output: PathBuf,
    bank: Option<PathBuf>,
    ground_masks: Option<PathBuf>,
    chunk_tokens: usize,
    inputs: Vec<PathBuf>,
) -> Result<()> {
    use anyhow::bail;
    if chunk_tokens == 0 {
        bail!("--chunk-tokens must be at least 1");
    }
    let (jobs, problems) = token_jobs(&inputs, std::path::Path::new(""), ground_masks.as_ref())?;
    if let Some(p) = problems.first() {
        bail!("{p}");
    }
    {
        let mut read: Vec<&std::path::Path> = jobs.iter().map(|j| j.input.as_path()).collect();
        read.extend(bank.as_deref());
        inputs::refuse_output_is_input(&output, &read)?;
    }
    if jobs.is_empty() {
        bail!("no token files found in the inputs");
    }
    let partial = match &bank {
        Some(p) => Some(Bank::read_partial(p)?),
        None => None,
    };
    // every file must open and agree on C before any statistic: a partial corpus would give
    // other statistics
    let mut files = Vec::new();
    for j in &jobs {
        files.push(tokens::TokenFile::open(&j.input)?);
    }
    let c = partial.as_ref().map_or(files[0].channels(), |b| b.c);
    let of = if partial.is_some() {
        "the bank".to_string()
    } else {
        format!("the first token file ({})", files[0].path.display())
    };
    for f in &files {
        teacher::check_channels(f, c, &of)?;
    }
    let m = teacher::token_moments(&files, chunk_tokens)?;
    let mean: Vec<f32> = m.mean.iter().map(|&v| v as f32).collect();
    let std: Vec<f32> = m.std().iter().map(|&v| v as f32).collect();
    let mut meta = std::collections::HashMap::new();
    meta.insert("tokens".to_string(), m.n.to_string());
    meta.insert("inputs".to_string(), files.len().to_string());
    meta.insert("ddof".to_string(), "0".to_string());
    let out_tensors: Vec<(&str, Vec<usize>, Vec<f32>)>;
    let summary;
    match partial {
        None => {
            if ground_masks.is_some() {
                eprintln!(
                    "travpro: warning: --ground-masks only matters with --bank (map_mean, map_std)"
                );
            }
            if let Some(i) = std.iter().position(|&s| s <= 0.0) {
                eprintln!("travpro: warning: channel {i} is constant over the corpus (token_std 0): a bank needs token_std > 0");
            }
            summary = format!("{} tokens, C = {c}", m.n);
            out_tensors = vec![("token_mean", vec![c], mean), ("token_std", vec![c], std)];
        }
        Some(mut b) => {
            if let Some(i) = std.iter().position(|&s| s <= 0.0) {
                bail!("channel {i} is constant over the corpus (token_std 0): the teacher divides by token_std");
            }
            // a bank from `travpro bank` was clustered in its statistics: keep them (new ones
            // would move B's space); any other bank takes the corpus's
            let kept = keep_bank_stats(&b)?;
            if kept {
                eprintln!(
                    "travpro: {} carries the statistics it was clustered with (stats_hash): kept; map_mean and map_std are computed in that space",
                    bank.as_ref().map_or(String::new(), |p| p.display().to_string())
                );
                meta.insert(
                    "stats_hash".to_string(),
                    travpro::model::bank::stats_hash(&b.token_mean, &b.token_std),
                );
            } else {
                b.token_mean = mean;
                b.token_std = std;
            }
            b.map_mean = 0.0;
            b.map_std = 1.0;
            let mut ground = Vec::new();
            for (j, f) in jobs.iter().zip(&files) {
                ground.push(match &ground_masks {
                    Some(d) => {
                        let p = teacher::mask_path(d, j, std::path::Path::new(""));
                        Some(
                            tokens::read_mask(&p)?
                                .for_grid(f.grid_shape(), &p.display().to_string())?,
                        )
                    }
                    None => None,
                });
            }
            let gpu = Gpu::new()?;
            let mut t =
                Teacher::new(gpu, &b, chunk_tokens).context("loading the bank onto the GPU")?;
            let fm = teacher::map_moments(&mut t, &files, &ground)?;
            if fm.n == 0 {
                bail!("no ground tokens in the masks: map_mean and map_std are undefined");
            }
            b.map_mean = fm.mean[0] as f32;
            b.map_std = fm.std()[0] as f32;
            if b.map_std <= 0.0 {
                bail!("f is constant over the ground tokens (map_std 0)");
            }
            meta.insert("ground_tokens".to_string(), fm.n.to_string());
            summary = format!(
                "{} tokens ({} counted for map_mean/map_std), K = {}, C = {c}, map_mean {:.6}, map_std {:.6}",
                m.n, fm.n, b.k, b.map_mean, b.map_std
            );
            out_tensors = b
                .tensors()
                .into_iter()
                .map(|(n, s, d)| (n, s, d.to_vec()))
                .collect();
        }
    }
    let views: Vec<(&str, Vec<usize>, &[f32])> = out_tensors
        .iter()
        .map(|(n, s, d)| (*n, s.clone(), &d[..]))
        .collect();
    travpro::model::weights::write_f32_tensors(&output, &views, meta)?;
    println!("wrote {}: {summary}", output.display());
    Ok(())
}

fn run(cli: Cli) -> Result<(), Failure> {
    let gpu_index = cli.gpu;
    gpu::select_gpu(gpu_index);
    match cli.command {
        Command::Selftest {
            quick,
            model,
            input_size,
            json,
        } => {
            let model =
                model.unwrap_or_else(|| if quick { "demo" } else { "vitb16-512" }.to_string());
            let weights = bench_weights(&model, input_size)?;
            gpu::request_coop_matrix(true);
            let gpu = Gpu::new()?;
            let report =
                travpro::pipeline::selftest::run(&gpu, &weights, &model, if quick { 2 } else { 5 });
            if json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&report).map_err(anyhow::Error::from)?
                );
            } else {
                print!("{}", travpro::pipeline::selftest::format(&report));
            }
            if report.passed() {
                Ok(())
            } else {
                Err(Failure::Inputs)
            }
        }
        Command::Bench {
            model,
            input_size,
            batch,
            precision,
            gemm,
            tile,
            iters,
            warmup,
            profile_reps,
            no_startup,
            json,
        } => {
            let model_given = model.is_some();
            let model = model.unwrap_or_else(|| "vitb16-512".to_string());
            let weights = bench_weights(&model, input_size)?;
            if gemm != GemmPath::Portable {
                gpu::request_coop_matrix(true);
            }
            let build = |gpu: std::sync::Arc<Gpu>| {
                let options = StudentOptions {
                    precision: precision.resolve(&gpu),
                    gemm,
                    tile,
                };
                Student::with_options(gpu, &weights, options)
            };
            let opts = bench::BenchOptions {
                batches: batch,
                iters,
                warmup,
                profile_reps,
            };
            let (startup, gpu, mut student) = if no_startup {
                let gpu = Gpu::new()?;
                let s = build(gpu.clone())?;
                (None, gpu, s)
            } else {
                let dir =
                    std::env::temp_dir().join(format!("travpro-bench-{}", std::process::id()));
                let r = bench::startup(&dir, &build);
                let _ = std::fs::remove_dir_all(&dir);
                let (s, g, st) = r?;
                (Some(s), g, st)
            };
            if !model_given && gpu.info.device_type == wgpu::DeviceType::Cpu {
                eprintln!(
                    "travpro: benchmarking ViT-B/16 at 512² (the default --model vitb16-512) on a CPU adapter: \
                     minutes per run; `travpro bench --model demo` is a quick look"
                );
            }
            let runs = bench::run(&mut student, &opts)?;
            let report = bench::BenchReport {
                adapter: gpu.describe(),
                model,
                input_size: format!(
                    "{}x{}",
                    student.config.heads.image_h, student.config.heads.image_w
                ),
                precision: student.precision().name().to_string(),
                gemm: student.gemm_path(),
                startup,
                weight_bytes: student.weight_bytes(),
                runs,
                note: bench::cpu_adapter_note(&gpu),
            };
            if json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&report).map_err(anyhow::Error::from)?
                );
            } else {
                print!("{}", bench::format(&report));
            }
            Ok(())
        }
        Command::Info => {
            let (report, chosen) = gpu::info_report(gpu_index)?;
            print!("{report}");
            chosen.context("no adapter would be used")?;
            Ok(())
        }
        Command::Convert {
            backbone,
            lora,
            heads,
            dtype,
            no_check_finite,
            output,
        } => {
            let load = Load {
                check_finite: !no_check_finite,
            };
            {
                let mut read: Vec<PathBuf> = vec![heads.clone()];
                for d in std::iter::once(&backbone).chain(lora.as_ref()) {
                    if let Ok(entries) = std::fs::read_dir(d) {
                        read.extend(entries.flatten().map(|e| e.path()));
                    }
                }
                let read: Vec<&std::path::Path> = read.iter().map(|p| p.as_path()).collect();
                inputs::refuse_output_is_input(&output, &read)?;
            }
            let w = StudentWeights::from_parts_with(&backbone, lora.as_deref(), &heads, &load)?;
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
            scale,
            no_legend,
            batch,
            quiet,
            skip_existing,
            shard,
            fail_fast,
            bags: bag_args,
            inputs,
        } => {
            if batch == 0 {
                return Err(anyhow::anyhow!("--batch must be at least 1").into());
            }
            let (bag_paths, inputs): (Vec<PathBuf>, Vec<PathBuf>) =
                inputs.into_iter().partition(|p| bag::is_bag(p));
            if bag_args.mcap_out.is_some() && bag_paths.is_empty() {
                return Err(anyhow::anyhow!("--mcap-out needs a .mcap input").into());
            }
            let (mut jobs, mut walk_problems) = inputs::collect(&inputs, &output)?;
            let (bag_jobs, bags, bag_problems) =
                bag::collect(&bag_paths, &output, &bag_args.options()?);
            jobs.extend(bag_jobs);
            walk_problems.extend(bag_problems);
            let kinds = save.kinds();
            inputs::refuse_overwrite(&jobs, &kinds, &[])?;
            let found = jobs.len();
            let jobs = inputs::select(
                jobs,
                &output,
                shard,
                skip_existing.then_some(&kinds[..]),
                "score",
            );
            let weights = model.load()?;
            let site = adapter
                .as_deref()
                .map(|p| load_site(p, &weights))
                .transpose()?;
            let gpu = Gpu::new()?;
            let mut student = model.student(gpu.clone(), &weights)?;
            student.set_site(site.as_ref())?;
            std::fs::create_dir_all(&output).with_context(|| {
                format!("{}: cannot create the output directory", output.display())
            })?;
            for p in &walk_problems {
                eprintln!("travpro: skipped {p}");
            }
            if found == 0 {
                eprintln!("travpro: no images found in the inputs");
            }
            let opts = score::ScoreOptions {
                save,
                overlay: output::OverlayOptions {
                    scale,
                    legend: !no_legend,
                },
                batch,
                progress: !quiet,
                fail_fast,
            };
            let mut writer = bag_args
                .mcap_out
                .as_deref()
                .map(|p| bag::BagWriter::create(p, &bags, opts.overlay))
                .transpose()?;
            let summary = score::score_with(
                &mut student,
                &jobs,
                &opts,
                &mut bag::BagDecoder::new(&bags),
                writer.as_mut().map(|w| w as &mut dyn score::Sink),
            );
            if let Some(w) = writer {
                w.finish()?;
            }
            let failed = summary.failed.len() + walk_problems.len();
            println!(
                "scored {} in {:.2} s ({:.2} images/s) on {}{}",
                inputs::count(summary.scored, "image"),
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
                // each failure was printed once, as it happened
                eprintln!("travpro: {failed} failed: each is listed above as \"skipped\"");
                if fail_fast {
                    eprintln!("travpro: stopped at the first failure (--fail-fast)");
                }
                Err(Failure::Inputs)
            } else {
                Ok(())
            }
        }
        Command::Eval {
            model,
            adapter,
            pairs: pairs_file,
            nonground,
            json,
            batch,
            root,
        } => {
            let weights = model.load()?;
            let site = adapter
                .as_deref()
                .map(|p| load_site(p, &weights))
                .transpose()?;
            let (pair_list, mut errors) = match &pairs_file {
                Some(p) => pairs::read_pairs_in(p, root.as_deref())?,
                None => (vec![], vec![]),
            };
            let unparsed = errors.len();
            let (ng, ng_errors) = match &nonground {
                Some(p) => pairs::read_nonground_in(p, root.as_deref())?,
                None => (vec![], vec![]),
            };
            errors.extend(ng_errors);
            let mut student = model.student(Gpu::new()?, &weights)?;
            student.set_site(site.as_ref())?;
            let req = Request {
                sets: vec![&pair_list],
                nonground: &ng,
                want_phi: false,
                moments_of: None,
                batch,
            };
            let ev = evaluate::evaluate(&mut student, &req);
            let pairs_path = pairs_file.clone().unwrap_or_default();
            let rep = evaluate::report(&pairs_path, &pair_list, &ev.summaries[0]);
            errors.extend(rep.errors.iter().cloned());
            errors.extend(evaluate::with_file(
                ev.nonground_errors,
                nonground.as_deref().unwrap_or(std::path::Path::new("")),
            ));
            print_errors(&errors);
            let auroc = match &ev.auroc {
                Some(Ok(a)) => Some(*a),
                Some(Err(e)) => {
                    eprintln!("travpro: non-ground AUROC: {e}");
                    errors.push(pairs::LineError {
                        file: nonground.clone().unwrap_or_default(),
                        line: 0,
                        message: e.clone(),
                    });
                    None
                }
                None => None,
            };
            let skipped = rep.skipped + unparsed;
            if json {
                let relations: serde_json::Map<String, serde_json::Value> = rep
                    .relations
                    .iter()
                    .map(|(k, &(n, c))| {
                        (
                            k.clone(),
                            serde_json::json!({"pairs": n, "accuracy": c as f64 / n as f64}),
                        )
                    })
                    .collect();
                let out = serde_json::json!({
                    "pairs": rep.pairs,
                    "accuracy": rep.accuracy(),
                    "skipped": skipped,
                    "relations": relations,
                    "nonground_auroc": auroc.map(|a| a.auroc),
                });
                println!("{out}");
            } else {
                if pairs_file.is_some() {
                    println!(
                        "pairs: {} scored, {skipped} skipped, {}",
                        rep.pairs,
                        inputs::count(ev.frames, "image")
                    );
                    match rep.accuracy() {
                        Some(a) => {
                            println!("accuracy: {a:.4} ({}/{})", rep.correct, rep.pairs)
                        }
                        None => println!("accuracy: n/a (no pair was scored)"),
                    }
                    let width = rep.relations.keys().map(|k| k.len()).max().unwrap_or(0);
                    for (k, &(n, c)) in &rep.relations {
                        println!("  {k:width$}  {n:6} pairs  {:.4}", c as f64 / n as f64);
                    }
                }
                if let Some(a) = auroc {
                    println!(
                        "non-ground AUROC: {:.4} over {} pixels ({:.1}% non-ground)",
                        a.auroc,
                        a.positives + a.negatives,
                        100.0 * a.positives as f64 / (a.positives + a.negatives) as f64
                    );
                }
            }
            if errors.is_empty() {
                Ok(())
            } else {
                Err(Failure::Inputs)
            }
        }
        Command::Adapt {
            model,
            pairs: train_file,
            val,
            output,
            beta,
            lr,
            steps,
            weight_decay,
            batch_pairs,
            seed,
            json,
            batch,
            root,
        } => {
            let opts = AdaptOptions {
                beta,
                lr,
                steps,
                weight_decay,
                batch_pairs,
                seed,
            };
            opts.check()?;
            if batch == 0 {
                return Err(anyhow::anyhow!("--batch must be at least 1").into());
            }
            let (train, mut errors) = pairs::read_pairs_in(&train_file, root.as_deref())?;
            let (valp, val_errors) = pairs::read_pairs_in(&val, root.as_deref())?;
            errors.extend(val_errors);
            {
                let mut read: Vec<&std::path::Path> = vec![&train_file, &val];
                read.extend(model.model.as_deref());
                for p in train.iter().chain(&valp) {
                    read.push(&p.pos.image);
                    read.push(&p.neg.image);
                }
                inputs::refuse_output_is_input(&output, &read)?;
            }
            if train_file
                .canonicalize()
                .ok()
                .is_some_and(|t| val.canonicalize().ok() == Some(t))
            {
                eprintln!(
                    "travpro: warning: --pairs and --val are the same file ({}): the VAL accuracy then measures fit, not generalisation",
                    val.display()
                );
            }
            let weights = model.load()?;
            let mut student = model.student(Gpu::new()?, &weights)?;
            let req = Request {
                sets: vec![&train, &valp],
                nonground: &[],
                want_phi: true,
                moments_of: Some(0),
                batch,
            };
            let ev = evaluate::evaluate(&mut student, &req);
            for (file, set, sums) in [
                (&train_file, &train, &ev.summaries[0]),
                (&val, &valp, &ev.summaries[1]),
            ] {
                errors.extend(evaluate::report(file, set, sums).errors);
            }
            print_errors(&errors);
            let train_d = evaluate::pair_diffs(&ev.summaries[0]);
            let val_d = evaluate::pair_diffs(&ev.summaries[1]);
            if train_d.is_empty() || val_d.is_empty() {
                return Err(anyhow::anyhow!(
                    "adapt needs usable TRAIN and VAL pairs: {} TRAIN, {} VAL",
                    train_d.len(),
                    val_d.len()
                )
                .into());
            }
            let moments = ev.moments.expect("moments were requested");
            let fit = adapt::fit(&train_d, &val_d, &moments, &opts);
            let mut meta = std::collections::HashMap::new();
            for (k, v) in [
                ("model", weights.fingerprint()),
                ("train_pairs", train_d.len().to_string()),
                ("val_pairs", val_d.len().to_string()),
                ("val_accuracy_step0", format!("{}", fit.val_accuracy_step0)),
                ("val_accuracy", format!("{}", fit.val_accuracy)),
                ("step", fit.step.to_string()),
                ("fell_back", fit.fell_back.to_string()),
                ("beta", beta.to_string()),
                ("lr", lr.to_string()),
                ("steps", steps.to_string()),
                ("weight_decay", weight_decay.to_string()),
                ("seed", seed.to_string()),
            ] {
                meta.insert(k.to_string(), v);
            }
            let site = Site {
                weight: fit.weight.iter().map(|&v| v as f32).collect(),
                bias: fit.bias as f32,
                metadata: meta,
            };
            site.write(&output)?;
            if json {
                let curve: Vec<_> = fit
                    .curve
                    .iter()
                    .map(|c| serde_json::json!({"step": c.step, "loss": c.loss, "val_accuracy": c.val_accuracy}))
                    .collect();
                println!(
                    "{}",
                    serde_json::json!({
                        "train_pairs": train_d.len(), "val_pairs": val_d.len(),
                        "val_accuracy_step0": fit.val_accuracy_step0, "val_accuracy": fit.val_accuracy,
                        "step": fit.step, "fell_back": fit.fell_back, "output": output.display().to_string(),
                        "curve": curve,
                    })
                );
            } else {
                println!(
                    "TRAIN: {}, VAL: {}, {}",
                    inputs::count(train_d.len(), "pair"),
                    inputs::count(val_d.len(), "pair"),
                    inputs::count(ev.frames, "frame")
                );
                let every = (steps / 10).max(1);
                println!("  step      loss   VAL acc");
                for c in fit
                    .curve
                    .iter()
                    .filter(|c| c.step % every == 0 || c.step == fit.step)
                {
                    let mark = if c.step == fit.step { "  <- kept" } else { "" };
                    println!(
                        "  {:4}  {:8.4}   {:.4}{mark}",
                        c.step, c.loss, c.val_accuracy
                    );
                }
                if fit.fell_back {
                    println!(
                        "no step beat step 0 on VAL ({:.4}): wrote w = 0, b = 0 to {}",
                        fit.val_accuracy_step0,
                        output.display()
                    );
                } else {
                    println!(
                        "kept step {}: VAL accuracy {:.4} -> {:.4}; wrote {}",
                        fit.step,
                        fit.val_accuracy_step0,
                        fit.val_accuracy,
                        output.display()
                    );
                }
            }
            if errors.is_empty() {
                Ok(())
            } else {
                Err(Failure::Inputs)
            }
        }
        Command::Teacher {
            bank,
            output,
            save,
            stats,
            ground_masks,
            chunk_tokens,
            skip_existing,
            shard,
            fail_fast,
            inputs,
        } => {
            let jobs = JobChoice {
                skip_existing,
                shard,
                fail_fast,
            };
            run_teacher(
                bank,
                output,
                save,
                stats,
                ground_masks,
                chunk_tokens,
                jobs,
                inputs,
            )
        }
        Command::TeacherNorm {
            output,
            bank,
            ground_masks,
            chunk_tokens,
            inputs,
        } => Ok(run_teacher_norm(
            output,
            bank,
            ground_masks,
            chunk_tokens,
            inputs,
        )?),
        Command::Bank(a) => run_bank(a),
        Command::FitTeacher(a) => run_fit_teacher(a),
        Command::GridMasks(a) => run_grid_masks(a),
        Command::Kernels { dump } => {
            let n = travpro::ops::dump_kernels(&dump)?;
            println!("{n} kernels written to {}", dump.display());
            Ok(())
        }
    }
}

/// `--skip-existing`, `--shard`, `--fail-fast` of a batch command.
struct JobChoice {
    skip_existing: bool,
    shard: Option<inputs::Shard>,
    fail_fast: bool,
}

#[allow(clippy::too_many_arguments)]
fn run_teacher(
    bank_path: PathBuf,
    output: PathBuf,
    save: Vec<TeacherSave>,
    stats: bool,
    ground_masks: Option<PathBuf>,
    chunk_tokens: usize,
    choice: JobChoice,
    inputs: Vec<PathBuf>,
) -> Result<(), Failure> {
    if chunk_tokens == 0 {
        return Err(anyhow::anyhow!("--chunk-tokens must be at least 1").into());
    }
    let (jobs, walk_problems) = token_jobs(&inputs, &output, ground_masks.as_ref())?;
    let mut kinds = vec![".teacher.npy"];
    if save.contains(&TeacherSave::Alpha) {
        kinds.push(".alpha.npy");
    }
    let stats_path = output.join("stats.json");
    inputs::refuse_overwrite(
        &jobs,
        &kinds,
        if stats {
            std::slice::from_ref(&stats_path)
        } else {
            &[]
        },
    )?;
    let found = jobs.len();
    let jobs = inputs::select(
        jobs,
        &output,
        choice.shard,
        choice.skip_existing.then_some(&kinds[..]),
        "do",
    );
    let bank = Bank::read(&bank_path)?;
    let gpu = Gpu::new()?;
    let mut t =
        Teacher::new(gpu.clone(), &bank, chunk_tokens).context("loading the bank onto the GPU")?;
    std::fs::create_dir_all(&output)
        .with_context(|| format!("{}: cannot create the output directory", output.display()))?;
    for p in &walk_problems {
        eprintln!("travpro: skipped {p}");
    }
    if found == 0 {
        eprintln!("travpro: no token files found in the inputs");
    }
    if t.chunk_tokens() != chunk_tokens {
        eprintln!(
            "travpro: --chunk-tokens {chunk_tokens}: using {} (a multiple of the kernel's 64-token block that fits one storage binding)",
            t.chunk_tokens()
        );
    }
    let opts = teacher::TeacherOptions {
        save_alpha: save.contains(&TeacherSave::Alpha),
        stats,
        ground_masks: ground_masks.clone(),
        fail_fast: choice.fail_fast,
    };
    let summary = teacher::teacher_all(&mut t, &jobs, &output, &opts, |p, msg| {
        eprintln!("travpro: skipped {}", inputs::with_path(p, msg))
    });
    let failed = summary.failed.len() + walk_problems.len();
    if stats {
        // with failures: "complete": false, every input in its place (exit 1)
        let json = teacher::stats_json_full(
            &bank_path.display().to_string(),
            bank.k,
            ground_masks.is_some(),
            &summary,
            &inputs,
            &walk_problems,
        );
        let text = serde_json::to_string_pretty(&json).context("encoding stats.json")?;
        travpro::util::write_atomic(&stats_path, text.as_bytes())?;
        print!("{}", teacher::stats_table(&summary.stats));
        if inputs.len() > 1 {
            println!("by input argument:");
            print!(
                "{}",
                teacher::stats_table(&teacher::arg_stats(&summary, &inputs, bank.k))
            );
        }
        if failed > 0 {
            eprintln!(
                "travpro: {} is incomplete (\"complete\": false): {} failed",
                stats_path.display(),
                inputs::count(failed, "input")
            );
        }
        println!("wrote {}", stats_path.display());
    }
    println!(
        "teacher: {}, {} tokens in {:.2} s ({:.0} tokens/s, {:.1} MB/s of token data) on {}, K = {}, C = {}, {} tokens per chunk{}",
        inputs::count(summary.done, "file"),
        summary.tokens,
        summary.seconds,
        summary.tokens_per_second(),
        if summary.seconds > 0.0 { summary.bytes as f64 / summary.seconds / 1e6 } else { 0.0 },
        gpu.describe(),
        bank.k,
        bank.c,
        t.chunk_tokens(),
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

/// `travpro bench --model`: a file, `demo`, or a named synthetic configuration.
fn bench_weights(model: &str, input_size: Option<InputSize>) -> Result<StudentWeights> {
    let mut w = named_weights(model)?;
    if let Some(size) = input_size {
        size.apply(&mut w)?;
    }
    Ok(w)
}

fn named_weights(model: &str) -> Result<StudentWeights> {
    match model {
        "vitb16-512" => {
            let cfg = travpro::model::synthetic::vitb16_512_config(64);
            travpro::model::synthetic::seeded_weights(&cfg, None)
        }
        "demo" => StudentWeights::parse_packed(travpro::DEMO_MODEL, "embedded demo model"),
        path => StudentWeights::read_packed(std::path::Path::new(path)).with_context(|| {
            format!("--model {path:?} is neither a model file nor one of: vitb16-512, demo")
        }),
    }
}

fn parse_tile(s: &str) -> Result<Tile, String> {
    match s.to_ascii_lowercase().as_str() {
        "auto" => Ok(Tile::Auto),
        "legacy64" | "legacy" => Ok(Tile::Legacy64),
        "64x64" => Ok(Tile::T64x64),
        "128x64" => Ok(Tile::T128x64),
        "128x128" => Ok(Tile::T128x128),
        _ => Err(format!(
            "unknown tile {s:?}: auto, legacy64, 64x64, 128x64 or 128x128"
        )),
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

/// `--missing-mask`: what a missing ground mask means.
#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum MissingMaskArg {
    /// every token of the file is ground (close-up images)
    Ground,
    /// exit 2, nothing written
    Error,
}

impl From<MissingMaskArg> for travpro::pipeline::bank::MissingMask {
    fn from(m: MissingMaskArg) -> Self {
        match m {
            MissingMaskArg::Ground => Self::Ground,
            MissingMaskArg::Error => Self::Error,
        }
    }
}

#[derive(clap::Args)]
struct BankArgs {
    /// token statistics (teacher-norm's output: token_mean, token_std)
    #[arg(long)]
    stats: PathBuf,
    /// output partial bank (bank, token_mean, token_std, scores = 0, log_tau = ln 0.1, counts)
    #[arg(short, long)]
    output: PathBuf,
    /// number of prototypes K (default 256, or the K of --init FILE)
    #[arg(long)]
    k: Option<usize>,
    /// Lloyd iterations at most
    #[arg(long, default_value_t = 100)]
    iters: usize,
    /// stop when inertia's relative decrease is below this (0: run every iteration)
    #[arg(long, default_value_t = 1e-4)]
    tol: f64,
    /// kmeans++ (scikit-learn's greedy seeding on --sample tokens) or a safetensors with bank [K, C]
    #[arg(long, default_value = "kmeans++")]
    init: String,
    /// seed of the sample and of k-means++
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// tokens sampled for k-means++
    #[arg(long, default_value_t = 262_144)]
    sample: usize,
    /// directory of ground masks (teacher-norm's naming rule): only ground tokens are clustered
    #[arg(long)]
    ground_masks: Option<PathBuf>,
    /// a token file without its ground mask: error, or count every token as ground
    #[arg(long, value_enum, default_value = "error")]
    missing_mask: MissingMaskArg,
    /// tokens per GPU chunk (bounds memory)
    #[arg(long, default_value_t = DEFAULT_CHUNK_TOKENS)]
    chunk_tokens: usize,
    /// print the result as JSON
    #[arg(long)]
    json: bool,
    /// token files or directories
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
}

#[derive(clap::Args)]
struct FitTeacherArgs {
    /// bank's output (a partial bank): u starts at its scores, log τ at its log_tau
    #[arg(long)]
    bank: PathBuf,
    /// token directory: the tokens of image P (JSONL-relative) are DIR/P with .safetensors or .npy
    #[arg(long)]
    tokens: PathBuf,
    /// TRAIN pairs (eval's JSONL format)
    #[arg(long)]
    pairs: PathBuf,
    /// pairs whose accuracy is only reported (no step is selected)
    #[arg(long)]
    report_pairs: Option<PathBuf>,
    /// refuse image and mask paths outside this directory
    #[arg(long)]
    root: Option<PathBuf>,
    /// ground masks: DIR/P with .npy (m, σ_f over ground tokens)
    #[arg(long)]
    ground_masks: Option<PathBuf>,
    /// a token file without its ground mask: error, or count every token as ground
    #[arg(long, value_enum, default_value = "error")]
    missing_mask: MissingMaskArg,
    /// token files or directories for m, σ_f (default: every image the TRAIN pairs use, once)
    #[arg(long, num_args = 1..)]
    norm_tokens: Vec<PathBuf>,
    /// output teacher (a complete bank file)
    #[arg(short, long)]
    output: PathBuf,
    /// AdamW steps
    #[arg(long, default_value_t = 2000)]
    steps: usize,
    /// pairs per step, sampled without replacement within an epoch (the loss is their sum)
    #[arg(long, default_value_t = 48, conflicts_with = "full_batch")]
    batch_pairs: usize,
    /// every pair every step (deterministic)
    #[arg(long)]
    full_batch: bool,
    /// AdamW learning rate
    #[arg(long, default_value_t = 3e-2)]
    lr: f64,
    /// AdamW decoupled weight decay (on u and log τ)
    #[arg(long, default_value_t = 0.01)]
    weight_decay: f64,
    /// seed of the pair sampling
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// tokens per GPU chunk
    #[arg(long, default_value_t = DEFAULT_CHUNK_TOKENS)]
    chunk_tokens: usize,
    /// print the result as JSON
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args)]
struct GridMasksArgs {
    /// token grid HxW (rows x columns), e.g. 15x28
    #[arg(long)]
    grid: String,
    /// output directory (mirrors the masks' relative paths, .npy)
    #[arg(short, long)]
    output: PathBuf,
    /// non-ground PNG masks (non-zero = non-ground) or directories of them
    #[arg(required = true)]
    masks: Vec<PathBuf>,
}

/// A bar over `len` steps on stderr (hidden when stderr is not a terminal).
fn step_bar(len: usize, what: &str) -> indicatif::ProgressBar {
    let pb = indicatif::ProgressBar::new(len as u64);
    if let Ok(style) = indicatif::ProgressStyle::with_template(&format!(
        "{what} {{bar:30}} {{pos}}/{{len}} {{msg}}"
    )) {
        pb.set_style(style);
    }
    pb
}

fn run_bank(a: BankArgs) -> Result<(), Failure> {
    use travpro::pipeline::bank::{run_bank, BankRequest};
    let init_file = (a.init != "kmeans++").then(|| PathBuf::from(&a.init));
    let req = BankRequest {
        stats: a.stats,
        output: a.output.clone(),
        k: a.k,
        iters: a.iters,
        tol: a.tol,
        init_file,
        seed: a.seed,
        sample: a.sample,
        ground_masks: a.ground_masks,
        missing_mask: a.missing_mask.into(),
        chunk_tokens: a.chunk_tokens,
        inputs: a.inputs,
    };
    let gpu = Gpu::new()?;
    let pb = step_bar(a.iters, "k-means");
    let o = run_bank(gpu, &req, &mut |it, inertia| {
        pb.set_position(it as u64);
        pb.set_message(format!("inertia {inertia:.6}"));
    });
    pb.finish_and_clear();
    let o = o?;
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&o.json(&a.output)).unwrap_or_default()
        );
    } else {
        let r = &o.result;
        println!(
            "wrote {}: K = {}, C = {}, {} tokens from {} files, {} iterations, inertia {:.6} → {:.6} \
             (final {:.6}), {} empty clusters re-seeded, {:.0} tokens/s per iteration",
            a.output.display(),
            o.bank.k,
            o.bank.c,
            r.tokens,
            o.files,
            r.iterations,
            r.inertia.first().copied().unwrap_or(f64::NAN),
            r.inertia.last().copied().unwrap_or(f64::NAN),
            r.final_inertia,
            r.reseeded.len(),
            o.tokens_per_second()
        );
    }
    Ok(())
}

fn run_fit_teacher(a: FitTeacherArgs) -> Result<(), Failure> {
    use travpro::model::readout::ReadoutOptions;
    use travpro::pipeline::fit_teacher::{run_fit, FitRequest};
    let req = FitRequest {
        bank: a.bank,
        tokens: a.tokens,
        pairs: a.pairs,
        report_pairs: a.report_pairs,
        root: a.root,
        ground_masks: a.ground_masks,
        missing_mask: a.missing_mask.into(),
        norm_tokens: a.norm_tokens,
        output: a.output.clone(),
        opts: ReadoutOptions {
            steps: a.steps,
            batch_pairs: (!a.full_batch).then_some(a.batch_pairs),
            lr: a.lr,
            weight_decay: a.weight_decay,
            seed: a.seed,
            report_every: (a.steps / 20).max(1),
        },
        chunk_tokens: a.chunk_tokens,
    };
    if !a.full_batch && a.batch_pairs == 0 {
        return Err(anyhow::anyhow!("--batch-pairs must be at least 1").into());
    }
    let gpu = Gpu::new()?;
    let pb = step_bar(a.steps, "fit");
    let o = run_fit(
        gpu,
        &req,
        &mut |w| pb.suspend(|| eprintln!("travpro: warning: {w}")),
        &mut |step, loss| {
            pb.set_position(step as u64);
            pb.set_message(format!("batch loss {loss:.4}"));
        },
    );
    pb.finish_and_clear();
    let o = o?;
    print_errors(&o.errors);
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&o.json(&a.output)).unwrap_or_default()
        );
    } else {
        let f = &o.fit;
        println!(
            "wrote {}: {} pairs used ({} skipped), {} steps, loss {:.4}, train accuracy {:.4}{}, τ = {:.4}, \
             {} of {} prototypes got gradient, m = {:.6}, σ_f = {:.6} over {} tokens",
            a.output.display(),
            o.pairs_used,
            o.errors.len(),
            f.step_loss.len(),
            f.final_loss,
            f.train_accuracy,
            f.report_curve
                .last()
                .map_or(String::new(), |(_, acc)| format!(", report accuracy {acc:.4}")),
            f.readout.log_tau.exp(),
            f.prototypes_with_gradient,
            o.bank.k,
            o.bank.map_mean,
            o.bank.map_std,
            o.norm_tokens
        );
    }
    if o.errors.is_empty() {
        Ok(())
    } else {
        Err(Failure::Inputs)
    }
}

fn run_grid_masks(a: GridMasksArgs) -> Result<(), Failure> {
    let (h, w) = a
        .grid
        .split_once(['x', 'X'])
        .and_then(|(h, w)| {
            Some((
                h.trim().parse::<usize>().ok()?,
                w.trim().parse::<usize>().ok()?,
            ))
        })
        .ok_or_else(|| anyhow::anyhow!("--grid {:?}: expected HxW, e.g. 15x28", a.grid))?;
    let o = travpro::pipeline::grid_masks::grid_masks(&a.masks, &a.output, h, w)?;
    for (p, e) in &o.failed {
        eprintln!("travpro: {}: {e}", p.display());
    }
    println!(
        "wrote {} ground masks at {h}x{w} to {}{}",
        o.written.len(),
        a.output.display(),
        if o.failed.is_empty() {
            String::new()
        } else {
            format!(" ({} failed)", o.failed.len())
        }
    );
    if o.failed.is_empty() {
        Ok(())
    } else {
        Err(Failure::Inputs)
    }
}
