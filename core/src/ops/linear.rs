//! `y = epilogue(x · wᵀ + bias)`: the GEMM behind every projection (QKV, out-proj, MLP, patch
//! embedding, head projection).
//!
//! Kernels: `shaders/linear_tiled.wgsl`, specialised by [`source`] for each tile shape
//! ([`Tile`]: defines), precision ([`Precision`]: section f32 or f16), load path (section vec4
//! when K % 4 == 0 and N % 4 == 0, scalar otherwise) and epilogue (override `EPI`), compiled
//! on first use without runtime bounds checks (every access is
//! guarded in the kernel, buffer sizes are checked here); `shaders/linear.wgsl`, the previous
//! 64 × 64 kernel ([`Tile::Legacy64`], f32 only), kept for comparison.

use super::tensor::{Affine, DType, GpuTensor};
use super::{Access, Dispatch, KernelSource};
use crate::gpu::Gpu;
use anyhow::{bail, Result};

const LEGACY_SRC: &str = include_str!("../../shaders/linear.wgsl");
const TILED_SRC: &str = include_str!("../../shaders/linear_tiled.wgsl");

crate::uniform! {
    pub struct Params {
        pub m: u32,
        pub n: u32,
        pub k: u32,
        pub rows_per_group: u32,
        pub group_stride: u32,
        pub group_offset: u32,
        pub _pad: [u32; 2],
    }
}

/// What happens to `acc + bias` before it is stored.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug)]
pub enum Epilogue {
    /// `y = acc + bias`
    Bias,
    /// `y = gelu(acc + bias)` (exact erf)
    Gelu,
    /// `y += gamma ⊙ (acc + bias)`: LayerScale and the residual add, in place.
    Residual,
    /// `y = silu(acc + bias)`
    Silu,
}

impl Epilogue {
    /// Every epilogue.
    pub const ALL: [Epilogue; 4] = [
        Epilogue::Bias,
        Epilogue::Gelu,
        Epilogue::Residual,
        Epilogue::Silu,
    ];

    /// The kernels' `EPI` value.
    pub(crate) fn code(self) -> u32 {
        match self {
            Epilogue::Bias => 0,
            Epilogue::Gelu => 1,
            Epilogue::Residual => 2,
            Epilogue::Silu => 3,
        }
    }
}

/// The GEMM weights' precision. Activations, biases, LayerScale and accumulation stay f32.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug, Default)]
pub enum Precision {
    /// f32 weights, f32 tiles.
    #[default]
    F32,
    /// IEEE f16 weights (half the memory and bandwidth), f16 workgroup tiles (activations
    /// rounded to f16 when staged), products of the f16 values summed in f32. Needs
    /// `SHADER_F16`.
    F16,
}

impl Precision {
    /// F16 where the device has `SHADER_F16`, else F32.
    pub fn auto(gpu: &Gpu) -> Precision {
        if Precision::F16.supported(gpu) {
            Precision::F16
        } else {
            Precision::F32
        }
    }

    /// Whether `gpu`'s device can run this precision.
    pub fn supported(self, gpu: &Gpu) -> bool {
        match self {
            Precision::F32 => true,
            Precision::F16 => gpu.device.features().contains(wgpu::Features::SHADER_F16),
        }
    }

    /// An error unless `gpu` can run this precision.
    pub fn check(self, gpu: &Gpu) -> Result<()> {
        if !self.supported(gpu) {
            bail!(
                "precision f16 needs the SHADER_F16 feature, which adapter {} does not offer \
                 (use f32, or auto to fall back to f32)",
                gpu.describe()
            );
        }
        Ok(())
    }

    /// Parses "f32", "f16" or "auto" (auto resolved against `gpu`).
    pub fn parse(s: &str, gpu: &Gpu) -> Result<Precision> {
        match PrecisionChoice::parse(s)? {
            PrecisionChoice::Auto => Ok(Precision::auto(gpu)),
            PrecisionChoice::Fixed(p) => Ok(p),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F16 => "f16",
        }
    }
}

