//! The student on the GPU: DINOv3 ViT (LoRA merged) → adaptive pooling to the output grid →
//! φ = GELU(proj) → π = σ(nonground·φ), d = preference·φ (+ the site residual).
//!
//! Weights are uploaded once. For each batch size a [`Plan`] (activation buffers, bind groups,
//! the recorded dispatch list) is built once and replayed: one submit per batch.

use super::config::ModelConfig;
use super::site::Site;
use super::weights::StudentWeights;
use crate::gpu::{DeviceLost, Gpu};
use crate::ops::frame::{self, Frame, FrameOp};
use crate::ops::linear::{Epilogue, GemmArgs, Precision, Scatter, Tile};
use crate::ops::{
    attention, coop, coop_attention, embed, glu, heads, layernorm, linear, pool, rope, Affine,
    Cost, DType, Dispatch, Family, GpuTensor,
};
use anyhow::{anyhow, bail, Result};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// The student's outputs for one image, at the output grid (row-major [grid_h, grid_w]).
#[derive(Clone, Debug, PartialEq)]
pub struct Maps {
    pub grid_h: usize,
    pub grid_w: usize,
    /// π, non-ground probability
    pub nonground: Vec<f32>,
    /// d (or d′ when a site is active)
    pub preference: Vec<f32>,
    /// φ [grid_h, grid_w, C′], when asked for
    pub features: Option<Vec<f32>>,
}

/// Which GEMM kernels the student runs.
#[derive(Clone, Copy, PartialEq, Eq, Debug, Default)]
pub enum GemmPath {
    /// `ops::linear`: register-blocked tiles on any adapter
    #[default]
    Portable,
    /// `ops::coop`: cooperative matrices (tensor cores), f16 weights; an error where the adapter
    /// offers no 16×16×16 f16→f32 configuration
    Coop,
    /// Coop where the adapter offers it and the precision is f16, else Portable
    Auto,
}

impl std::str::FromStr for GemmPath {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<GemmPath> {
        match s.trim().to_ascii_lowercase().as_str() {
            "portable" => Ok(GemmPath::Portable),
            "coop" => Ok(GemmPath::Coop),
            "auto" => Ok(GemmPath::Auto),
            _ => bail!("unknown GEMM path {s:?}: expected portable, coop or auto"),
        }
    }
}

/// How the student is built: GEMM precision, GEMM kernels and (portable) tile.
#[derive(Clone, Copy, Debug, Default)]
pub struct StudentOptions {
    pub precision: Precision,
    pub gemm: GemmPath,
    pub tile: Tile,
}

/// The GEMM behind every projection: portable tiles or cooperative matrices.
enum GemmKernel {
    Portable(linear::Linear),
    Coop(coop::CoopLinear),
}

impl GemmKernel {
    /// Records one GEMM on tensors (shapes and the weights' element type checked).
    fn record(&self, gpu: &Gpu, gemm: GemmArgs) -> Result<Dispatch> {
        match self {
            GemmKernel::Portable(l) => l.record_gemm(gpu, &gemm),
            GemmKernel::Coop(c) => c.record_gemm(gpu, &gemm),
        }
    }
}

/// The attention kernel: portable, or on cooperative matrices where the GEMM is (opt-in).
enum AttentionKernel {
    Portable(attention::Attention),
    Coop(coop_attention::CoopAttention),
}

impl AttentionKernel {
    /// The cooperative-matrix kernel when the GEMM runs on cooperative matrices, the head dim is
    /// a multiple of 16 and it builds; the portable kernel otherwise.
    fn new(gpu: &Gpu, head_dim: usize, coop_gemm: bool) -> Result<AttentionKernel> {
        if coop_gemm && head_dim.is_multiple_of(16) {
            match coop_attention::CoopAttention::new(gpu, head_dim) {
                Ok(c) => return Ok(AttentionKernel::Coop(c)),
                Err(e) => eprintln!("travpro: portable attention ({e:#})"),
            }
        }
        Ok(AttentionKernel::Portable(attention::Attention::new(
            gpu, head_dim,
        )?))
    }

    fn splits_for(&self, s: &rope::Shape) -> usize {
        match self {
            AttentionKernel::Portable(a) => a.splits_for(s),
            AttentionKernel::Coop(a) => a.splits_for(s),
        }
    }

    fn scratch_bytes(&self, s: &rope::Shape, splits: usize) -> u64 {
        match self {
            AttentionKernel::Portable(a) => a.scratch_bytes(s, splits),
            AttentionKernel::Coop(a) => a.scratch_bytes(s, splits),
        }
    }

    /// `qkv` [B·N, 3D] → `out` [B·N, D], RoPE from `rope` on the patch tokens' q and k.
    fn record(
        &self,
        gpu: &Gpu,
        s: &rope::Shape,
        (qkv, rope, out): (&GpuTensor, &Rope, &GpuTensor),
        split: Option<(&wgpu::Buffer, usize)>,
    ) -> Vec<Dispatch> {
        let bufs = [&qkv.buffer, &rope.cos.buffer, &rope.sin.buffer, &out.buffer];
        match self {
            AttentionKernel::Portable(a) => a.record_split(gpu, s, bufs, split),
            AttentionKernel::Coop(a) => a.record_split(gpu, s, bufs, split),
        }
    }
}

struct Kernels {
    linear: GemmKernel,
    layernorm: layernorm::LayerNorm,
    embed: embed::Embed,
    attention: AttentionKernel,
    glu: Option<glu::Glu>,
    pool: pool::Pool,
    heads: heads::Heads,
    frame: FrameOp,
}

impl Kernels {
    /// Compiles every kernel the student runs (`coop`: the GEMM on cooperative matrices), and
    /// every portable GEMM pipeline the plans will use (start-up, pipeline cache).
    fn new(gpu: &Gpu, c: &ModelConfig, options: StudentOptions, coop: bool) -> Result<Kernels> {
        let (precision, b) = (options.precision, &c.backbone);
        let act = b.activation()?;
        let linear = match coop {
            true => {
                precision.check(gpu)?;
                match coop::CoopLinear::new(gpu) {
                    Ok(c) => GemmKernel::Coop(c),
                    // Auto: whatever keeps the coop kernel from building falls back
                    Err(_) if options.gemm == GemmPath::Auto => GemmKernel::Portable(
                        linear::Linear::with_config(gpu, precision, options.tile)?,
                    ),
                    Err(e) => return Err(e),
                }
            }
            false => {
                GemmKernel::Portable(linear::Linear::with_config(gpu, precision, options.tile)?)
            }
        };
        // the cooperative-matrix attention only where the GEMM resolved to cooperative matrices
        let coop_gemm = matches!(linear, GemmKernel::Coop(_));
        let kernels = Kernels {
            linear,
            layernorm: layernorm::LayerNorm::new(gpu)?,
            embed: embed::Embed::new(gpu)?,
            attention: AttentionKernel::new(gpu, b.head_dim(), coop_gemm)?,
            glu: if b.use_gated_mlp {
                Some(glu::Glu::new(gpu, act)?)
            } else {
                None
            },
            pool: pool::Pool::new(gpu)?,
            heads: heads::Heads::new(gpu)?,
            frame: FrameOp::new(gpu)?,
        };
        if let GemmKernel::Portable(l) = &kernels.linear {
            let (d, inter) = (b.hidden_size, b.intermediate_size);
            let (cp, pk) = (
                c.heads.channels,
                b.num_channels * b.patch_size * b.patch_size,
            );
            let up = if b.use_gated_mlp {
                (Epilogue::Bias, 2 * inter)
            } else {
                (up_epilogue(act), inter)
            };
            for (epi, n, k) in [
                (Epilogue::Bias, d, pk),
                (Epilogue::Bias, 3 * d, d),
                (Epilogue::Residual, d, d),
                (up.0, up.1, d),
                (Epilogue::Residual, d, inter),
                (Epilogue::Gelu, cp, d),
            ] {
                l.prepare(gpu, epi, n, k)?;
            }
        }
        Ok(kernels)
    }
}

