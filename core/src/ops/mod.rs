//! Layer 2: ops. One op per file: its WGSL kernel (from `shaders/`), its uniform struct, how it is
//! dispatched, and a plain CPU reference that the tests hold the GPU to.
//!
//! Every kernel is made one way, by a [`KernelSource`] (a `shaders/` file, its uniform, override
//! constants, defines and sections; see [`source`]); [`catalog`] lists every kernel the crate
//! builds, for `travpro kernels --dump` and the tests.
//!
//! A [`Kernel`] is a compiled pipeline with an explicit bind-group layout: binding 0 is the op's
//! uniform `Params`, bindings 1.. are storage buffers in the order the kernel declares them.
//! A [`Dispatch`] is one recorded launch (pipeline, bind group, grid); the model builds all of its
//! dispatches once and replays them for every batch.

pub mod attention;
pub mod coop;
pub mod coop_attention;
pub mod embed;
pub mod frame;
pub mod glu;
pub mod heads;
pub mod kmeans;
pub mod layernorm;
pub mod linear;
pub mod pool;
pub mod rope;
pub mod source;
pub mod teacher;
pub mod tensor;

pub use source::{KernelSource, Uniform};
pub use tensor::{Affine, DType, GpuTensor};

use crate::gpu::Gpu;
use anyhow::Result;

pub(crate) const COMMON_WGSL: &str = include_str!("../../shaders/common.wgsl");

/// How a storage binding is accessed.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub enum Access {
    Read,
    ReadWrite,
}

/// A compiled compute pipeline and its bind-group layout.
#[derive(Clone)]
pub struct Kernel {
    pub name: String,
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    storage: Vec<Access>,
    /// bytes of the uniform the kernel was declared with
    uniform_size: usize,
}

impl Kernel {
    /// Compiles `source` (with the shared math prepended) at `entry`, specialised by `constants`:
    /// what [`KernelSource::compile`] calls on a cache miss.
    pub(crate) fn build(
        gpu: &Gpu,
        name: &str,
        source: &str,
        entry: &str,
        constants: &[(&str, f64)],
        storage: &[Access],
        trusted: bool,
    ) -> Result<Kernel> {
        let device = &gpu.device;
        let full = with_common(source);
        // internal errors too: naga writes the backend's shader (SPIR-V) when the pipeline is
        // created, and a failure there is an internal error, not a validation one
        let internal = device.push_error_scope(wgpu::ErrorFilter::Internal);
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = shader_module(device, name, full, trusted);
        let mut entries = vec![wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        }];
        for (i, a) in storage.iter().enumerate() {
            entries.push(wgpu::BindGroupLayoutEntry {
                binding: i as u32 + 1,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage {
                        read_only: *a == Access::Read,
                    },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            });
        }
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(name),
            entries: &entries,
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(name),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(name),
            layout: Some(&pl),
            module: &module,
            entry_point: Some(entry),
            compilation_options: wgpu::PipelineCompilationOptions {
                constants,
                zero_initialize_workgroup_memory: false,
            },
            cache: gpu.pipeline_cache(),
        });
        let invalid = crate::gpu::settled(scope.pop());
        let failed = crate::gpu::settled(internal.pop());
        if let Some(err) = invalid.or(failed) {
            anyhow::bail!("compiling kernel {name}: {err}");
        }
        Ok(Kernel {
            name: name.to_string(),
            pipeline,
            layout,
            storage: storage.to_vec(),
            uniform_size: 0,
        })
    }

    /// Records one launch: a uniform buffer holding `params`, a bind group over `buffers`
    /// (in binding order 1..), and the workgroup grid.
    pub fn dispatch<P: bytemuck::Pod>(
        &self,
        gpu: &Gpu,
        params: &P,
        buffers: &[&wgpu::Buffer],
        grid: [u32; 3],
    ) -> Dispatch {
        assert_eq!(
            buffers.len(),
            self.storage.len(),
            "kernel {} binding count",
            self.name
        );
        assert_eq!(
            std::mem::size_of::<P>(),
            self.uniform_size,
            "kernel {} uniform size",
            self.name
        );
        let uniform = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(&self.name),
            size: std::mem::size_of::<P>().max(16) as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        gpu.queue
            .write_buffer(&uniform, 0, bytemuck::bytes_of(params));
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: uniform.as_entire_binding(),
        }];
        for (i, b) in buffers.iter().enumerate() {
            entries.push(wgpu::BindGroupEntry {
                binding: i as u32 + 1,
                resource: b.as_entire_binding(),
            });
        }
        let bind_group = gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(&self.name),
            layout: &self.layout,
            entries: &entries,
        });
        Dispatch {
            pipeline: self.pipeline.clone(),
            bind_group,
            grid,
            uniform,
            family: Family::Other,
            cost: Cost::default(),
        }
    }
}