/// The element type of the weights a GEMM at this precision reads.
impl From<Precision> for DType {
    fn from(p: Precision) -> DType {
        match p {
            Precision::F32 => DType::F32,
            Precision::F16 => DType::F16,
        }
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A precision as asked for ("f32", "f16", "auto"), before an adapter resolves `auto`.
#[derive(Clone, Copy, PartialEq, Eq, Debug, Default)]
pub enum PrecisionChoice {
    #[default]
    Auto,
    Fixed(Precision),
}

impl PrecisionChoice {
    pub fn parse(s: &str) -> Result<PrecisionChoice> {
        match s.trim().to_ascii_lowercase().as_str() {
            "auto" => Ok(PrecisionChoice::Auto),
            "f32" | "fp32" => Ok(PrecisionChoice::Fixed(Precision::F32)),
            "f16" | "fp16" => Ok(PrecisionChoice::Fixed(Precision::F16)),
            _ => bail!("unknown precision {s:?}: expected f32, f16 or auto"),
        }
    }

    pub fn resolve(self, gpu: &Gpu) -> Precision {
        match self {
            PrecisionChoice::Auto => Precision::auto(gpu),
            PrecisionChoice::Fixed(p) => p,
        }
    }
}

impl std::str::FromStr for PrecisionChoice {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        PrecisionChoice::parse(s)
    }
}

/// The GEMM's tile shape (outputs per workgroup × per thread). All use 256 threads.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug, Default)]
pub enum Tile {
    /// The previous kernel, `shaders/linear.wgsl`: 64 × 64, 4 × 4 per thread, BK 16, scalar
    /// loads, runtime bounds checks on; f32 only. For benchmarks.
    Legacy64,
    /// 64 × 64, 4 × 4 per thread, BK 16 (workgroup memory 8 KiB f32 / 4 KiB f16).
    T64x64,
    /// 128 × 64, 8 × 4 per thread, BK 16 (12 KiB f32 / 6 KiB f16).
    T128x64,
    /// 128 × 128, 8 × 8 per thread, BK 8 (8 KiB f32 / 4 KiB f16).
    T128x128,
    /// Per launch: the largest of 128 × 128, 128 × 64 whose grid has at least 264
    /// workgroups (two per SM of a 132-SM GPU), else 64 × 64 (a big tile on a small GEMM idles most of a
    /// large GPU).
    #[default]
    Auto,
}

/// [`Tile::Auto`] picks a bigger tile only while its grid has at least this many workgroups
/// (two per SM of a 132-SM GPU). A starting point for GPU benchmarks, not a measured optimum.
pub const AUTO_MIN_GROUPS: usize = 264;

struct Shape {
    bm: usize,
    bn: usize,
    bk: usize,
    tm: usize,
    tn: usize,
}

impl Tile {
    /// The fixed tiles the template expands (every [`Tile`] but `Legacy64` and `Auto`).
    pub fn tiled() -> [Tile; 3] {
        [Tile::T64x64, Tile::T128x64, Tile::T128x128]
    }

    fn shape(self) -> Shape {
        let (bm, bn, bk, tm, tn) = match self {
            Tile::Legacy64 | Tile::T64x64 => (64, 64, 16, 4, 4),
            Tile::T128x64 => (128, 64, 16, 8, 4),
            Tile::T128x128 | Tile::Auto => (128, 128, 8, 8, 8),
        };
        Shape { bm, bn, bk, tm, tn }
    }

    /// (BM, BN): outputs per workgroup.
    pub fn block(self, m: usize, n: usize) -> (usize, usize) {
        let s = self.resolve(m, n).shape();
        (s.bm, s.bn)
    }

    /// The concrete tile for an `m × n` output (`Auto` decided, others unchanged).
    pub fn resolve(self, m: usize, n: usize) -> Tile {
        if self != Tile::Auto {
            return self;
        }
        for t in [Tile::T128x128, Tile::T128x64] {
            let s = t.shape();
            if m.div_ceil(s.bm) * n.div_ceil(s.bn) >= AUTO_MIN_GROUPS {
                return t;
            }
        }
        Tile::T64x64
    }