/// The up projection's fused activation (the plain MLP: up → act → down).
fn up_epilogue(act: glu::Act) -> Epilogue {
    match act {
        glu::Act::Gelu => Epilogue::Gelu,
        glu::Act::Silu => Epilogue::Silu,
    }
}

/// `layer.{l}.attention`: q, k, v in one projection, then o_proj after the attention.
struct Attention {
    /// [3D, D]: rows q_proj | k_proj | v_proj, and their bias (zeros where the config has none)
    qkv: Affine,
    o_proj: Affine,
}

/// `layer.{l}.mlp`: up (or gate and up), the activation, down.
struct Mlp {
    /// up_proj [I, D], or gate_proj | up_proj [2I, D] for the gated MLP
    up: Affine,
    down_proj: Affine,
}

/// `layer.{l}`: x += γ₁ ⊙ attention(norm1(x)); x += γ₂ ⊙ mlp(norm2(x)).
struct Block {
    norm1: Affine,
    attention: Attention,
    /// γ₁ [D]
    layer_scale1: GpuTensor,
    norm2: Affine,
    mlp: Mlp,
    /// γ₂ [D]
    layer_scale2: GpuTensor,
}

/// `embeddings`: the patch embedding as a GEMM, and the CLS and register tokens.
struct Embeddings {
    /// weight [D, C·p·p] (the convolution's kernel as a matrix), bias [D]
    patch_embeddings: Affine,
    /// [1 + registers, D]: cls_token, then register_tokens
    prefix: GpuTensor,
}

/// RoPE tables of the patch grid ([`rope::tables`]), [hp·wp, head_dim] each.
struct Rope {
    cos: GpuTensor,
    sin: GpuTensor,
}

/// The paper's heads on the pooled tokens: φ = GELU(proj·x), π = σ(nonground·φ), d = preference·φ.
struct HeadWeights {
    /// weight [C′, D], bias [C′]
    proj: Affine,
    /// weight [3, C′]: nonground, preference, residual (the active site; zeros when none);
    /// bias [4]: b_n, b_p, b_r, 0
    heads: Affine,
}

/// Every weight on the GPU, named after the checkpoint's tensors.
struct Weights {
    embeddings: Embeddings,
    layers: Vec<Block>,
    /// the final LayerNorm
    norm: Affine,
    heads: HeadWeights,
    rope: Rope,
}

/// Uploads a student's weights at a GEMM precision (the GEMM weights f32 or f16, the rest f32).
struct Uploader<'a> {
    gpu: &'a Gpu,
    weights: &'a StudentWeights,
    gemm: DType,
}

impl Uploader<'_> {
    fn tensor(&self, name: &str, data: &[f32], shape: &[usize]) -> Result<GpuTensor> {
        GpuTensor::upload(self.gpu, name, data, shape)
    }

    /// The checkpoint's tensor `name`, f32, as `shape`.
    fn named(&self, name: &str, shape: &[usize]) -> Result<GpuTensor> {
        self.tensor(name, &self.weights.get(name).data, shape)
    }

    /// A LayerNorm's (or any f32) weight and bias [len]; the bias zeros when absent.
    fn affine(&self, prefix: &str, len: usize) -> Result<Affine> {
        let bias = format!("{prefix}.bias");
        Ok(Affine {
            weight: self.named(&format!("{prefix}.weight"), &[len])?,
            bias: self.tensor(&bias, &self.weights.get_or_zeros(&bias, len), &[len])?,
        })
    }

    /// A GEMM's weight [n, k] at the GEMM precision and its bias [n], each uploaded under its
    /// name.
    fn gemm(
        &self,
        weight: (&str, &[f32]),
        bias: (&str, &[f32]),
        (n, k): (usize, usize),
    ) -> Result<Affine> {
        Ok(Affine {
            weight: GpuTensor::upload_as(self.gpu, weight.0, weight.1, &[n, k], self.gemm)?,
            bias: self.tensor(bias.0, bias.1, &[n])?,
        })
    }

    /// The checkpoint's projection `prefix` (weight [n, k], bias [n] or zeros).
    fn projection(&self, prefix: &str, nk: (usize, usize)) -> Result<Affine> {
        let (w, b) = (format!("{prefix}.weight"), format!("{prefix}.bias"));
        let bias = self.weights.get_or_zeros(&b, nk.0);
        self.gemm((&w, &self.weights.get(&w).data), (&b, &bias), nk)
    }

    /// Several projections of the same input stacked by rows (q | k | v, gate | up), uploaded
    /// as one GEMM `name`: weight [Σn, k], bias [Σn].
    fn stacked(&self, name: &str, prefixes: &[String], (n, k): (usize, usize)) -> Result<Affine> {
        let w: Vec<&[f32]> = prefixes
            .iter()
            .map(|p| &self.weights.get(&format!("{p}.weight")).data[..])
            .collect();
        let b: Vec<Vec<f32>> = prefixes
            .iter()
            .map(|p| self.weights.get_or_zeros(&format!("{p}.bias"), n))
            .collect();
        let b: Vec<&[f32]> = b.iter().map(|v| &v[..]).collect();
        let rows = n * prefixes.len();
        let bias = format!("{name}.bias");
        self.gemm((name, &concat(&w)), (&bias, &concat(&b)), (rows, k))
    }

    fn block(&self, c: &ModelConfig, l: usize) -> Result<Block> {
        let b = &c.backbone;
        let (d, inter) = (b.hidden_size, b.intermediate_size);
        let n = |s: &str| format!("layer.{l}.{s}");
        let qkv = ["q_proj", "k_proj", "v_proj"].map(|p| n(&format!("attention.{p}")));
        let up = if b.use_gated_mlp {
            let gu = [n("mlp.gate_proj"), n("mlp.up_proj")];
            self.stacked("gate_up", &gu, (inter, d))?
        } else {
            self.projection(&n("mlp.up_proj"), (inter, d))?
        };
        Ok(Block {
            norm1: self.affine(&n("norm1"), d)?,
            attention: Attention {
                qkv: self.stacked("qkv", &qkv, (d, d))?,
                o_proj: self.projection(&n("attention.o_proj"), (d, d))?,
            },
            layer_scale1: self.named(&n("layer_scale1.lambda1"), &[d])?,
            norm2: self.affine(&n("norm2"), d)?,
            mlp: Mlp {
                up,
                down_proj: self.projection(&n("mlp.down_proj"), (d, inter))?,
            },
            layer_scale2: self.named(&n("layer_scale2.lambda1"), &[d])?,
        })
    }

    fn weights(&self, c: &ModelConfig) -> Result<Weights> {
        let (g, w, b) = (self.gpu, self.weights, &c.backbone);
        let (d, hd, cp) = (b.hidden_size, b.head_dim(), c.heads.channels);
        let pk = b.num_channels * b.patch_size * b.patch_size;
        let layers = (0..b.num_hidden_layers)
            .map(|l| self.block(c, l))
            .collect::<Result<Vec<_>>>()?;
        let prefix = concat(&[
            &w.get("embeddings.cls_token").data,
            &w.get_or_zeros("embeddings.register_tokens", 0),
        ]);
        let (hp, wp) = c.patch_grid();
        let (cos, sin) = rope::tables(hp, wp, hd, b.rope_theta);
        Ok(Weights {
            embeddings: Embeddings {
                patch_embeddings: self.projection("embeddings.patch_embeddings", (d, pk))?,
                prefix: self.tensor("prefix", &prefix, &[c.prefix_tokens(), d])?,
            },
            layers,
            norm: self.affine("norm", d)?,
            heads: HeadWeights {
                proj: self.projection("proj", (cp, d))?,
                heads: Affine {
                    weight: GpuTensor::storage(g, "head_w", &[3, cp], (3 * cp * 4) as u64)?,
                    bias: GpuTensor::storage(g, "head_b", &[4], 16)?,
                },
            },
            rope: Rope {
                cos: self.tensor("rope.cos", &cos, &[hp * wp, hd])?,
                sin: self.tensor("rope.sin", &sin, &[hp * wp, hd])?,
            },
        })
    }
}