/// The kernel families `travpro bench` reports GPU time for.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug, PartialOrd, Ord)]
pub enum Family {
    /// raw frames unpacked, resized and normalised
    Preprocess,
    /// patchify, the patch GEMM and the CLS/register prefix
    PatchEmbed,
    LayerNorm,
    /// the fused q, k, v projection
    Qkv,
    /// a separate rotary-embedding pass (absent when attention applies it)
    Rope,
    Attention,
    /// o_proj with LayerScale and the residual add
    OutProj,
    /// up (and gate), activation, down with LayerScale and the residual add
    Mlp,
    /// pooling to the output grid, φ = GELU(proj), π and d
    Heads,
    Other,
}

impl Family {
    /// Every family, in report order.
    pub const ALL: [Family; 10] = [
        Family::Preprocess,
        Family::PatchEmbed,
        Family::LayerNorm,
        Family::Qkv,
        Family::Rope,
        Family::Attention,
        Family::OutProj,
        Family::Mlp,
        Family::Heads,
        Family::Other,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Family::Preprocess => "preprocess",
            Family::PatchEmbed => "patch embed",
            Family::LayerNorm => "layernorm",
            Family::Qkv => "qkv gemm",
            Family::Rope => "rope",
            Family::Attention => "attention",
            Family::OutProj => "out-proj",
            Family::Mlp => "mlp",
            Family::Heads => "heads",
            Family::Other => "other",
        }
    }
}

/// The arithmetic and the global-memory traffic of one launch (counted, not measured): what the
/// bench divides GPU time by.
#[derive(Clone, Copy, Default, Debug, PartialEq)]
pub struct Cost {
    pub flops: f64,
    /// bytes read plus bytes written, each tensor once (the ideal of a perfectly cached kernel)
    pub bytes: f64,
}

impl Cost {
    /// A GEMM `[m, k] · [n, k]ᵀ`: 2mnk FLOPs; x, w (at `w_bytes` per element) and y once each
    /// (y twice when the epilogue reads it: the residual).
    pub fn gemm(m: usize, n: usize, k: usize, w_bytes: usize, reads_y: bool) -> Cost {
        let (m, n, k) = (m as f64, n as f64, k as f64);
        Cost {
            flops: 2.0 * m * n * k,
            bytes: 4.0 * m * k
                + w_bytes as f64 * n * k
                + 4.0 * m * n * if reads_y { 2.0 } else { 1.0 },
        }
    }

    /// An elementwise-style pass over `elems` f32 values read and written, `flops_per` each.
    pub fn pass(elems: usize, flops_per: f64) -> Cost {
        Cost {
            flops: elems as f64 * flops_per,
            bytes: 8.0 * elems as f64,
        }
    }
}

/// `source` with the shared math prepended, behind its `enable …;` / `requires …;` directive
/// lines (which WGSL wants before any declaration).
fn with_common(source: &str) -> String {
    let directive = |l: &&str| {
        let t = l.trim();
        (t.starts_with("enable ") || t.starts_with("requires ")) && t.ends_with(';')
    };
    let head: Vec<&str> = source.lines().filter(directive).collect();
    let body: Vec<&str> = source.lines().filter(|l| !directive(l)).collect();
    format!("{}\n{COMMON_WGSL}\n{}", head.join("\n"), body.join("\n"))
}

