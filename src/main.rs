//! The `travpro` command line: parses the flags into the option structs of
//! [`travpro::pipeline::command`], runs the command there and maps its result to an exit code
//! (0 done, 1 some inputs failed, 2 usage, model or I/O error).

use anyhow::{Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use std::path::PathBuf;
use std::process::ExitCode;
use travpro::gpu;
use travpro::model::adapt::AdaptOptions;
use travpro::model::teacher::DEFAULT_CHUNK_TOKENS;
use travpro::model::InputSize;
use travpro::model::{GemmPath, PrecisionChoice, Tile};
use travpro::pipeline::command::{self, JobChoice, ModelSource, Outcome};
use travpro::pipeline::output::{self, SaveSet};
use travpro::pipeline::{evaluate, inputs};

#[cfg(feature = "studio")]
mod studio;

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
    /// packed model (from `travpro convert`); default: the embedded demo model (the mini run's student)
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
    fn source(self) -> ModelSource {
        ModelSource {
            model: self.model,
            check_finite: !self.no_check_finite,
            precision: self.precision,
            input_size: self.input_size,
        }
    }
}

/// `--batch` of the commands that run the student over images.
#[derive(clap::Args)]
struct BatchArg {
    /// images per GPU batch
    #[arg(long, default_value_t = 4)]
    batch: usize,
}

/// `--root` of the commands that read JSONL files naming images and masks.
#[derive(clap::Args)]
struct RootArg {
    /// refuse image and mask paths outside this directory
    #[arg(long)]
    root: Option<PathBuf>,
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
    /// into this MCAP file, with the camera message's header (with --camera, the costmap too:
    /// nav_msgs/OccupancyGrid on <topic>/travpro/costmap)
    #[arg(long, value_name = "FILE")]
    mcap_out: Option<PathBuf>,
}

impl BagArgs {
    fn flags(self) -> command::score::BagFlags {
        command::score::BagFlags {
            topics: self.topics,
            every: self.every,
            start: self.start,
            end: self.end,
            mcap_out: self.mcap_out,
        }
    }
}

#[derive(Subcommand)]
enum Command {
    /// List GPU adapters (numbered as --gpu takes them) with their backend, features and limits,
    /// and mark the one a command would use (honours --gpu, WGPU_BACKEND, WGPU_ADAPTER_NAME,
    /// WGPU_POWER_PREF).
    Info,
    /// Pack a transformers backbone + PEFT LoRA (merged) + heads file into one model file.
    Convert(ConvertArgs),
    /// Score images: writes the preference map d, the non-ground map π and an overlay per image.
    Score(ScoreArgs),
    /// Check travpro on this adapter: parity with PyTorch on embedded fixtures (f32; f16 and
    /// cooperative matrices where offered), then a timed forward. Exit 0 only if every check that
    /// ran passed.
    Selftest(SelftestArgs),
    /// Benchmark the student: startup, latency p50/p90, images/s, GPU time and GFLOP/s per kernel family.
    ///
    /// Defaults: the ViT-B/16 model at 512² (`--model vitb16-512`: minutes on a CPU adapter such
    /// as lavapipe; `--model demo` for a quick look) and `--precision auto` (f16 where the
    /// adapter has SHADER_F16, lavapipe included), unlike score/eval/adapt, which default to f32.
    Bench(BenchArgs),
    /// Pairwise ranking accuracy on ordered region pairs, and the pixel AUROC of π.
    Eval(EvalArgs),
    /// Fit a site adapter d′ = d + wᵀφ + b from a few target pairs (the student stays frozen).
    Adapt(AdaptArgs),
    /// Teacher maps d̂ from VLM patch tokens through a prototype bank: OUT/<stem>.teacher.npy.
    Teacher(TeacherArgs),
    /// Corpus statistics for a bank: token_mean, token_std (ddof = 0) over all tokens; with
    /// --bank, also map_mean, map_std of f over ground tokens, written as a complete bank.
    TeacherNorm(TeacherNormArgs),
    /// Cluster ground tokens into a prototype bank (Lloyd's k-means on the GPU): a partial bank
    /// that fit-teacher completes.
    Bank(BankArgs),
    /// Fit the teacher's readout (u, log τ) to ordered region pairs, then m, σ_f: a complete bank.
    FitTeacher(FitTeacherArgs),
    /// Non-ground PNG masks → ground .npy masks at a token grid (majority vote, ties non-ground).
    GridMasks(GridMasksArgs),
    /// A local web app: browse the overlays, label pairs, review what the model gets wrong,
    /// adapt to a site (the guide's chapter "travpro studio", docs/src/workflows/studio.md).
    #[cfg(feature = "studio")]
    Studio(studio::StudioArgs),
    /// Print a shell completion script: `travpro completions bash > /etc/bash_completion.d/travpro`
    /// (zsh: into a folder on $fpath as `_travpro`; fish: `~/.config/fish/completions/travpro.fish`).
    Completions {
        /// the shell to complete for
        shell: clap_complete::Shell,
    },
    /// Print the manual page (roff) to standard output (`travpro man | man -l -`), or with --dir
    /// write travpro.1 and one travpro-COMMAND.1 per command there.
    Man {
        /// write every page into this directory instead
        #[arg(long, value_name = "DIR")]
        dir: Option<PathBuf>,
    },
    /// Ordered region pairs (P_sem, P_cond) and non-ground masks built from existing annotations,
    /// as a TOML spec describes them: `<name>.jsonl`, `.sem.jsonl`, `.cond.jsonl`,
    /// `.nonground.jsonl`, `<name>/nonground/…` and `<name>/summary.json` at the dataset root.
    Pairs(PairsArgs),
    /// Write every kernel travpro builds (each op × variant, as the device receives it) into a
    /// directory, one `<key>.wgsl` each; no GPU needed.
    Kernels {
        /// output directory
        #[arg(long)]
        dump: PathBuf,
    },
}