    /// Bytes of workgroup memory per workgroup.
    pub fn workgroup_bytes(self, precision: Precision) -> usize {
        let s = self.shape();
        let elem = match (self, precision) {
            (Tile::Legacy64, _) | (_, Precision::F32) => 4,
            (_, Precision::F16) => 2,
        };
        (s.bm + s.bn) * s.bk * elem
    }
}

/// Whether a launch takes the vec4 path (x, w, bias, gamma, y as vec4 arrays): n and k
/// multiples of 4 and not 0 (an empty x or bias is a 4-byte buffer, too small to bind as vec4).
pub fn vec4_path(n: usize, k: usize) -> bool {
    n > 0 && k > 0 && n.is_multiple_of(4) && k.is_multiple_of(4)
}

const ACCESS: [Access; 5] = [
    Access::Read,
    Access::Read,
    Access::Read,
    Access::Read,
    Access::ReadWrite,
];

/// The kernel for one tile, precision, epilogue and load path: `shaders/linear_tiled.wgsl`
/// specialised (or `shaders/linear.wgsl` for [`Tile::Legacy64`], f32 and scalar only).
pub fn source(tile: Tile, precision: Precision, epi: Epilogue, vec4: bool) -> KernelSource {
    if tile == Tile::Legacy64 {
        return KernelSource::new::<Params>("linear_legacy", LEGACY_SRC, "main", &ACCESS)
            .constant("EPI", epi.code() as f64);
    }
    assert!(tile != Tile::Auto, "a concrete tile");
    let Shape { bm, bn, bk, tm, tn } = tile.shape();
    assert_eq!((bn / tn) * (bm / tm), 256, "256 threads per workgroup");
    assert!(tm % 4 == 0 && tn % 4 == 0 && bk % 4 == 0);
    KernelSource::new::<Params>("linear_tiled", TILED_SRC, "main", &ACCESS)
        .trusted()
        .define("BM", bm)
        .define("BN", bn)
        .define("BK", bk)
        .define("TM", tm)
        .define("TN", tn)
        .either("f16", "f32", precision == Precision::F16)
        .either("vec4", "scalar", vec4)
        .constant("EPI", epi.code() as f64)
}

/// Where output row `r` lands: `(r / rows_per_group) * group_stride + group_offset + r % rows_per_group`.
#[derive(Clone, Copy, Debug)]
pub struct Scatter {
    pub rows_per_group: usize,
    pub group_stride: usize,
    pub group_offset: usize,
}

impl Scatter {
    pub fn contiguous(m: usize) -> Scatter {
        Scatter {
            rows_per_group: m.max(1),
            group_stride: 0,
            group_offset: 0,
        }
    }
    pub fn row(&self, r: usize) -> usize {
        (r / self.rows_per_group) * self.group_stride + self.group_offset + r % self.rows_per_group
    }

    /// The highest output row that rows `0..m` land on (`m > 0`).
    pub fn max_row(&self, m: usize) -> usize {
        let last = self.row(m - 1);
        let group = (m - 1) / self.rows_per_group;
        if group == 0 {
            last
        } else {
            last.max(self.row(group * self.rows_per_group - 1))
        }
    }
}

/// The GEMM kernels of one precision and tile choice, compiled on first use (one pipeline per
/// concrete tile × epilogue × load path, kept in the device's kernel cache).
pub struct Linear {
    precision: Precision,
    tile: Tile,
}

impl Linear {
    /// f32, [`Tile::Auto`].
    pub fn new(gpu: &Gpu) -> Result<Linear> {
        Linear::with_config(gpu, Precision::F32, Tile::Auto)
    }