/// A WGSL module: checked (naga's runtime bounds checks) or trusted (none).
fn shader_module(
    device: &wgpu::Device,
    name: &str,
    wgsl: String,
    trusted: bool,
) -> wgpu::ShaderModule {
    let desc = wgpu::ShaderModuleDescriptor {
        label: Some(name),
        source: wgpu::ShaderSource::Wgsl(wgsl.into()),
    };
    if trusted {
        // SAFETY: only kernels that bound every index by the launch's shape (and whose callers
        // check each buffer against that shape) are built trusted; see `Kernel::new_trusted`.
        unsafe { device.create_shader_module_trusted(desc, wgpu::ShaderRuntimeChecks::unchecked()) }
    } else {
        device.create_shader_module(desc)
    }
}

/// One recorded kernel launch.
pub struct Dispatch {
    pipeline: wgpu::ComputePipeline,
    bind_group: wgpu::BindGroup,
    grid: [u32; 3],
    uniform: wgpu::Buffer,
    pub family: Family,
    pub cost: Cost,
}

impl Dispatch {
    /// Labels the launch with its family and counted cost (for the profiler).
    pub fn tagged(mut self, family: Family, cost: Cost) -> Dispatch {
        self.family = family;
        self.cost = cost;
        self
    }

    /// Rewrites the launch's uniform (same layout as recorded): one small queue write, no
    /// allocation; takes effect at the next submit.
    pub fn write_params<P: bytemuck::Pod>(&self, gpu: &Gpu, params: &P) {
        gpu.queue
            .write_buffer(&self.uniform, 0, bytemuck::bytes_of(params));
    }

    pub fn encode(&self, pass: &mut wgpu::ComputePass<'_>) {
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &self.bind_group, &[]);
        pass.dispatch_workgroups(self.grid[0], self.grid[1], self.grid[2]);
    }
}

/// Runs `dispatches` in one compute pass and one submit (tests and one-off use).
pub fn run(gpu: &Gpu, dispatches: &[Dispatch]) {
    let mut enc = gpu.device.create_command_encoder(&Default::default());
    {
        let mut pass = enc.begin_compute_pass(&Default::default());
        for d in dispatches {
            d.encode(&mut pass);
        }
    }
    gpu.queue.submit([enc.finish()]);
}

/// Runs `dispatches` once, each in its own compute pass between two timestamp writes, and
/// returns every launch's GPU time in seconds (same order). Needs `TIMESTAMP_QUERY`; blocks.
/// Separate passes add a little per-launch overhead, so the sum is a bit above the one-pass time.
pub fn profile(gpu: &Gpu, dispatches: &[&Dispatch]) -> Result<Vec<f64>> {
    if !gpu
        .device
        .features()
        .contains(wgpu::Features::TIMESTAMP_QUERY)
    {
        anyhow::bail!(
            "adapter {:?} has no timestamp queries; no per-kernel times",
            gpu.info.name
        );
    }
    let mut times = Vec::with_capacity(dispatches.len());
    // a query set holds at most 4096 timestamps: 2048 launches per submit
    for chunk in dispatches.chunks(2048) {
        let count = 2 * chunk.len() as u32;
        let set = gpu.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("profile"),
            ty: wgpu::QueryType::Timestamp,
            count,
        });
        let bytes = count as u64 * 8;
        let resolve = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("profile.resolve"),
            size: bytes,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let rb = gpu.readback("profile.readback", bytes);
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        for (i, d) in chunk.iter().enumerate() {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some(d.family.name()),
                timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                    query_set: &set,
                    beginning_of_pass_write_index: Some(2 * i as u32),
                    end_of_pass_write_index: Some(2 * i as u32 + 1),
                }),
            });
            d.encode(&mut pass);
        }
        enc.resolve_query_set(&set, 0..count, &resolve, 0);
        enc.copy_buffer_to_buffer(&resolve, 0, &rb, 0, Some(bytes));
        gpu.queue.submit([enc.finish()]);
        let raw = gpu.read_mapped(&rb, 2 * count as usize)?;
        // u64 ticks read back as pairs of f32 words (little-endian)
        let ticks: Vec<u64> = raw
            .chunks_exact(2)
            .map(|w| w[0].to_bits() as u64 | (w[1].to_bits() as u64) << 32)
            .collect();
        let period = gpu.queue.get_timestamp_period() as f64 * 1e-9;
        for i in 0..chunk.len() {
            let (a, b) = (ticks[2 * i], ticks[2 * i + 1]);
            times.push(b.saturating_sub(a) as f64 * period);
        }
    }
    Ok(times)
}