#[derive(clap::Args)]
struct ConvertArgs {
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
}

#[derive(clap::Args)]
struct ScoreArgs {
    #[command(flatten)]
    model: ModelArg,
    /// site adapter (residual.weight, residual.bias): d′ = d + residual(φ)
    #[arg(long)]
    adapter: Option<PathBuf>,
    /// output directory (mirrors the inputs' relative paths)
    #[arg(short, long)]
    output: PathBuf,
    /// comma-separated outputs: preference, nonground, png, features; with --camera also bev
    /// (π and d on the ground grid) and costmap (OccupancyGrid int8 .npy and a top-down .png)
    #[arg(long, default_value = "preference,nonground,png")]
    save: SaveSet,
    /// the camera file (intrinsics, its pose in the base frame, the ground grid and the cost
    /// rule): needed for --save bev,costmap; with bags, also a costmap topic in --mcap-out
    #[arg(long, value_name = "camera.toml")]
    camera: Option<PathBuf>,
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
    #[command(flatten)]
    batch: BatchArg,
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
}

#[derive(clap::Args)]
struct SelftestArgs {
    /// parity checks and a demo-model timing at batch 1 within a 5-second budget only (seconds,
    /// even on a CPU driver)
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
}

#[derive(clap::Args)]
struct BenchArgs {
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
    /// seconds per batch size after which no more warm-up, timed or profiled runs are added
    /// once each figure has one (0: no budget, every run asked for); the report says how many
    /// runs stand behind each figure
    #[arg(long, default_value_t = 30.0, value_name = "SECONDS")]
    time_budget: f64,
    /// skip the startup measurement (it compiles every kernel twice)
    #[arg(long)]
    no_startup: bool,
    /// print the report as JSON
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args)]
struct EvalArgs {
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
    #[command(flatten)]
    batch: BatchArg,
    #[command(flatten)]
    root: RootArg,
    /// score precomputed maps instead of a model: the image at JSONL-relative path P has its
    /// d map at DIR/<P without extension><--suffix>, its π map at <--nonground-suffix>
    #[arg(long, value_name = "DIR", conflicts_with_all = ["model", "adapter"])]
    maps: Option<PathBuf>,
    /// with --maps: the d map's suffix (`.teacher.npy` for `travpro teacher`'s d̂)
    #[arg(long, default_value = evaluate::DEFAULT_MAP_SUFFIX, requires = "maps")]
    suffix: String,
    /// with --maps: the π map's suffix
    #[arg(long, default_value = evaluate::DEFAULT_NONGROUND_SUFFIX, requires = "maps")]
    nonground_suffix: String,
}

#[derive(clap::Args)]
struct AdaptArgs {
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
    #[command(flatten)]
    batch: BatchArg,
    #[command(flatten)]
    root: RootArg,
}

#[derive(clap::Args)]
struct TeacherArgs {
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
}

#[derive(clap::Args)]
struct TeacherNormArgs {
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
}

impl ConvertArgs {
    fn run(self) -> Result<Outcome> {
        command::convert::run(&command::convert::ConvertRun {
            backbone: self.backbone,
            lora: self.lora,
            heads: self.heads,
            dtype: match self.dtype {
                DType::F32 => safetensors::Dtype::F32,
                DType::F16 => safetensors::Dtype::F16,
            },
            check_finite: !self.no_check_finite,
            output: self.output,
        })?;
        Ok(Outcome::Done)
    }
}