/// One batch's activations (rows = batch · tokens, or batch · output cells).
struct Activations {
    /// normalized images [B, 3, H, W]
    image: GpuTensor,
    /// [B·patches, C·p·p]
    patches: GpuTensor,
    /// the residual stream [B·N, D]: CLS, registers, patches row-major, per image
    x: GpuTensor,
    /// LayerNorm's output [B·N, D]
    xn: GpuTensor,
    /// [B·N, 3D]
    qkv: GpuTensor,
    /// attention's output [B·N, D]
    att: GpuTensor,
    /// the MLP's hidden activation [B·N, I]
    hidden: GpuTensor,
    /// the gated MLP's gate | up [B·N, 2I]
    gate_up: Option<GpuTensor>,
    /// patch tokens pooled to the output grid [B·cells, D]
    pooled: GpuTensor,
    /// φ [B·cells, C′]
    phi: GpuTensor,
    /// π [B·cells]
    pi: GpuTensor,
    /// d [B·cells]
    d: GpuTensor,
    /// the split-key attention's partials, when the key range is split
    partials: Option<wgpu::Buffer>,
}

/// What each launch of a batch's plan needs: sizes, the attention's split, the cost units.
struct Batch {
    size: usize,
    /// token rows, batch · tokens
    m: usize,
    /// output cells, batch · grid_h · grid_w
    cells: usize,
    rope: rope::Shape,
    /// key ranges of the attention (1: not split)
    splits: usize,
    /// bytes per weight element, for the counted memory traffic
    wb: usize,
}

impl Batch {
    fn ln_cost(&self, d: usize) -> Cost {
        Cost::pass(self.m * d, 8.0)
    }
}

/// Activation buffers and the recorded dispatches for one batch size.
struct Plan {
    acts: Activations,
    readback: wgpu::Buffer,
    dispatches: Vec<Dispatch>,
    /// raw frames' bytes and one frame launch per image (grown only for a bigger batch of bytes)
    staging: Option<Staging>,
    /// submitted, not yet read back
    busy: bool,
}

impl Plan {
    /// Every launch of a batch in order: the frame launches (when frames were staged), then the
    /// model's.
    fn launches(&self) -> impl Iterator<Item = &Dispatch> {
        let staged = self.staging.iter().flat_map(|s| s.dispatches.iter());
        staged.chain(self.dispatches.iter())
    }
}

struct Staging {
    buf: wgpu::Buffer,
    bytes: usize,
    dispatches: Vec<Dispatch>,
    /// unified memory: `buf` is mapped for writing (set by the map callback)
    mapped: Arc<AtomicBool>,
    /// unified memory: a `map_async` for writing was asked and has not completed yet
    map_requested: bool,
}

/// A batch submitted with [`Student::submit_frames`] whose maps are not read back yet.
#[derive(Debug)]
#[must_use = "a submitted batch must be finished to read its maps and free its slot"]
pub struct Pending {
    key: (usize, usize),
    want_features: bool,
}

impl Pending {
    pub fn batch(&self) -> usize {
        self.key.0
    }
}

pub struct Student {
    gpu: Arc<Gpu>,
    pub config: ModelConfig,
    precision: Precision,
    kernels: Kernels,
    w: Weights,
    head_rows: (Vec<f32>, [f32; 2]),
    /// by (batch size, slot): slots let one batch be in flight while the next is uploaded
    plans: HashMap<(usize, usize), Plan>,
    /// seconds spent compiling the kernels in [`Student::new`]
    compile_s: f64,
    /// bytes of the weight buffers
    weight_bytes: u64,
    /// unified memory: batches staged through the mapped buffer, and how many of them had to
    /// wait on the queue for the mapping (see [`Student::unified_uploads`])
    mapped_uploads: usize,
    queue_waits: usize,
    /// submits so far, and the one (1-based) that fails on purpose: the test-only failure hook
    /// `TRAVPRO_TEST_FAIL_SUBMIT=N` (a GPU error mid-run, as a validation error would give)
    submits: usize,
    fail_submit: Option<usize>,
    /// the submit (1-based) before which the device is destroyed: the test-only device-loss
    /// hook `TRAVPRO_TEST_LOSE_DEVICE=N`
    lose_device: Option<usize>,
}

fn concat(parts: &[&[f32]]) -> Vec<f32> {
    parts.iter().flat_map(|p| p.iter().copied()).collect()
}

impl Student {
    /// Uploads the weights and compiles the kernels (f32 GEMMs).
    pub fn new(gpu: Arc<Gpu>, weights: &StudentWeights) -> Result<Student> {
        Student::with_precision(gpu, weights, Precision::F32)
    }