/// Every kernel the crate builds, each op × variant: the GEMM in every tile, precision, epilogue
/// and load path (and the legacy kernel), the cooperative-matrix GEMM and attention (real and
/// emulated, at workgroups of 4 × 32 invocations), the attention at the head dims of the test
/// fixtures and ViT-B (24, 48, 64; key tile 32), embedding, preprocessing, GLU, heads,
/// LayerNorm, pooling, RoPE, the teacher readout and k-means. Device-dependent choices (key
/// tile, subgroup size) take their common values here.
pub fn catalog() -> Vec<KernelSource> {
    use linear::{Epilogue, Precision, Tile};
    let mut all = Vec::new();
    for precision in [Precision::F32, Precision::F16] {
        for tile in Tile::tiled() {
            for epi in Epilogue::ALL {
                for vec4 in [true, false] {
                    all.push(linear::source(tile, precision, epi, vec4));
                }
            }
        }
    }
    for epi in Epilogue::ALL {
        all.push(linear::source(Tile::Legacy64, Precision::F32, epi, false));
        for (workgroup, emulated) in [(128, false), (64, true)] {
            all.push(coop::source(epi, workgroup, emulated));
        }
    }
    for head_dim in [24, 48, 64] {
        for entry in ["main", "merge"] {
            all.push(attention::source(head_dim, 32, head_dim % 8 == 0, entry));
        }
    }
    all.push(coop_attention::source(64, 128, false));
    all.push(coop_attention::source(64, 64, true));
    all.push(embed::source("patchify"));
    all.push(embed::source("prefix"));
    all.push(frame::source());
    all.push(glu::source(glu::Act::Gelu));
    all.push(glu::source(glu::Act::Silu));
    all.push(heads::source());
    all.push(kmeans::source(false));
    all.push(kmeans::source(true));
    all.push(layernorm::source());
    all.push(pool::source());
    all.push(rope::source());
    all.push(teacher::source(false));
    all.push(teacher::source(true));
    all
}

/// Writes every kernel of [`catalog`] into `dir` as `<key>.wgsl`: the module as the device
/// receives it, behind a header naming its entry point, override constants and bounds checks.
/// Returns how many.
#[cfg(not(target_arch = "wasm32"))]
pub fn dump_kernels(dir: &std::path::Path) -> Result<usize> {
    std::fs::create_dir_all(dir).map_err(|e| anyhow::anyhow!("creating {}: {e}", dir.display()))?;
    let kernels = catalog();
    for k in &kernels {
        let constants: Vec<String> = k
            .constants()
            .iter()
            .map(|(name, v)| format!("{name} = {v}"))
            .collect();
        let header = format!(
            "// kernel {}\n// entry point: {}; override constants: {}; runtime bounds checks: {}\n",
            k.key(),
            k.entry_point(),
            if constants.is_empty() {
                "none".to_string()
            } else {
                constants.join(", ")
            },
            if k.is_trusted() { "off" } else { "on" }
        );
        let path = dir.join(format!("{}.wgsl", k.key()));
        std::fs::write(&path, header + &k.full_wgsl()?)
            .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))?;
    }
    Ok(kernels.len())
}

/// A grid of `ceil(threads / wg)` workgroups, folded into y past the 65535-per-dimension limit;
/// kernels recover the linear index with `linear_id`.
pub fn grid_1d(threads: usize, wg: usize) -> [u32; 3] {
    let groups = threads.div_ceil(wg).max(1);
    let x = groups.min(65535);
    [x as u32, groups.div_ceil(x) as u32, 1]
}

/// One workgroup per row, folded into y past 65535 rows.
pub fn grid_rows(rows: usize) -> [u32; 3] {
    grid_1d(rows, 1)
}

/// Exact erf GELU in f64 (the CPU references' truth).
pub fn gelu_ref(x: f32) -> f32 {
    let x = x as f64;
    (0.5 * x * (1.0 + libm::erf(x / std::f64::consts::SQRT_2))) as f32
}

/// SiLU in f64.
pub fn silu_ref(x: f32) -> f32 {
    let x = x as f64;
    (x / (1.0 + (-x).exp())) as f32
}