impl ScoreArgs {
    fn run(self) -> Result<Outcome> {
        command::score::run(&command::score::ScoreRun {
            model: self.model.source(),
            adapter: self.adapter,
            output: self.output,
            save: self.save,
            camera: self.camera,
            overlay: output::OverlayOptions {
                scale: self.scale,
                legend: !self.no_legend,
            },
            batch: self.batch.batch,
            progress: !self.quiet,
            jobs: JobChoice {
                skip_existing: self.skip_existing,
                shard: self.shard,
                fail_fast: self.fail_fast,
            },
            bags: self.bags.flags(),
            inputs: self.inputs,
        })
    }
}

impl SelftestArgs {
    fn run(self) -> Result<Outcome> {
        command::bench::run_selftest(&command::bench::SelftestRun {
            quick: self.quick,
            model: self.model,
            input_size: self.input_size,
            json: self.json,
        })
    }
}

impl BenchArgs {
    fn run(self) -> Result<Outcome> {
        command::bench::run(&command::bench::BenchRun {
            model: self.model,
            input_size: self.input_size,
            batches: self.batch,
            precision: self.precision,
            gemm: self.gemm,
            tile: self.tile,
            iters: self.iters,
            warmup: self.warmup,
            profile_reps: self.profile_reps,
            budget_s: (self.time_budget > 0.0).then_some(self.time_budget),
            no_startup: self.no_startup,
            json: self.json,
        })?;
        Ok(Outcome::Done)
    }
}

impl EvalArgs {
    fn run(self) -> Result<Outcome> {
        command::eval::run(&command::eval::EvalRun {
            model: self.model.source(),
            adapter: self.adapter,
            pairs: self.pairs,
            nonground: self.nonground,
            json: self.json,
            batch: self.batch.batch,
            root: self.root.root,
            maps: self.maps.map(|dir| evaluate::MapSource {
                dir,
                suffix: self.suffix,
                nonground_suffix: self.nonground_suffix,
            }),
        })
    }
}

impl AdaptArgs {
    fn run(self) -> Result<Outcome> {
        command::adapt::run(&command::adapt::AdaptRun {
            model: self.model.source(),
            pairs: self.pairs,
            val: self.val,
            output: self.output,
            fit: AdaptOptions {
                beta: self.beta,
                lr: self.lr,
                steps: self.steps,
                weight_decay: self.weight_decay,
                batch_pairs: self.batch_pairs,
                seed: self.seed,
            },
            json: self.json,
            batch: self.batch.batch,
            root: self.root.root,
        })
    }
}

impl TeacherArgs {
    fn run(self) -> Result<Outcome> {
        command::teacher::run(&command::teacher::TeacherRun {
            bank: self.bank,
            output: self.output,
            save_alpha: self.save.contains(&TeacherSave::Alpha),
            stats: self.stats,
            ground_masks: self.ground_masks,
            chunk_tokens: self.chunk_tokens,
            jobs: JobChoice {
                skip_existing: self.skip_existing,
                shard: self.shard,
                fail_fast: self.fail_fast,
            },
            inputs: self.inputs,
        })
    }
}

impl TeacherNormArgs {
    fn run(self) -> Result<Outcome> {
        command::teacher::run_norm(&command::teacher::TeacherNormRun {
            output: self.output,
            bank: self.bank,
            ground_masks: self.ground_masks,
            chunk_tokens: self.chunk_tokens,
            inputs: self.inputs,
        })?;
        Ok(Outcome::Done)
    }
}

impl BankArgs {
    fn run(self) -> Result<Outcome> {
        let init_file = (self.init != "kmeans++").then(|| PathBuf::from(&self.init));
        let req = travpro::pipeline::bank::BankRequest {
            stats: self.stats,
            output: self.output,
            k: self.k,
            iters: self.iters,
            tol: self.tol,
            init_file,
            seed: self.seed,
            sample: self.sample,
            ground_masks: self.ground_masks,
            missing_mask: self.missing_mask.into(),
            chunk_tokens: self.chunk_tokens,
            inputs: self.inputs,
        };
        command::bank::run_bank(&req, self.json)?;
        Ok(Outcome::Done)
    }
}