    /// As [`Student::new`], with the GEMM weights (qkv, o, up/gate_up, down, patch embedding,
    /// proj) stored and multiplied at `precision`; everything else stays f32. F16 on an adapter
    /// without `SHADER_F16` is an error ([`Precision::auto`] falls back to F32).
    pub fn with_precision(
        gpu: Arc<Gpu>,
        weights: &StudentWeights,
        precision: Precision,
    ) -> Result<Student> {
        let options = StudentOptions {
            precision,
            ..Default::default()
        };
        Student::with_options(gpu, weights, options)
    }

    /// As [`Student::new`], built as `options` says. The cooperative-matrix GEMM reads f16
    /// weights: [`GemmPath::Coop`] needs [`Precision::F16`].
    pub fn with_options(
        gpu: Arc<Gpu>,
        weights: &StudentWeights,
        options: StudentOptions,
    ) -> Result<Student> {
        let precision = options.precision;
        let coop = match options.gemm {
            GemmPath::Portable => false,
            GemmPath::Auto => precision == Precision::F16 && gpu.coop_matrix(),
            GemmPath::Coop => {
                if precision != Precision::F16 {
                    bail!("the cooperative-matrix GEMM reads f16 weights: use precision f16");
                }
                true
            }
        };
        weights.validate_shapes()?;
        let c = weights.config.clone();
        // every buffer sized on the CPU first: a model that cannot fit is refused before upload
        super::sizes::check_fits(&c, DType::from(precision).size() as u64, gpu.max_binding())?;
        let bytes_before = gpu.buffer_bytes();
        let t = std::time::Instant::now();
        let kernels = Kernels::new(&gpu, &c, options, coop)?;
        let compile_s = t.elapsed().as_secs_f64();
        let uploader = Uploader {
            gpu: &gpu,
            weights,
            gemm: precision.into(),
        };
        let w = uploader.weights(&c)?;
        let head_rows = (
            concat(&[
                &weights.get("nonground.weight").data,
                &weights.get("preference.weight").data,
            ]),
            [
                weights.get("nonground.bias").data[0],
                weights.get("preference.bias").data[0],
            ],
        );
        let env = |name: &str| std::env::var(name).ok().and_then(|v| v.parse().ok());
        let mut s = Student {
            gpu,
            config: c,
            precision,
            kernels,
            w,
            head_rows,
            plans: HashMap::new(),
            compile_s,
            weight_bytes: 0,
            mapped_uploads: 0,
            queue_waits: 0,
            submits: 0,
            fail_submit: env("TRAVPRO_TEST_FAIL_SUBMIT"),
            lose_device: env("TRAVPRO_TEST_LOSE_DEVICE"),
        };
        s.weight_bytes = s.gpu.buffer_bytes() - bytes_before;
        s.set_site(None)?;
        if let Err(e) = s.gpu.save_pipeline_cache() {
            eprintln!("travpro: warning: {e:#}");
        }
        Ok(s)
    }

    pub fn gpu(&self) -> &Arc<Gpu> {
        &self.gpu
    }

    /// Which GEMM (and attention) kernels run: `portable (tile …)`, or `coop` with
    /// `+ coop attention` where the attention runs on cooperative matrices too.
    pub fn gemm_path(&self) -> String {
        let gemm = match &self.kernels.linear {
            GemmKernel::Portable(l) => format!("portable ({:?} tiles)", l.tile()),
            GemmKernel::Coop(_) => "coop".into(),
        };
        match self.kernels.attention {
            AttentionKernel::Coop(_) => format!("{gemm} + coop attention"),
            AttentionKernel::Portable(_) => gemm,
        }
    }

    /// The GEMMs' precision.
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// Activates a site adapter (`Some`) or none: d′ = d + residual(φ). No reload, no rebuild.
    pub fn set_site(&mut self, site: Option<&Site>) -> Result<()> {
        let cp = self.config.heads.channels;
        let mut w = self.head_rows.0.clone();
        let mut b = vec![self.head_rows.1[0], self.head_rows.1[1], 0.0, 0.0];
        match site {
            Some(s) => {
                if s.weight.len() != cp {
                    bail!(
                        "site adapter has C′ = {}, the model has C′ = {cp}",
                        s.weight.len()
                    );
                }
                w.extend_from_slice(&s.weight);
                b[2] = s.bias;
            }
            None => w.extend(std::iter::repeat_n(0.0, cp)),
        }
        self.gpu.queue.write_buffer(
            &self.w.heads.heads.weight.buffer,
            0,
            bytemuck::cast_slice(&w),
        );
        self.gpu
            .queue
            .write_buffer(&self.w.heads.heads.bias.buffer, 0, bytemuck::cast_slice(&b));
        Ok(())
    }

    /// Bytes per image of the largest activation buffer (each must fit one storage binding).
    fn largest_per_image(&self) -> u64 {
        // checked in Student::new (check_fits): a batch of one's sizes do not overflow
        super::sizes::plan_sizes(&self.config, 1, 4)
            .map(|s| s.largest_activation())
            .unwrap_or(u64::MAX)
            .max(1)
    }

    /// The largest batch whose activations fit this adapter's storage-binding limit.
    pub fn max_batch(&self) -> usize {
        (self.gpu.max_binding() / self.largest_per_image()).max(1) as usize
    }

    /// Input floats per image: normalized CHW at the model's input size.
    pub fn input_len(&self) -> usize {
        let h = &self.config.heads;
        self.config.backbone.num_channels * h.image_h * h.image_w
    }

    /// A batch's activation tensors, each the size Student::new checked (checked arithmetic).
    fn activations(&self, batch: usize, partials: Option<wgpu::Buffer>) -> Result<Activations> {
        let (g, c) = (&self.gpu, &self.config);
        let b = &c.backbone;
        let (d, inter) = (b.hidden_size, b.intermediate_size);
        let (m, cells, np) = (
            batch * c.tokens(),
            batch * c.cells(),
            c.patch_grid().0 * c.patch_grid().1,
        );
        let sz = super::sizes::plan_sizes(c, batch, 4)?;
        let t =
            |name: &str, shape: &[usize]| GpuTensor::storage(g, name, shape, sz.activation(name));
        let (h, w, ch, p) = (
            c.heads.image_h,
            c.heads.image_w,
            b.num_channels,
            b.patch_size,
        );
        Ok(Activations {
            image: t("image", &[batch, ch, h, w])?,
            patches: t("patches", &[batch * np, ch * p * p])?,
            x: t("x", &[m, d])?,
            xn: t("xn", &[m, d])?,
            qkv: t("qkv", &[m, 3 * d])?,
            att: t("att", &[m, d])?,
            hidden: t("mlp", &[m, inter])?,
            gate_up: match b.use_gated_mlp {
                true => Some(t("gate_up", &[m, 2 * inter])?),
                false => None,
            },
            pooled: t("pooled", &[cells, d])?,
            phi: t("phi", &[cells, c.heads.channels])?,
            pi: t("pi", &[cells])?,
            d: t("d", &[cells])?,
            partials,
        })
    }

