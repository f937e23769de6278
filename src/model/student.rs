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
use crate::ops::linear::{Epilogue, Precision, Scatter, Tile};
use crate::ops::{
    attention, coop, coop_attention, embed, glu, heads, layernorm, linear, pool, rope, Cost,
    Dispatch, Family,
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
enum Gemm {
    Portable(linear::Linear),
    Coop(coop::CoopLinear),
}

impl Gemm {
    #[allow(clippy::too_many_arguments)]
    fn try_record(
        &self,
        gpu: &Gpu,
        epi: Epilogue,
        x: &wgpu::Buffer,
        w: &wgpu::Buffer,
        bias: &wgpu::Buffer,
        gamma: &wgpu::Buffer,
        y: &wgpu::Buffer,
        shape: (usize, usize, usize),
        scatter: Scatter,
    ) -> Result<Dispatch> {
        match self {
            Gemm::Portable(l) => l.try_record(gpu, epi, x, w, bias, gamma, y, shape, scatter),
            Gemm::Coop(c) => Ok(c.record(gpu, epi, x, w, bias, gamma, y, shape, scatter)),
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

    #[allow(clippy::too_many_arguments)]
    fn record_split(
        &self,
        gpu: &Gpu,
        s: &rope::Shape,
        qkv: &wgpu::Buffer,
        cos: &wgpu::Buffer,
        sin: &wgpu::Buffer,
        out: &wgpu::Buffer,
        scratch: Option<&wgpu::Buffer>,
        splits: usize,
    ) -> Vec<Dispatch> {
        match self {
            AttentionKernel::Portable(a) => {
                a.record_split(gpu, s, qkv, cos, sin, out, scratch, splits)
            }
            AttentionKernel::Coop(a) => a.record_split(gpu, s, qkv, cos, sin, out, scratch, splits),
        }
    }
}

struct Kernels {
    linear: Gemm,
    layernorm: layernorm::LayerNorm,
    embed: embed::Embed,
    attention: AttentionKernel,
    glu: Option<glu::Glu>,
    pool: pool::Pool,
    heads: heads::Heads,
    frame: FrameOp,
}

struct LayerBuffers {
    norm1: (wgpu::Buffer, wgpu::Buffer),
    /// [3D, D] rows q, k, v and its bias (zeros where the config has none)
    qkv: (wgpu::Buffer, wgpu::Buffer),
    o: (wgpu::Buffer, wgpu::Buffer),
    ls1: wgpu::Buffer,
    norm2: (wgpu::Buffer, wgpu::Buffer),
    /// [I, D], or [2I, D] (gate | up) for the gated MLP
    up: (wgpu::Buffer, wgpu::Buffer),
    down: (wgpu::Buffer, wgpu::Buffer),
    ls2: wgpu::Buffer,
}

struct WeightBuffers {
    prefix: wgpu::Buffer,
    patch: (wgpu::Buffer, wgpu::Buffer),
    layers: Vec<LayerBuffers>,
    norm: (wgpu::Buffer, wgpu::Buffer),
    proj: (wgpu::Buffer, wgpu::Buffer),
    /// [3, C′]: nonground, preference, residual (the active site; zeros when none)
    head_w: wgpu::Buffer,
    /// [b_n, b_p, b_r, 0]
    head_b: wgpu::Buffer,
    cos: wgpu::Buffer,
    sin: wgpu::Buffer,
}

/// Activation buffers and the recorded dispatches for one batch size.
struct Plan {
    image: wgpu::Buffer,
    pi: wgpu::Buffer,
    d: wgpu::Buffer,
    phi: wgpu::Buffer,
    readback: wgpu::Buffer,
    dispatches: Vec<Dispatch>,
    _keep: Vec<wgpu::Buffer>,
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
    w: WeightBuffers,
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
        let weight_bytes = match precision {
            Precision::F32 => 4,
            Precision::F16 => 2,
        };
        super::sizes::check_fits(&c, weight_bytes, gpu.max_binding())?;
        let b = &c.backbone;
        let (d, inter, hd) = (b.hidden_size, b.intermediate_size, b.head_dim());
        let act = b.activation()?;
        let bytes_before = gpu.buffer_bytes();
        let t = std::time::Instant::now();
        let linear = match coop {
            true => {
                precision.check(&gpu)?;
                match coop::CoopLinear::new(&gpu) {
                    Ok(c) => Gemm::Coop(c),
                    // Auto: whatever keeps the coop kernel from building falls back
                    Err(_) if options.gemm == GemmPath::Auto => {
                        Gemm::Portable(linear::Linear::with_config(&gpu, precision, options.tile)?)
                    }
                    Err(e) => return Err(e),
                }
            }
            false => Gemm::Portable(linear::Linear::with_config(&gpu, precision, options.tile)?),
        };
        // the cooperative-matrix attention only where the GEMM resolved to cooperative matrices
        let coop_gemm = matches!(linear, Gemm::Coop(_));
        let kernels = Kernels {
            linear,
            layernorm: layernorm::LayerNorm::new(&gpu)?,
            embed: embed::Embed::new(&gpu)?,
            attention: AttentionKernel::new(&gpu, hd, coop_gemm)?,
            glu: if b.use_gated_mlp {
                Some(glu::Glu::new(&gpu, act)?)
            } else {
                None
            },
            pool: pool::Pool::new(&gpu)?,
            heads: heads::Heads::new(&gpu)?,
            frame: FrameOp::new(&gpu)?,
        };
        if let Gemm::Portable(l) = &kernels.linear {
            // every GEMM pipeline the plans will use, compiled now (start-up, pipeline cache)
            let (cp, pk) = (
                c.heads.channels,
                b.num_channels * b.patch_size * b.patch_size,
            );
            let up = if b.use_gated_mlp {
                (Epilogue::Bias, 2 * inter)
            } else {
                match act {
                    glu::Act::Gelu => (Epilogue::Gelu, inter),
                    glu::Act::Silu => (Epilogue::Silu, inter),
                }
            };
            for (epi, n, k) in [
                (Epilogue::Bias, d, pk),
                (Epilogue::Bias, 3 * d, d),
                (Epilogue::Residual, d, d),
                (up.0, up.1, d),
                (Epilogue::Residual, d, inter),
                (Epilogue::Gelu, cp, d),
            ] {
                l.prepare(&gpu, epi, n, k)?;
            }
        }
        let compile_s = t.elapsed().as_secs_f64();
        let up = |name: &str| gpu.upload(name, &weights.get(name).data);
        // GEMM weights: f32, or f16 (the format `linear` reads at Precision::F16)
        let gemm_w = |name: &str, data: &[f32]| match precision {
            Precision::F32 => gpu.upload(name, data),
            Precision::F16 => gpu.upload_f16(name, data),
        };
        let up_or_zeros =
            |name: &str, len: usize| gpu.upload(name, &weights.get_or_zeros(name, len));
        let pair = |prefix: &str, len: usize| -> Result<(wgpu::Buffer, wgpu::Buffer)> {
            Ok((
                up(&format!("{prefix}.weight"))?,
                up_or_zeros(&format!("{prefix}.bias"), len)?,
            ))
        };
        let gemm_pair = |prefix: &str, len: usize| -> Result<(wgpu::Buffer, wgpu::Buffer)> {
            let name = format!("{prefix}.weight");
            Ok((
                gemm_w(&name, &weights.get(&name).data)?,
                up_or_zeros(&format!("{prefix}.bias"), len)?,
            ))
        };
        let mut layers = Vec::with_capacity(b.num_hidden_layers);
        for l in 0..b.num_hidden_layers {
            let n = |s: &str| format!("layer.{l}.{s}");
            let qkv_w = concat(&[
                &weights.get(&n("attention.q_proj.weight")).data,
                &weights.get(&n("attention.k_proj.weight")).data,
                &weights.get(&n("attention.v_proj.weight")).data,
            ]);
            let qkv_b = concat(&[
                &weights.get_or_zeros(&n("attention.q_proj.bias"), d),
                &weights.get_or_zeros(&n("attention.k_proj.bias"), d),
                &weights.get_or_zeros(&n("attention.v_proj.bias"), d),
            ]);
            let up_pair = if b.use_gated_mlp {
                let w = concat(&[
                    &weights.get(&n("mlp.gate_proj.weight")).data,
                    &weights.get(&n("mlp.up_proj.weight")).data,
                ]);
                let bb = concat(&[
                    &weights.get_or_zeros(&n("mlp.gate_proj.bias"), inter),
                    &weights.get_or_zeros(&n("mlp.up_proj.bias"), inter),
                ]);
                (gemm_w("gate_up", &w)?, gpu.upload("gate_up.bias", &bb)?)
            } else {
                gemm_pair(&n("mlp.up_proj"), inter)?
            };
            layers.push(LayerBuffers {
                norm1: pair(&n("norm1"), d)?,
                qkv: (gemm_w("qkv", &qkv_w)?, gpu.upload("qkv.bias", &qkv_b)?),
                o: gemm_pair(&n("attention.o_proj"), d)?,
                ls1: up(&n("layer_scale1.lambda1"))?,
                norm2: pair(&n("norm2"), d)?,
                up: up_pair,
                down: gemm_pair(&n("mlp.down_proj"), d)?,
                ls2: up(&n("layer_scale2.lambda1"))?,
            });
        }
        let prefix = concat(&[
            &weights.get("embeddings.cls_token").data,
            &weights.get_or_zeros("embeddings.register_tokens", 0),
        ]);
        let (hp, wp) = c.patch_grid();
        let (cos, sin) = rope::tables(hp, wp, hd, b.rope_theta);
        let cp = c.heads.channels;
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
        let w = WeightBuffers {
            prefix: gpu.upload("prefix", &prefix)?,
            patch: gemm_pair("embeddings.patch_embeddings", d)?,
            layers,
            norm: pair("norm", d)?,
            proj: gemm_pair("proj", cp)?,
            head_w: gpu.storage("head_w", (3 * cp * 4) as u64)?,
            head_b: gpu.storage("head_b", 16)?,
            cos: gpu.upload("rope.cos", &cos)?,
            sin: gpu.upload("rope.sin", &sin)?,
        };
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
            fail_submit: std::env::var("TRAVPRO_TEST_FAIL_SUBMIT")
                .ok()
                .and_then(|v| v.parse().ok()),
            lose_device: std::env::var("TRAVPRO_TEST_LOSE_DEVICE")
                .ok()
                .and_then(|v| v.parse().ok()),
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
            Gemm::Portable(l) => format!("portable ({:?} tiles)", l.tile()),
            Gemm::Coop(_) => "coop".into(),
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
        self.gpu
            .queue
            .write_buffer(&self.w.head_w, 0, bytemuck::cast_slice(&w));
        self.gpu
            .queue
            .write_buffer(&self.w.head_b, 0, bytemuck::cast_slice(&b));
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

    fn build_plan(&self, batch: usize) -> Result<Plan> {
        let g = &self.gpu;
        let c = &self.config;
        let b = &c.backbone;
        let k = &self.kernels;
        let (d, inter, heads) = (b.hidden_size, b.intermediate_size, b.num_attention_heads);
        let (hp, wp) = c.patch_grid();
        let (n, r1, np) = (c.tokens(), c.prefix_tokens(), hp * wp);
        let m = batch * n;
        let cp = c.heads.channels;
        let cells = batch * c.cells();
        let p = b.patch_size;
        // the sizes Student::new checked, for this batch (checked arithmetic)
        let sz = super::sizes::plan_sizes(c, batch, 4)?;
        let buf = |name: &str| g.storage(name, sz.activation(name));
        let image = buf("image")?;
        let patches = buf("patches")?;
        let x = buf("x")?;
        let xn = buf("xn")?;
        let qkv = buf("qkv")?;
        let att = buf("att")?;
        let hidden = buf("mlp")?;
        let gated = if b.use_gated_mlp {
            Some(buf("gate_up")?)
        } else {
            None
        };
        let pooled = buf("pooled")?;
        let phi = buf("phi")?;
        let pi = buf("pi")?;
        let dd = buf("d")?;
        let readback = g.readback("readback", sz.activation("readback"));
        let eps = b.layer_norm_eps as f32;
        let w = &self.w;
        // bytes per weight element, for the counted memory traffic
        let wb = match self.precision {
            Precision::F32 => 4,
            Precision::F16 => 2,
        };
        let hd = b.head_dim();
        let mlp_width = if b.use_gated_mlp { 2 * inter } else { inter };
        let (f_pe, f_ln, f_h) = (Family::PatchEmbed, Family::LayerNorm, Family::Heads);
        let ln_cost = Cost::pass(m * d, 8.0);
        let pixels = batch * np * b.num_channels * p * p;

        let mut ds = Vec::new();
        // tokens: [CLS, registers…, patches row-major]; patch embedding = patchify + GEMM
        let es = embed::Shape {
            batch,
            channels: b.num_channels,
            height: c.heads.image_h,
            width: c.heads.image_w,
            patch: p,
            prefix: r1,
            hidden: d,
        };
        ds.push(
            k.embed
                .record_patchify(g, &es, &image, &patches)
                .tagged(f_pe, Cost::pass(pixels, 0.0)),
        );
        let into_seq = Scatter {
            rows_per_group: np,
            group_stride: n,
            group_offset: r1,
        };
        ds.push(
            k.linear
                .try_record(
                    g,
                    Epilogue::Bias,
                    &patches,
                    &w.patch.0,
                    &w.patch.1,
                    &w.patch.1,
                    &x,
                    (batch * np, d, b.num_channels * p * p),
                    into_seq,
                )?
                .tagged(
                    f_pe,
                    Cost::gemm(batch * np, d, b.num_channels * p * p, wb, false),
                ),
        );
        ds.push(
            k.embed
                .record_prefix(g, &es, &w.prefix, &x)
                .tagged(f_pe, Cost::pass(batch * r1 * d, 0.0)),
        );

        let rs = rope::Shape {
            batch,
            tokens: n,
            prefix: r1,
            hp,
            wp,
            heads,
            head_dim: b.head_dim(),
        };
        // batch 1 gives too few attention workgroups for a big GPU: split the key range
        let mut splits = k.attention.splits_for(&rs);
        while splits > 1 && k.attention.scratch_bytes(&rs, splits) > g.max_binding() {
            splits -= 1;
        }
        let partials = match k.attention.scratch_bytes(&rs, splits) {
            0 => None,
            bytes => Some(g.storage("attention.partials", bytes)?),
        };
        let partial_len = (k.attention.scratch_bytes(&rs, splits) / 4) as usize;
        let all = Scatter::contiguous(m);
        for l in &w.layers {
            // x += γ₁ ⊙ o_proj(attn(LN₁ x))
            ds.push(
                k.layernorm
                    .record(g, &x, &l.norm1.0, &l.norm1.1, &xn, m, d, eps)
                    .tagged(f_ln, ln_cost),
            );
            ds.push(
                k.linear
                    .try_record(
                        g,
                        Epilogue::Bias,
                        &xn,
                        &l.qkv.0,
                        &l.qkv.1,
                        &l.qkv.1,
                        &qkv,
                        (m, 3 * d, d),
                        all,
                    )?
                    .tagged(Family::Qkv, Cost::gemm(m, 3 * d, d, wb, false)),
            );
            // RoPE on the patch tokens' q and k is applied inside the attention kernel
            let att_cost = Cost {
                flops: 4.0 * (batch * heads * n * n * hd) as f64,
                bytes: 4.0 * (m * 4 * d) as f64,
            };
            let part = partials.as_ref();
            let launches = k
                .attention
                .record_split(g, &rs, &qkv, &w.cos, &w.sin, &att, part, splits);
            for (i, a) in launches.into_iter().enumerate() {
                // the partial launch carries the work; the merge reads and writes the partials
                let cost = if i == 0 {
                    att_cost
                } else {
                    Cost::pass(partial_len, 4.0)
                };
                ds.push(a.tagged(Family::Attention, cost));
            }
            ds.push(
                k.linear
                    .try_record(
                        g,
                        Epilogue::Residual,
                        &att,
                        &l.o.0,
                        &l.o.1,
                        &l.ls1,
                        &x,
                        (m, d, d),
                        all,
                    )?
                    .tagged(Family::OutProj, Cost::gemm(m, d, d, wb, true)),
            );
            // x += γ₂ ⊙ down(act(up(LN₂ x)))   (or down(act(gate)·up) when gated)
            ds.push(
                k.layernorm
                    .record(g, &x, &l.norm2.0, &l.norm2.1, &xn, m, d, eps)
                    .tagged(f_ln, ln_cost),
            );
            let up_cost = Cost::gemm(m, mlp_width, d, wb, false);
            match (&k.glu, &gated) {
                (Some(glu), Some(gu)) => {
                    ds.push(
                        k.linear
                            .try_record(
                                g,
                                Epilogue::Bias,
                                &xn,
                                &l.up.0,
                                &l.up.1,
                                &l.up.1,
                                gu,
                                (m, 2 * inter, d),
                                all,
                            )?
                            .tagged(Family::Mlp, up_cost),
                    );
                    ds.push(
                        glu.record(g, gu, &hidden, m, inter)
                            .tagged(Family::Mlp, Cost::pass(m * inter, 6.0)),
                    );
                }
                _ => {
                    let epi = match b.activation()? {
                        glu::Act::Gelu => Epilogue::Gelu,
                        glu::Act::Silu => Epilogue::Silu,
                    };
                    ds.push(
                        k.linear
                            .try_record(
                                g,
                                epi,
                                &xn,
                                &l.up.0,
                                &l.up.1,
                                &l.up.1,
                                &hidden,
                                (m, inter, d),
                                all,
                            )?
                            .tagged(Family::Mlp, up_cost),
                    );
                }
            }
            ds.push(
                k.linear
                    .try_record(
                        g,
                        Epilogue::Residual,
                        &hidden,
                        &l.down.0,
                        &l.down.1,
                        &l.ls2,
                        &x,
                        (m, d, inter),
                        all,
                    )?
                    .tagged(Family::Mlp, Cost::gemm(m, d, inter, wb, true)),
            );
        }
        // final LayerNorm, patch tokens pooled to the grid, φ = GELU(proj), heads
        ds.push(
            k.layernorm
                .record(g, &x, &w.norm.0, &w.norm.1, &xn, m, d, eps)
                .tagged(f_ln, ln_cost),
        );
        let ps = pool::Shape {
            batch,
            tokens: n,
            prefix: r1,
            hp,
            wp,
            gh: c.heads.grid_h,
            gw: c.heads.grid_w,
            d,
        };
        ds.push(
            k.pool
                .record(g, &ps, &xn, &pooled)
                .tagged(f_h, Cost::pass(batch * np * d, 1.0)),
        );
        ds.push(
            k.linear
                .try_record(
                    g,
                    Epilogue::Gelu,
                    &pooled,
                    &w.proj.0,
                    &w.proj.1,
                    &w.proj.1,
                    &phi,
                    (cells, cp, d),
                    Scatter::contiguous(cells),
                )?
                .tagged(f_h, Cost::gemm(cells, cp, d, wb, false)),
        );
        ds.push(
            k.heads
                .record(g, &phi, &w.head_w, &w.head_b, &pi, &dd, cells, cp)
                .tagged(f_h, Cost::pass(cells * cp, 6.0)),
        );

        let mut keep = vec![patches, x, xn, qkv, att, hidden, pooled];
        keep.extend(gated);
        keep.extend(partials);
        Ok(Plan {
            image,
            pi,
            d: dd,
            phi,
            readback,
            dispatches: ds,
            _keep: keep,
            staging: None,
            busy: false,
        })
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
            .write_buffer(&plan.image, 0, bytemuck::cast_slice(images));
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
        let (g, per) = (self.gpu.clone(), self.input_len());
        let (w, h) = (self.config.heads.image_w, self.config.heads.image_h);
        let plan = self.plans.get_mut(&key).expect("plan was built");
        if plan.staging.as_ref().is_none_or(|s| s.bytes < need) {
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
                        .record(&g, &p, &buf, &plan.image)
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
        }
        if g.unified_memory {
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
            self.mapped_uploads += 1;
            return self.submit(key, want_features, true);
        }
        let st = plan.staging.as_ref().expect("staging was built");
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
            st.dispatches[i].write_params(&g, &frame::Params::new(f, offset, w, h, i * per));
            offset += len;
        }
        self.submit(key, want_features, true)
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
        enc.copy_buffer_to_buffer(&plan.pi, 0, &plan.readback, 0, Some(total as u64 * fb));
        enc.copy_buffer_to_buffer(
            &plan.d,
            0,
            &plan.readback,
            total as u64 * fb,
            Some(total as u64 * fb),
        );
        if want_features {
            enc.copy_buffer_to_buffer(
                &plan.phi,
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
