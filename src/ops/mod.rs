//! Layer 2: ops. One op per file: its WGSL kernel (from `shaders/`), its uniform struct, how it is
//! dispatched, and a plain CPU reference that the tests hold the GPU to.
//!
//! A [`Kernel`] is a compiled pipeline with an explicit bind-group layout: binding 0 is the op's
//! uniform `Params`, bindings 1.. are storage buffers in the order the kernel declares them.
//! A [`Dispatch`] is one recorded launch (pipeline, bind group, grid); the model builds all of its
//! dispatches once and replays them for every batch.

pub mod attention;
pub mod embed;
pub mod frame;
pub mod glu;
pub mod heads;
pub mod layernorm;
pub mod linear;
pub mod pool;
pub mod rope;
pub mod teacher;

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
}

impl Kernel {
    /// Compiles `source` (with the shared math prepended) at `entry`, specialised by `constants`.
    pub fn new(
        gpu: &Gpu,
        name: &str,
        source: &str,
        entry: &str,
        constants: &[(&str, f64)],
        storage: &[Access],
    ) -> Result<Kernel> {
        Kernel::build(gpu, name, source, entry, constants, storage, false)
    }

    /// As [`Kernel::new`], compiled without runtime bounds checks: only for kernels that guard
    /// every buffer access themselves (and whose callers check the buffer sizes).
    pub fn new_trusted(
        gpu: &Gpu,
        name: &str,
        source: &str,
        entry: &str,
        constants: &[(&str, f64)],
        storage: &[Access],
    ) -> Result<Kernel> {
        Kernel::build(gpu, name, source, entry, constants, storage, true)
    }

    fn build(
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
            cache: None,
        });
        if let Some(err) = pollster::block_on(scope.pop()) {
            anyhow::bail!("compiling kernel {name}: {err}");
        }
        Ok(Kernel {
            name: name.to_string(),
            pipeline,
            layout,
            storage: storage.to_vec(),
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
}

impl Dispatch {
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