    /// The attention's key ranges for `rs` (batch 1 gives too few workgroups for a big GPU:
    /// split the key range, as far as the partials fit one binding) and their partials buffer.
    fn attention_split(&self, rs: &rope::Shape) -> Result<(usize, Option<wgpu::Buffer>)> {
        let (a, g) = (&self.kernels.attention, &self.gpu);
        let mut splits = a.splits_for(rs);
        while splits > 1 && a.scratch_bytes(rs, splits) > g.max_binding() {
            splits -= 1;
        }
        let partials = match a.scratch_bytes(rs, splits) {
            0 => None,
            bytes => Some(g.storage("attention.partials", bytes)?),
        };
        Ok((splits, partials))
    }

    fn build_plan(&self, batch: usize) -> Result<Plan> {
        let c = &self.config;
        let b = &c.backbone;
        let (hp, wp) = c.patch_grid();
        let rope = rope::Shape {
            batch,
            tokens: c.tokens(),
            prefix: c.prefix_tokens(),
            hp,
            wp,
            heads: b.num_attention_heads,
            head_dim: b.head_dim(),
        };
        let (splits, partials) = self.attention_split(&rope)?;
        let bt = Batch {
            size: batch,
            m: batch * c.tokens(),
            cells: batch * c.cells(),
            rope,
            splits,
            wb: DType::from(self.precision).size(),
        };
        let acts = self.activations(batch, partials)?;
        let sz = super::sizes::plan_sizes(c, batch, 4)?;
        let readback = self.gpu.readback("readback", sz.activation("readback"));
        let mut ds = Vec::new();
        self.record_embed(&acts, &bt, &mut ds)?;
        for block in &self.w.layers {
            self.record_block(block, &acts, &bt, &mut ds)?;
        }
        self.record_heads(&acts, &bt, &mut ds)?;
        Ok(Plan {
            acts,
            readback,
            dispatches: ds,
            staging: None,
            busy: false,
        })
    }

    /// Tokens [CLS, registers…, patches row-major] per image into x: patchify, the patch
    /// embedding GEMM scattered behind each image's prefix rows, then the prefix tokens.
    fn record_embed(&self, a: &Activations, bt: &Batch, ds: &mut Vec<Dispatch>) -> Result<()> {
        let (g, k, c) = (&self.gpu, &self.kernels, &self.config);
        let b = &c.backbone;
        let (batch, d, p) = (bt.size, b.hidden_size, b.patch_size);
        let (n, r1, np) = (bt.rope.tokens, bt.rope.prefix, bt.rope.hp * bt.rope.wp);
        let pk = b.num_channels * p * p;
        let f_pe = Family::PatchEmbed;
        let es = embed::Shape {
            batch,
            channels: b.num_channels,
            height: c.heads.image_h,
            width: c.heads.image_w,
            patch: p,
            prefix: r1,
            hidden: d,
        };
        let pixels = batch * np * pk;
        ds.push(
            k.embed
                .record_patchify(g, &es, &a.image.buffer, &a.patches.buffer)
                .tagged(f_pe, Cost::pass(pixels, 0.0)),
        );
        let into_seq = Scatter {
            rows_per_group: np,
            group_stride: n,
            group_offset: r1,
        };
        let patch = GemmArgs {
            epi: Epilogue::Bias,
            x: &a.patches,
            affine: &self.w.embeddings.patch_embeddings,
            gamma: None,
            y: &a.x,
            scatter: into_seq,
        };
        let cost = Cost::gemm(batch * np, d, pk, bt.wb, false);
        ds.push(k.linear.record(g, patch)?.tagged(f_pe, cost));
        ds.push(
            k.embed
                .record_prefix(g, &es, &self.w.embeddings.prefix.buffer, &a.x.buffer)
                .tagged(f_pe, Cost::pass(batch * r1 * d, 0.0)),
        );
        Ok(())
    }

    /// One transformer layer on x: x += γ₁ ⊙ o_proj(attn(norm1 x)); x += γ₂ ⊙ mlp(norm2 x).
    fn record_block(
        &self,
        block: &Block,
        a: &Activations,
        bt: &Batch,
        ds: &mut Vec<Dispatch>,
    ) -> Result<()> {
        let (g, k) = (&self.gpu, &self.kernels);
        let (d, eps) = (
            self.config.backbone.hidden_size,
            self.config.backbone.layer_norm_eps as f32,
        );
        ds.push(
            k.layernorm
                .record(g, &a.x, &block.norm1, &a.xn, eps)
                .tagged(Family::LayerNorm, bt.ln_cost(d)),
        );
        self.record_attention(block, a, bt, ds)?;
        ds.push(
            k.layernorm
                .record(g, &a.x, &block.norm2, &a.xn, eps)
                .tagged(Family::LayerNorm, bt.ln_cost(d)),
        );
        self.record_mlp(block, a, bt, ds)
    }

    /// x += γ₁ ⊙ o_proj(attention(qkv(xn))), RoPE on the patch tokens' q and k inside the
    /// attention kernel.
    fn record_attention(
        &self,
        block: &Block,
        a: &Activations,
        bt: &Batch,
        ds: &mut Vec<Dispatch>,
    ) -> Result<()> {
        let (g, k) = (&self.gpu, &self.kernels);
        let (m, s, d) = (bt.m, &bt.rope, self.config.backbone.hidden_size);
        let all = Scatter::contiguous(m);
        let qkv = GemmArgs {
            epi: Epilogue::Bias,
            x: &a.xn,
            affine: &block.attention.qkv,
            gamma: None,
            y: &a.qkv,
            scatter: all,
        };
        let cost = Cost::gemm(m, 3 * d, d, bt.wb, false);
        ds.push(k.linear.record(g, qkv)?.tagged(Family::Qkv, cost));
        let att_cost = Cost {
            flops: 4.0 * (s.batch * s.heads * s.tokens * s.tokens * s.head_dim) as f64,
            bytes: 4.0 * (m * 4 * d) as f64,
        };
        let partial_len = (k.attention.scratch_bytes(s, bt.splits) / 4) as usize;
        let split = a.partials.as_ref().map(|p| (p, bt.splits));
        let io = (&a.qkv, &self.w.rope, &a.att);
        for (i, l) in k.attention.record(g, s, io, split).into_iter().enumerate() {
            // the partial launch carries the work; the merge reads and writes the partials
            let cost = if i == 0 {
                att_cost
            } else {
                Cost::pass(partial_len, 4.0)
            };
            ds.push(l.tagged(Family::Attention, cost));
        }
        let o = GemmArgs {
            epi: Epilogue::Residual,
            x: &a.att,
            affine: &block.attention.o_proj,
            gamma: Some(&block.layer_scale1),
            y: &a.x,
            scatter: all,
        };
        let cost = Cost::gemm(m, d, d, bt.wb, true);
        ds.push(k.linear.record(g, o)?.tagged(Family::OutProj, cost));
        Ok(())
    }