    /// Errors when `precision` needs a feature the device lacks, or for `Legacy64` in f16.
    pub fn with_config(gpu: &Gpu, precision: Precision, tile: Tile) -> Result<Linear> {
        precision.check(gpu)?;
        if tile == Tile::Legacy64 && precision != Precision::F32 {
            bail!("the legacy 64×64 GEMM kernel is f32 only");
        }
        Ok(Linear { precision, tile })
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    pub fn tile(&self) -> Tile {
        self.tile
    }

    /// Compiles now every pipeline a launch with this epilogue and `n`, `k` may need (each tile
    /// `Auto` can pick), so that start-up, not the first batch, pays for it and the pipeline
    /// cache holds it.
    pub fn prepare(&self, gpu: &Gpu, epi: Epilogue, n: usize, k: usize) -> Result<()> {
        let tiles: Vec<Tile> = match self.tile {
            Tile::Auto => Tile::tiled().to_vec(),
            t => vec![t],
        };
        for tile in tiles {
            let vec4 = tile != Tile::Legacy64 && vec4_path(n, k);
            source(tile, self.precision, epi, vec4).compile(gpu)?;
        }
        Ok(())
    }

    /// Records `y[scatter(r), :] = epi(x[r, :] · wᵀ + bias)` for `r < m`; `w` is [n, k] (f32,
    /// or f16 as written by [`Gpu::upload_f16`] when this is an f16 `Linear`). `gamma` is read
    /// only by [`Epilogue::Residual`] (otherwise any buffer of at least 16 bytes). Panics where
    /// [`Linear::try_record`] errors.
    pub fn record(&self, gpu: &Gpu, launch: &Launch) -> Dispatch {
        self.try_record(gpu, launch)
            .unwrap_or_else(|e| panic!("{e:#}"))
    }

    /// As [`Linear::record`]; errors when a buffer is too small for the shape or the kernel
    /// does not compile.
    pub fn try_record(&self, gpu: &Gpu, launch: &Launch) -> Result<Dispatch> {
        let (m, n, k) = launch.mnk;
        let wb = match self.precision {
            Precision::F32 => 4,
            Precision::F16 => 2,
        };
        let tile = self.tile.resolve(m, n);
        let vec4 = tile != Tile::Legacy64 && vec4_path(n, k);
        // bound as vec4 arrays: even an unread gamma must hold one vec4
        let params = launch_params(launch, n * k * wb, vec4)?;
        let kernel = source(tile, self.precision, launch.epi, vec4).compile(gpu)?;
        let s = tile.shape();
        let grid = [n.div_ceil(s.bn) as u32, m.div_ceil(s.bm) as u32, 1];
        Ok(kernel.dispatch(gpu, &params, &launch.buffers(), grid))
    }

    /// [`Linear::try_record`] of a GEMM on tensors: their shapes checked first, and the
    /// weight's element type against this `Linear`'s precision.
    pub fn record_gemm(&self, gpu: &Gpu, gemm: &GemmArgs) -> Result<Dispatch> {
        gemm.expect_weights(self.precision.into())?;
        self.try_record(gpu, &gemm.launch()?)
    }
}

/// One GEMM launch on raw buffers: `y[scatter(r), :] = epi(x[r, :] · wᵀ + bias)` for `r < m`,
/// `(m, n, k)` = `mnk`, `w` [n, k]; `gamma` is read by [`Epilogue::Residual`] only. The kernels
/// check each buffer's bytes against `mnk`; [`GemmArgs`] checks tensors' shapes.
#[derive(Clone, Copy)]
pub struct Launch<'a> {
    pub epi: Epilogue,
    pub x: &'a wgpu::Buffer,
    pub w: &'a wgpu::Buffer,
    pub bias: &'a wgpu::Buffer,
    pub gamma: &'a wgpu::Buffer,
    pub y: &'a wgpu::Buffer,
    pub mnk: (usize, usize, usize),
    pub scatter: Scatter,
}

impl Launch<'_> {
    /// x, w, bias, gamma, y: the kernel's binding order.
    pub(crate) fn buffers(&self) -> [&wgpu::Buffer; 5] {
        [self.x, self.w, self.bias, self.gamma, self.y]
    }
}

/// One GEMM on tensors: `y[scatter(r), :] = epi(x[r, :] · affine.weightᵀ + affine.bias)`, with
/// x [m, k], weight [n, k], bias \[n\], y [rows, n] (every scattered row inside), and `gamma` \[n\]
/// for [`Epilogue::Residual`] (the layer scale), `None` otherwise.
#[derive(Clone, Copy)]
pub struct GemmArgs<'a> {
    pub epi: Epilogue,
    pub x: &'a GpuTensor,
    pub affine: &'a Affine,
    pub gamma: Option<&'a GpuTensor>,
    pub y: &'a GpuTensor,
    pub scatter: Scatter,
}

impl<'a> GemmArgs<'a> {
    /// The launch on the tensors' buffers, once their shapes agree: (m, k) from x, n from the
    /// weight. An error names the tensor and both shapes.
    pub fn launch(&self) -> Result<Launch<'a>> {
        let (x, w, b, y) = (self.x, &self.affine.weight, &self.affine.bias, self.y);
        let (m, k, n) = (x.rows(), x.cols(), w.rows());
        let what = format!("GEMM {m}×{n}×{k}");
        if w.shape.len() != 2 || w.cols() != k {
            bail!(
                "{what}: weight {:?}, x {:?}: expected [n, {k}]",
                w.shape,
                x.shape
            );
        }
        b.expect_shape(&format!("{what}: bias"), &[n])?;
        if y.cols() != n {
            bail!("{what}: y {:?} has not {n} columns", y.shape);
        }
        if m > 0 && (self.scatter.rows_per_group == 0 || self.scatter.max_row(m) >= y.rows()) {
            bail!(
                "{what}: y {:?} has {} rows, the scatter writes row {}",
                y.shape,
                y.rows(),
                self.scatter.max_row(m)
            );
        }
        let gamma = match (self.epi, self.gamma) {
            (Epilogue::Residual, Some(g)) => {
                g.expect_shape(&format!("{what}: gamma"), &[n])?;
                &g.buffer
            }
            (Epilogue::Residual, None) => bail!("{what}: the residual epilogue needs gamma"),
            (_, Some(_)) => bail!("{what}: gamma given to a {:?} epilogue", self.epi),
            // bound but never read: the bias buffer takes its binding
            (_, None) => &b.buffer,
        };
        for (t, name) in [(x, "x"), (b, "bias"), (y, "y")] {
            if t.dtype != DType::F32 {
                bail!("{what}: {name} is {:?}, the GEMM reads f32", t.dtype);
            }
        }
        Ok(Launch {
            epi: self.epi,
            x: &x.buffer,
            w: &w.buffer,
            bias: &b.buffer,
            gamma,
            y: &y.buffer,
            mnk: (m, n, k),
            scatter: self.scatter,
        })
    }

    /// An error unless the weight is stored as `dtype` (what the kernel reads).
    pub fn expect_weights(&self, dtype: DType) -> Result<()> {
        let w = &self.affine.weight;
        if w.dtype != dtype {
            bail!(
                "GEMM weight {:?} is {:?}, the kernel reads {dtype:?}",
                w.shape,
                w.dtype
            );
        }
        Ok(())
    }
}

