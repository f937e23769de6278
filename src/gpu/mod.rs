//! Layer 1: the GPU context (instance, adapter, device, queue) and buffer helpers.
//!
//! Nothing here knows about the model; ops build on it.

use anyhow::{anyhow, bail, Context, Result};
use std::sync::Arc;

/// A device and its queue, created once per process (or per engine) and shared.
pub struct Gpu {
    pub adapter: wgpu::Adapter,
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    /// The device was opened with `MAPPABLE_PRIMARY_BUFFERS`: frames are written straight into
    /// mapped storage buffers (no staging copy). Only where CPU and GPU share memory.
    pub unified_memory: bool,
}

/// The instance over the backends selected by `WGPU_BACKEND`.
fn instance_from_env() -> wgpu::Instance {
    wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env())
}

fn backends_from_env() -> wgpu::Backends {
    wgpu::Backends::from_env().unwrap_or(wgpu::Backends::PRIMARY)
}

/// Every adapter the environment's backends offer.
pub fn list_adapters() -> Vec<wgpu::Adapter> {
    let instance = instance_from_env();
    pollster::block_on(instance.enumerate_adapters(backends_from_env()))
}

fn pick_adapter(instance: &wgpu::Instance) -> Result<wgpu::Adapter> {
    let backends = backends_from_env();
    if let Ok(name) = std::env::var("WGPU_ADAPTER_NAME") {
        let want = name.to_lowercase();
        let adapters = pollster::block_on(instance.enumerate_adapters(backends));
        let names: Vec<String> = adapters.iter().map(|a| a.get_info().name).collect();
        return adapters
            .into_iter()
            .find(|a| a.get_info().name.to_lowercase().contains(&want))
            .ok_or_else(|| {
                anyhow!(
                    "WGPU_ADAPTER_NAME={name:?} matches no adapter; available: {}",
                    if names.is_empty() {
                        "none".to_string()
                    } else {
                        names.join(", ")
                    }
                )
            });
    }
    let power_preference =
        wgpu::PowerPreference::from_env().unwrap_or(wgpu::PowerPreference::HighPerformance);
    pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
        power_preference,
        force_fallback_adapter: false,
        compatible_surface: None,
        apply_limit_buckets: false,
    }))
    .map_err(|e| {
        anyhow!(
            "no GPU adapter found ({e}); on Linux install a Vulkan driver \
             (e.g. `apt-get install mesa-vulkan-drivers` for the CPU driver lavapipe)"
        )
    })
}

impl Gpu {
    /// Opens the adapter chosen by the environment and requests a device with the adapter's own
    /// limits (not wgpu's small defaults).
    ///
    /// Unified memory (mappable storage buffers for frame uploads) is used on integrated GPUs
    /// (Jetson, laptops) when the adapter offers `MAPPABLE_PRIMARY_BUFFERS`;
    /// `TRAVPRO_UNIFIED_MEMORY=0` turns it off, `=1` asks for it on any adapter.
    pub fn new() -> Result<Arc<Gpu>> {
        let want = match std::env::var("TRAVPRO_UNIFIED_MEMORY").as_deref() {
            Ok("0") => Some(false),
            Ok("1") => Some(true),
            _ => None,
        };
        Gpu::open(want)
    }

    /// As [`Gpu::new`], with unified memory on (`Some(true)`, where the adapter allows), off, or
    /// chosen by the device type (`None`: integrated GPUs only).
    pub fn open(unified_memory: Option<bool>) -> Result<Arc<Gpu>> {
        let instance = instance_from_env();
        let adapter = pick_adapter(&instance)?;
        let info = adapter.get_info();
        let limits = adapter.limits();
        let mappable = wgpu::Features::MAPPABLE_PRIMARY_BUFFERS;
        let unified = unified_memory.unwrap_or(info.device_type == wgpu::DeviceType::IntegratedGpu)
            && adapter.features().contains(mappable);
        let mut wanted = wgpu::Features::SHADER_F16
            | wgpu::Features::SUBGROUP
            | wgpu::Features::TIMESTAMP_QUERY
            | wgpu::Features::PIPELINE_CACHE;
        if unified {
            wanted |= mappable;
        }
        let features = adapter.features() & wanted;
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("travpro"),
            required_features: features,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .with_context(|| format!("requesting a device from adapter {:?}", info.name))?;
        device.on_uncaptured_error(Arc::new(|e| {
            eprintln!("travpro: GPU error: {e}");
        }));
        Ok(Arc::new(Gpu {
            adapter,
            device,
            queue,
            info,
            limits,
            unified_memory: unified,
        }))
    }

    /// A one-line description: adapter name and backend.
    pub fn describe(&self) -> String {
        format!(
            "{} ({:?}, {:?}{})",
            self.info.name,
            self.info.backend,
            self.info.device_type,
            if self.unified_memory {
                ", unified memory"
            } else {
                ""
            }
        )
    }

    /// The largest buffer that one storage binding may cover, in bytes.
    pub fn max_binding(&self) -> u64 {
        self.limits
            .max_storage_buffer_binding_size
            .min(self.limits.max_buffer_size)
    }