    /// x += γ₂ ⊙ down(act(up(xn))), or down(act(gate)·up) for the gated MLP.
    fn record_mlp(
        &self,
        block: &Block,
        a: &Activations,
        bt: &Batch,
        ds: &mut Vec<Dispatch>,
    ) -> Result<()> {
        let (g, k, b) = (&self.gpu, &self.kernels, &self.config.backbone);
        let (m, d, inter) = (bt.m, b.hidden_size, b.intermediate_size);
        let all = Scatter::contiguous(m);
        let mlp_width = if b.use_gated_mlp { 2 * inter } else { inter };
        let up_cost = Cost::gemm(m, mlp_width, d, bt.wb, false);
        let gated = k.glu.as_ref().zip(a.gate_up.as_ref());
        let (epi, y) = match gated {
            Some((_, gu)) => (Epilogue::Bias, gu),
            None => (up_epilogue(b.activation()?), &a.hidden),
        };
        let up = GemmArgs {
            epi,
            x: &a.xn,
            affine: &block.mlp.up,
            gamma: None,
            y,
            scatter: all,
        };
        ds.push(k.linear.record(g, up)?.tagged(Family::Mlp, up_cost));
        if let Some((glu, gu)) = gated {
            ds.push(
                glu.record(g, &gu.buffer, &a.hidden.buffer, m, inter)
                    .tagged(Family::Mlp, Cost::pass(m * inter, 6.0)),
            );
        }
        let down = GemmArgs {
            epi: Epilogue::Residual,
            x: &a.hidden,
            affine: &block.mlp.down_proj,
            gamma: Some(&block.layer_scale2),
            y: &a.x,
            scatter: all,
        };
        let cost = Cost::gemm(m, d, inter, bt.wb, true);
        ds.push(k.linear.record(g, down)?.tagged(Family::Mlp, cost));
        Ok(())
    }

    /// The final LayerNorm, patch tokens pooled to the grid, φ = GELU(proj), then π and d.
    fn record_heads(&self, a: &Activations, bt: &Batch, ds: &mut Vec<Dispatch>) -> Result<()> {
        let (g, k, c) = (&self.gpu, &self.kernels, &self.config);
        let b = &c.backbone;
        let (d, cp, cells, s) = (b.hidden_size, c.heads.channels, bt.cells, &bt.rope);
        let f_h = Family::Heads;
        ds.push(
            k.layernorm
                .record(g, &a.x, &self.w.norm, &a.xn, b.layer_norm_eps as f32)
                .tagged(Family::LayerNorm, bt.ln_cost(d)),
        );
        let ps = pool::Shape {
            batch: bt.size,
            tokens: s.tokens,
            prefix: s.prefix,
            hp: s.hp,
            wp: s.wp,
            gh: c.heads.grid_h,
            gw: c.heads.grid_w,
            d,
        };
        ds.push(
            k.pool
                .record(g, &ps, &a.xn.buffer, &a.pooled.buffer)
                .tagged(f_h, Cost::pass(bt.size * s.hp * s.wp * d, 1.0)),
        );
        let proj = GemmArgs {
            epi: Epilogue::Gelu,
            x: &a.pooled,
            affine: &self.w.heads.proj,
            gamma: None,
            y: &a.phi,
            scatter: Scatter::contiguous(cells),
        };
        let cost = Cost::gemm(cells, cp, d, bt.wb, false);
        ds.push(k.linear.record(g, proj)?.tagged(f_h, cost));
        ds.push(
            k.heads
                .record(g, &a.phi, &self.w.heads.heads, &a.pi, &a.d)
                .tagged(f_h, Cost::pass(cells * cp, 6.0)),
        );
        Ok(())
    }

    fn ensure_plan(&mut self, key: (usize, usize)) -> Result<()> {
        if self.plans.contains_key(&key) {
            return Ok(());
        }
        let batch = key.0;
        let oom = self
            .gpu
            .device
            .push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let plan = self.build_plan(batch);
        if let Some(e) = pollster::block_on(oom.pop()) {
            bail!(
                "GPU out of memory allocating the activations of a batch of {batch}: {e}; try --batch {}",
                (batch / 2).max(1)
            );
        }
        self.plans.insert(key, plan?);
        if let Err(e) = self.gpu.save_pipeline_cache() {
            eprintln!("travpro: warning: {e:#}");
        }
        Ok(())
    }

    /// Runs a batch. `images` holds `batch` normalized CHW images at the model's input size
    /// ([`Student::input_len`] floats each). One submit; blocks until the maps are read back.
    pub fn run(&mut self, images: &[f32], want_features: bool) -> Result<Vec<Maps>> {
        self.gpu.alive()?;
        let per = self.input_len();
        if images.is_empty() || !images.len().is_multiple_of(per) {
            bail!(
                "input holds {} floats, not a whole number of {per}-float images",
                images.len()
            );
        }
        let batch = images.len() / per;
        if batch > self.max_batch() {
            let mut out = Vec::with_capacity(batch);
            for chunk in images.chunks(self.max_batch() * per) {
                out.extend(self.run(chunk, want_features)?);
            }
            return Ok(out);
        }
        let key = (batch, 0);
        self.ensure_plan(key)?;
        let plan = &self.plans[&key];
        if plan.busy {
            bail!("slot 0 still holds a submitted batch of {batch}; finish it first");
        }
        self.gpu
            .queue
            .write_buffer(&plan.acts.image.buffer, 0, bytemuck::cast_slice(images));
        let pending = self
            .submit(key, want_features, false)
            .map_err(|e| self.lost_or(e))?;
        self.finish(pending)
    }

    /// Runs a batch of raw 8-bit frames (any size, stride and channel order): unpacked, resized
    /// and normalised on the GPU in the same submit as the model. Blocks until the maps are read.
    pub fn run_frames(&mut self, frames: &[Frame], want_features: bool) -> Result<Vec<Maps>> {
        let mut out = Vec::with_capacity(frames.len());
        let mut rest = frames;
        while !rest.is_empty() {
            let n = self.frames_per_submit(rest);
            let p = self.submit_frames(0, &rest[..n], want_features)?;
            out.extend(self.finish(p)?);
            rest = &rest[n..];
        }
        Ok(out)
    }

    /// How many of `frames` (at least one) one submit takes: at most [`Student::max_batch`], and
    /// no more pixels than one staging buffer (one storage binding) holds.
    pub fn frames_per_submit(&self, frames: &[Frame]) -> usize {
        let budget = self.max_frame_bytes();
        let mut bytes = 0usize;
        let mut n = 0;
        for f in frames.iter().take(self.max_batch()) {
            bytes += frame::staged_len(f);
            if n > 0 && bytes > budget {
                break;
            }
            n += 1;
        }
        n.max(1)
    }

    /// The most pixel bytes one submit may stage (a frame larger than this must be shrunk on
    /// the CPU first: [`crate::pipeline::preprocess::shrink_for_gpu`]).
    pub fn max_frame_bytes(&self) -> usize {
        (self.gpu.max_binding() as usize).saturating_sub(1 << 16)
    }