/// What every GEMM kernel (portable and cooperative-matrix) checks before a launch: the
/// scatter, 32-bit sizes, and each buffer (x, w, bias, gamma, y, in binding order) against the
/// shape (`w_bytes` for w; gamma only for the residual, and 16 bytes when `vec4` binds it as a
/// vec4 array); returns the launch's uniform.
pub(crate) fn launch_params(launch: &Launch, w_bytes: usize, vec4: bool) -> Result<Params> {
    let (epi, (m, n, k), scatter) = (launch.epi, launch.mnk, launch.scatter);
    if scatter.rows_per_group == 0 {
        bail!("GEMM {m}×{n}×{k}: a scatter with 0 rows per group");
    }
    let fits = |v: usize| u32::try_from(v).is_ok();
    if ![
        m,
        n,
        k,
        scatter.rows_per_group,
        scatter.group_stride,
        scatter.group_offset,
    ]
    .into_iter()
    .all(fits)
    {
        bail!("GEMM {m}×{n}×{k}: sizes or scatter beyond 32 bits");
    }
    let [x, w, bias, gamma, y] = launch.buffers();
    let rows = if m == 0 { 0 } else { scatter.max_row(m) + 1 };
    let mut need = vec![
        ("x", x, m * k * 4),
        ("w", w, w_bytes),
        ("bias", bias, n * 4),
        ("y", y, rows * n * 4),
    ];
    if epi == Epilogue::Residual {
        need.push(("gamma", gamma, n * 4));
    }
    if vec4 {
        need.push(("gamma", gamma, 16));
    }
    for (what, buf, bytes) in need {
        if buf.size() < bytes as u64 {
            bail!(
                "GEMM {m}×{n}×{k}: buffer {what} holds {} bytes, the shape needs {bytes}",
                buf.size()
            );
        }
    }
    Ok(Params {
        m: m as u32,
        n: n as u32,
        k: k as u32,
        rows_per_group: scatter.rows_per_group as u32,
        group_stride: scatter.group_stride as u32,
        group_offset: scatter.group_offset as u32,
        _pad: [0; 2],
    })
}

/// `v` rounded to f16 and back (round to nearest even), clamped to ±65504 as the f16 kernels
/// stage activations: with it, [`cpu`] is the f16 GEMM's reference.
pub fn round_f16(v: &[f32]) -> Vec<f32> {
    v.iter()
        .map(|&x| half::f16::from_f32(x.clamp(-65504.0, 65504.0)).to_f32())
        .collect()
}

/// A GEMM on host slices, as [`Launch`] on buffers: the input of [`cpu`].
#[derive(Clone, Copy)]
pub struct HostLaunch<'a> {
    pub epi: Epilogue,
    pub x: &'a [f32],
    pub w: &'a [f32],
    pub bias: &'a [f32],
    pub gamma: &'a [f32],
    pub mnk: (usize, usize, usize),
    pub scatter: Scatter,
}

/// CPU reference (f64 accumulation). `y` must hold the scattered rows; for `Residual` it holds the
/// residual stream and is updated in place.
pub fn cpu(l: &HostLaunch, y: &mut [f32]) {
    let HostLaunch {
        epi,
        x,
        w,
        bias,
        gamma,
        mnk: (m, n, k),
        scatter,
    } = *l;
    for r in 0..m {
        let out = scatter.row(r) * n;
        for c in 0..n {
            let mut acc = 0f64;
            for i in 0..k {
                acc += x[r * k + i] as f64 * w[c * k + i] as f64;
            }
            let t = (acc + bias[c] as f64) as f32;
            let o = &mut y[out + c];
            *o = match epi {
                Epilogue::Bias => t,
                Epilogue::Gelu => super::gelu_ref(t),
                Epilogue::Residual => *o + gamma[c] * t,
                Epilogue::Silu => super::silu_ref(t),
            };
        }
    }
}