impl FitTeacherArgs {
    fn run(self) -> Result<Outcome> {
        let req = travpro::pipeline::fit_teacher::FitRequest {
            bank: self.bank,
            tokens: self.tokens,
            pairs: self.pairs,
            report_pairs: self.report_pairs,
            root: self.root.root,
            ground_masks: self.ground_masks,
            missing_mask: self.missing_mask.into(),
            norm_tokens: self.norm_tokens,
            output: self.output,
            opts: travpro::model::readout::ReadoutOptions {
                steps: self.steps,
                batch_pairs: (!self.full_batch).then_some(self.batch_pairs),
                lr: self.lr,
                weight_decay: self.weight_decay,
                seed: self.seed,
                report_every: (self.steps / 20).max(1),
            },
            chunk_tokens: self.chunk_tokens,
        };
        command::bank::run_fit_teacher(&req, self.json)
    }
}

impl GridMasksArgs {
    fn run(self) -> Result<Outcome> {
        let (h, w) = self
            .grid
            .split_once(['x', 'X'])
            .and_then(|(h, w)| {
                Some((
                    h.trim().parse::<usize>().ok()?,
                    w.trim().parse::<usize>().ok()?,
                ))
            })
            .ok_or_else(|| anyhow::anyhow!("--grid {:?}: expected HxW, e.g. 15x28", self.grid))?;
        command::bank::run_grid_masks(&self.masks, &self.output, h, w)
    }
}

/// `travpro info`: the adapters, and the one a command would use.
fn info(gpu_index: Option<usize>) -> Result<Outcome> {
    let (report, chosen) = gpu::info_report(gpu_index)?;
    print!("{report}");
    chosen.context("no adapter would be used")?;
    Ok(Outcome::Done)
}

/// Generated text to stdout; a reader that stops early (`| head`) is not an error.
fn print_bytes(bytes: &[u8]) -> Result<Outcome> {
    use std::io::Write;
    match std::io::stdout().lock().write_all(bytes) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e.into()),
        _ => Ok(Outcome::Done),
    }
}

/// `travpro man`: the page of the whole CLI on stdout, or every page into a directory.
fn man(dir: Option<PathBuf>) -> Result<Outcome> {
    let cli = <Cli as clap::CommandFactory>::command();
    match dir {
        None => {
            let mut page = Vec::new();
            clap_mangen::Man::new(cli).render(&mut page)?;
            return print_bytes(&page);
        }
        Some(dir) => {
            std::fs::create_dir_all(&dir).with_context(|| format!("--dir {}", dir.display()))?;
            clap_mangen::generate_to(cli, &dir)
                .with_context(|| format!("--dir {}", dir.display()))?;
            println!("manual pages written to {}", dir.display());
        }
    }
    Ok(Outcome::Done)
}

fn run(cli: Cli) -> Result<Outcome> {
    gpu::select_gpu(cli.gpu);
    match cli.command {
        Command::Info => info(cli.gpu),
        Command::Convert(a) => a.run(),
        Command::Score(a) => a.run(),
        Command::Selftest(a) => a.run(),
        Command::Bench(a) => a.run(),
        Command::Eval(a) => a.run(),
        Command::Adapt(a) => a.run(),
        Command::Teacher(a) => a.run(),
        Command::TeacherNorm(a) => a.run(),
        Command::Bank(a) => a.run(),
        Command::FitTeacher(a) => a.run(),
        Command::GridMasks(a) => a.run(),
        #[cfg(feature = "studio")]
        Command::Studio(a) => studio::run(a),
        Command::Completions { shell } => {
            let mut cli = <Cli as clap::CommandFactory>::command();
            let mut script = Vec::new();
            clap_complete::generate(shell, &mut cli, "travpro", &mut script);
            print_bytes(&script)
        }
        Command::Man { dir } => man(dir),
        Command::Pairs(a) => command::build_pairs::run_pairs(&command::build_pairs::PairsOptions {
            spec: a.spec,
            name: a.name,
            json: a.json,
            quiet: a.quiet,
        }),
        Command::Kernels { dump } => {
            let n = travpro::ops::dump_kernels(&dump)?;
            println!("{n} kernels written to {}", dump.display());
            Ok(Outcome::Done)
        }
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
        Ok(Outcome::Done) => ExitCode::SUCCESS,
        Ok(Outcome::SomeFailed) => ExitCode::from(1),
        Err(e) => {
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
    #[command(flatten)]
    root: RootArg,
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

#[derive(clap::Args)]
struct PairsArgs {
    /// the spec (TOML); the dataset root is its folder, or its `root`
    spec: PathBuf,
    /// name of the outputs: <name>.jsonl, <name>.sem.jsonl, <name>.cond.jsonl,
    /// <name>.nonground.jsonl and the folder <name>/ (masks, summary.json)
    #[arg(long, default_value = "pairs")]
    name: String,
    /// print the summary (summary.json) on stdout
    #[arg(long)]
    json: bool,
    /// no progress bar and no table (failures and warnings are still printed)
    #[arg(short, long)]
    quiet: bool,
}