    /// Uploads `frames` (at most [`Student::max_batch`]) into slot `slot`'s buffers and submits
    /// them without waiting. A second slot can be submitted while the first is in flight; each
    /// slot holds one batch until [`Student::finish`] reads it. Buffers are allocated on a slot's
    /// first use and when a batch needs more staging bytes than before, never otherwise.
    pub fn submit_frames(
        &mut self,
        slot: usize,
        frames: &[Frame],
        want_features: bool,
    ) -> Result<Pending> {
        self.gpu.alive()?;
        self.stage_and_submit(slot, frames, want_features)
            .map_err(|e| self.lost_or(e))
    }

    /// A failure on a lost device is reported as [`DeviceLost`] (wgpu runs the device-lost
    /// callback on a poll), whatever error the loss caused first.
    fn lost_or(&self, e: anyhow::Error) -> anyhow::Error {
        let _ = self.gpu.device.poll(wgpu::PollType::Poll);
        match self.gpu.lost() {
            Some(why) if !crate::gpu::is_device_lost(&e) => {
                DeviceLost(format!("{why} ({e:#})")).into()
            }
            _ => e,
        }
    }

    fn stage_and_submit(
        &mut self,
        slot: usize,
        frames: &[Frame],
        want_features: bool,
    ) -> Result<Pending> {
        if frames.is_empty() {
            bail!("no frames to score");
        }
        if frames.len() > self.max_batch() {
            bail!(
                "{} frames in one submit; this adapter fits at most {}",
                frames.len(),
                self.max_batch()
            );
        }
        for (i, f) in frames.iter().enumerate() {
            f.validate().map_err(|e| anyhow!("frame {i}: {e:#}"))?;
        }
        let key = (frames.len(), slot);
        self.ensure_plan(key)?;
        if self.plans[&key].busy {
            bail!(
                "slot {slot} still holds a submitted batch of {}; finish it first",
                key.0
            );
        }
        let need: usize = frames.iter().map(frame::staged_len).sum();
        if need as u64 >= u32::MAX as u64 {
            bail!("frames of {need} bytes in one batch: at most 4 GiB");
        }
        self.ensure_staging(key, frames, need)?;
        if self.gpu.unified_memory {
            self.write_mapped(key, frames)?;
            self.mapped_uploads += 1;
        } else {
            self.write_queued(key, frames)?;
        }
        self.submit(key, want_features, true)
    }

    /// Slot `key`'s frame buffer (`need` bytes at least) and its frame launches, built on the
    /// slot's first frames and rebuilt only when a batch needs more bytes.
    fn ensure_staging(&mut self, key: (usize, usize), frames: &[Frame], need: usize) -> Result<()> {
        let (g, per) = (self.gpu.clone(), self.input_len());
        let (w, h) = (self.config.heads.image_w, self.config.heads.image_h);
        let plan = self.plans.get_mut(&key).expect("plan was built");
        if plan.staging.as_ref().is_some_and(|s| s.bytes >= need) {
            return Ok(());
        }
        let bytes = need.div_ceil(1 << 16) << 16;
        let buf = if g.unified_memory {
            g.mapped_storage("frames", bytes as u64)?
        } else {
            g.storage("frames", bytes as u64)?
        };
        let dispatches = (0..key.0)
            .map(|i| {
                let p = frame::Params::new(&frames[i], 0, w, h, i * per);
                let cost = Cost::pass(per, 20.0);
                self.kernels
                    .frame
                    .record(&g, &p, &buf, &plan.acts.image.buffer)
                    .tagged(Family::Preprocess, cost)
            })
            .collect();
        plan.staging = Some(Staging {
            buf,
            bytes,
            dispatches,
            mapped: Arc::new(AtomicBool::new(g.unified_memory)),
            map_requested: false,
        });
        Ok(())
    }

    /// Unified memory: writes `frames` into slot `key`'s mapped frame buffer (waiting for the
    /// mapping if it is not done yet) and unmaps it.
    fn write_mapped(&mut self, key: (usize, usize), frames: &[Frame]) -> Result<()> {
        let (g, per) = (self.gpu.clone(), self.input_len());
        let (w, h) = (self.config.heads.image_w, self.config.heads.image_h);
        let plan = self.plans.get_mut(&key).expect("plan was built");
        let st = plan.staging.as_mut().expect("staging was built");
        // mapped again by `finish` right after its readback, so this is normally set; if
        // not (the slot was never finished since), a non-blocking poll, then a wait
        if !st.mapped.load(Ordering::Acquire) {
            if !st.map_requested {
                map_for_writing(st);
                st.map_requested = true;
            }
            g.device
                .poll(wgpu::PollType::Poll)
                .map_err(|e| anyhow!("GPU poll failed: {e}"))?;
            if !st.mapped.load(Ordering::Acquire) {
                self.queue_waits += 1;
                g.device
                    .poll(wgpu::PollType::wait_indefinitely())
                    .map_err(|e| anyhow!("GPU poll failed: {e}"))?;
            }
        }
        st.map_requested = false;
        let st = plan.staging.as_ref().expect("staging was built");
        if !st.mapped.load(Ordering::Acquire) {
            bail!("mapping the frame buffer for writing failed");
        }
        let mut offset = 0;
        for (i, f) in frames.iter().enumerate() {
            let len = frame::staged_len(f);
            let span = f.span();
            {
                let mut view = st
                    .buf
                    .get_mapped_range_mut(offset as u64..(offset + len) as u64)
                    .map_err(|e| anyhow!("writing frame {i}: {e:?}"))?;
                view.slice(..span).copy_from_slice(&f.pixels[..span]);
                if len > span {
                    view.slice(span..).copy_from_slice(&[0u8; 4][..len - span]);
                }
            }
            st.dispatches[i].write_params(&g, &frame::Params::new(f, offset, w, h, i * per));
            offset += len;
        }
        st.buf.unmap();
        st.mapped.store(false, Ordering::Release);
        Ok(())
    }

    /// The copy path: writes `frames` into slot `key`'s frame buffer through the queue.
    fn write_queued(&self, key: (usize, usize), frames: &[Frame]) -> Result<()> {
        let (g, per) = (&self.gpu, self.input_len());
        let (w, h) = (self.config.heads.image_w, self.config.heads.image_h);
        let st = self.plans[&key]
            .staging
            .as_ref()
            .expect("staging was built");
        let mut offset = 0;
        for (i, f) in frames.iter().enumerate() {
            let len = frame::staged_len(f);
            let size = wgpu::BufferSize::new(len as u64).expect("a frame has pixels");
            let mut view = g
                .queue
                .write_buffer_with(&st.buf, offset as u64, size)
                .ok_or_else(|| anyhow!("staging frame {i} failed"))?;
            let span = f.span();
            view.slice(..span).copy_from_slice(&f.pixels[..span]);
            if len > span {
                view.slice(span..).copy_from_slice(&[0u8; 4][..len - span]);
            }
            drop(view);
            st.dispatches[i].write_params(g, &frame::Params::new(f, offset, w, h, i * per));
            offset += len;
        }
        Ok(())
    }