    /// A storage buffer of `bytes` bytes (rounded up to 4), zero-initialised.
    pub fn storage(&self, label: &str, bytes: u64) -> Result<wgpu::Buffer> {
        let size = bytes.max(4).div_ceil(4) * 4;
        if size > self.max_binding() {
            bail!(
                "buffer {label:?} needs {size} bytes but this adapter binds at most {} bytes \
                 (max_storage_buffer_binding_size); use a smaller --batch",
                self.max_binding()
            );
        }
        Ok(self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_DST
                | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        }))
    }

    /// A storage buffer the CPU writes through a mapping (unified memory only), created mapped.
    pub fn mapped_storage(&self, label: &str, bytes: u64) -> Result<wgpu::Buffer> {
        let size = bytes.max(4).div_ceil(4) * 4;
        if size > self.max_binding() {
            bail!(
                "buffer {label:?} needs {size} bytes but this adapter binds at most {} bytes",
                self.max_binding()
            );
        }
        Ok(self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::MAP_WRITE,
            mapped_at_creation: true,
        }))
    }

    /// A storage buffer holding `data`.
    pub fn upload(&self, label: &str, data: &[f32]) -> Result<wgpu::Buffer> {
        let buf = self.storage(label, std::mem::size_of_val(data) as u64)?;
        if !data.is_empty() {
            self.queue.write_buffer(&buf, 0, bytemuck::cast_slice(data));
        }
        Ok(buf)
    }

    /// A storage buffer holding `data` as IEEE f16 (round to nearest even), its byte size
    /// rounded up to a multiple of 16 and zero padded: the f16 GEMM weight format
    /// (row-major, read as `array<f16>` or `array<vec4<f16>>`).
    pub fn upload_f16(&self, label: &str, data: &[f32]) -> Result<wgpu::Buffer> {
        let mut h: Vec<half::f16> = data.iter().map(|&v| half::f16::from_f32(v)).collect();
        h.resize(data.len().max(1).div_ceil(8) * 8, half::f16::ZERO);
        let buf = self.storage(label, std::mem::size_of_val(&h[..]) as u64)?;
        self.queue.write_buffer(&buf, 0, bytemuck::cast_slice(&h));
        Ok(buf)
    }

    /// A buffer the CPU maps for reading.
    pub fn readback(&self, label: &str, bytes: u64) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes.max(4).div_ceil(4) * 4,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// Maps `buf` (a readback buffer whose copy has been submitted), reads `len` floats, unmaps.
    pub fn read_mapped(&self, buf: &wgpu::Buffer, len: usize) -> Result<Vec<f32>> {
        let bytes = (len * 4) as u64;
        let slice = buf.slice(..bytes.max(4));
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| anyhow!("GPU poll failed: {e}"))?;
        rx.recv()
            .map_err(|_| anyhow!("GPU readback never completed"))?
            .map_err(|e| anyhow!("mapping a readback buffer failed: {e}"))?;
        let out = {
            let view = slice
                .get_mapped_range()
                .map_err(|e| anyhow!("reading a mapped buffer failed: {e:?}"))?;
            bytemuck::cast_slice::<u8, f32>(&view[..len * 4]).to_vec()
        };
        buf.unmap();
        Ok(out)
    }

    /// Copies `len` floats out of a storage buffer (test and debugging helper; one submit).
    pub fn download(&self, buf: &wgpu::Buffer, len: usize) -> Result<Vec<f32>> {
        let rb = self.readback("download", (len * 4) as u64);
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(buf, 0, &rb, 0, Some(((len * 4) as u64).max(4)));
        self.queue.submit([enc.finish()]);
        self.read_mapped(&rb, len)
    }
}

/// The `travpro info` report: every adapter, its backend, features and limits.
pub fn info_report() -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let adapters = list_adapters();
    if adapters.is_empty() {
        let _ = writeln!(
            s,
            "no adapters found (backends from WGPU_BACKEND: {:?})",
            backends_from_env()
        );
    }
    for (i, a) in adapters.iter().enumerate() {
        let info = a.get_info();
        let l = a.limits();
        let _ = writeln!(s, "adapter {i}: {}", info.name);
        let _ = writeln!(
            s,
            "  backend: {:?}, type: {:?}",
            info.backend, info.device_type
        );
        let _ = writeln!(s, "  driver: {} {}", info.driver, info.driver_info);
        let _ = writeln!(s, "  features: {:?}", a.features());
        let _ = writeln!(
            s,
            "  limits: max_storage_buffer_binding_size={} max_buffer_size={} \
             max_compute_workgroup_storage_size={} max_compute_invocations_per_workgroup={} \
             max_compute_workgroups_per_dimension={} max_storage_buffers_per_shader_stage={}",
            l.max_storage_buffer_binding_size,
            l.max_buffer_size,
            l.max_compute_workgroup_storage_size,
            l.max_compute_invocations_per_workgroup,
            l.max_compute_workgroups_per_dimension,
            l.max_storage_buffers_per_shader_stage
        );
    }
    s
}