    /// Encodes (frame unpacking first when `frames`) the plan and the copies into its readback
    /// buffer, and submits.
    fn submit(
        &mut self,
        key: (usize, usize),
        want_features: bool,
        frames: bool,
    ) -> Result<Pending> {
        self.submits += 1;
        if self.lose_device == Some(self.submits) {
            // what a driver reset or a removed GPU does: every later call on the device fails
            self.gpu.device.destroy();
        }
        if self.fail_submit == Some(self.submits) {
            bail!(
                "GPU validation error while scoring a batch of {}: injected failure of submit {} \
                 (TRAVPRO_TEST_FAIL_SUBMIT)",
                key.0,
                self.submits
            );
        }
        let plan = self.plans.get_mut(&key).expect("plan was built");
        let g = &self.gpu;
        let batch = key.0;
        let cp = self.config.heads.channels;
        let total = batch * self.config.cells();
        let oom = g.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let invalid = g.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let mut enc = g.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            if frames {
                for d in &plan
                    .staging
                    .as_ref()
                    .expect("frames were staged")
                    .dispatches
                {
                    d.encode(&mut pass);
                }
            }
            for d in &plan.dispatches {
                d.encode(&mut pass);
            }
        }
        let fb = 4u64;
        enc.copy_buffer_to_buffer(
            &plan.acts.pi.buffer,
            0,
            &plan.readback,
            0,
            Some(total as u64 * fb),
        );
        enc.copy_buffer_to_buffer(
            &plan.acts.d.buffer,
            0,
            &plan.readback,
            total as u64 * fb,
            Some(total as u64 * fb),
        );
        if want_features {
            enc.copy_buffer_to_buffer(
                &plan.acts.phi.buffer,
                0,
                &plan.readback,
                2 * total as u64 * fb,
                Some((total * cp) as u64 * fb),
            );
        }
        g.queue.submit([enc.finish()]);
        if let Some(e) = pollster::block_on(invalid.pop()) {
            bail!("GPU validation error while scoring a batch of {batch}: {e}");
        }
        if let Some(e) = pollster::block_on(oom.pop()) {
            bail!(
                "GPU out of memory scoring a batch of {batch}: {e}; try --batch {}",
                (batch / 2).max(1)
            );
        }
        plan.busy = true;
        Ok(Pending { key, want_features })
    }

    /// Waits for a submitted batch and reads its maps back.
    pub fn finish(&mut self, pending: Pending) -> Result<Vec<Maps>> {
        self.gpu.alive()?;
        self.read_back(pending).map_err(|e| self.lost_or(e))
    }

    fn read_back(&mut self, pending: Pending) -> Result<Vec<Maps>> {
        let (batch, cells) = (pending.key.0, self.config.cells());
        let cp = self.config.heads.channels;
        let total = batch * cells;
        let len = if pending.want_features {
            total * (2 + cp)
        } else {
            2 * total
        };
        let plan = self
            .plans
            .get_mut(&pending.key)
            .ok_or_else(|| anyhow!("unknown batch"))?;
        plan.busy = false;
        let data = self.gpu.read_mapped(&plan.readback, len)?;
        if self.gpu.unified_memory {
            // the batch is done with the frame buffer: map it for the slot's next frames now,
            // so that submit_frames finds it mapped and does not wait
            if let Some(st) = plan.staging.as_mut() {
                if !st.mapped.load(Ordering::Acquire) && !st.map_requested {
                    map_for_writing(st);
                    st.map_requested = true;
                    self.gpu
                        .device
                        .poll(wgpu::PollType::Poll)
                        .map_err(|e| anyhow!("GPU poll failed: {e}"))?;
                }
            }
        }
        let (gh, gw) = (self.config.heads.grid_h, self.config.heads.grid_w);
        Ok((0..batch)
            .map(|i| Maps {
                grid_h: gh,
                grid_w: gw,
                nonground: data[i * cells..(i + 1) * cells].to_vec(),
                preference: data[total + i * cells..total + (i + 1) * cells].to_vec(),
                features: pending.want_features.then(|| {
                    data[2 * total + i * cells * cp..2 * total + (i + 1) * cells * cp].to_vec()
                }),
            })
            .collect())
    }
}

impl Student {
    /// Why the device was lost, once it is (then every call fails with [`DeviceLost`]).
    pub fn device_lost(&self) -> Option<String> {
        self.gpu.lost()
    }

    /// Unified memory: `(batches staged through the mapped frame buffer, of them those whose
    /// submit had to wait on the queue for the mapping)`. (0, 0) on the copy path.
    pub fn unified_uploads(&self) -> (usize, usize) {
        (self.mapped_uploads, self.queue_waits)
    }

    /// Seconds [`Student::new`] spent compiling kernels (through the pipeline cache, if any).
    pub fn compile_seconds(&self) -> f64 {
        self.compile_s
    }

    /// Bytes of GPU buffers holding the weights.
    pub fn weight_bytes(&self) -> u64 {
        self.weight_bytes
    }

    /// The summed counted cost of one batch of `batch` (built plan in slot 0 needed).
    pub fn counted_cost(&self, batch: usize) -> Option<Cost> {
        let plan = self.plans.get(&(batch, 0))?;
        Some(plan.launches().fold(Cost::default(), |a, d| Cost {
            flops: a.flops + d.cost.flops,
            bytes: a.bytes + d.cost.bytes,
        }))
    }

    /// The counted cost of every launch of one batch of `batch`, in launch order (built plan in
    /// slot 0 needed): the hardware-independent work a roofline model needs.
    pub fn counted_costs(&self, batch: usize) -> Option<Vec<(Family, Cost)>> {
        let plan = self.plans.get(&(batch, 0))?;
        Some(plan.launches().map(|d| (d.family, d.cost)).collect())
    }

    /// GPU time of every launch of the last batch submitted in slot 0 with `batch` images
    /// (frame preprocessing first when that batch came as frames), by timestamp queries:
    /// `(family, seconds, counted cost)` in launch order. Runs the batch once more; blocks.
    pub fn profile(&mut self, batch: usize) -> Result<Vec<(Family, f64, Cost)>> {
        let plan = self
            .plans
            .get(&(batch, 0))
            .ok_or_else(|| anyhow!("run a batch of {batch} before profiling it"))?;
        if plan.busy {
            bail!("a batch of {batch} is still in flight; finish it first");
        }
        let all: Vec<&Dispatch> = plan.launches().collect();
        let times = crate::ops::profile(&self.gpu, &all)?;
        Ok(all
            .iter()
            .zip(times)
            .map(|(d, t)| (d.family, t, d.cost))
            .collect())
    }
}

/// Asks for `st.buf` to be mapped for writing; `st.mapped` is set when the next poll completes it.
fn map_for_writing(st: &Staging) {
    let flag = st.mapped.clone();
    st.buf.slice(..).map_async(wgpu::MapMode::Write, move |r| {
        flag.store(r.is_ok(), Ordering::Release);
    });
}
