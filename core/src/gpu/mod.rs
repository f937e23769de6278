//! Layer 1: the GPU context (instance, adapter, device, queue) and buffer helpers.
//!
//! Nothing here knows about the model; ops build on it.

// a browser's wgpu objects are !Send (one thread): the Arc<Gpu> is shared, never sent, there
#![cfg_attr(target_arch = "wasm32", allow(clippy::arc_with_non_send_sync))]

use anyhow::{anyhow, bail, Context, Result};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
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
    /// compiled pipelines, loaded from and saved to `cache_file` (Vulkan; `PIPELINE_CACHE`)
    cache: Option<wgpu::PipelineCache>,
    cache_file: Option<PathBuf>,
    cache_loaded: usize,
    /// hash of the pipeline cache on disk as this process knows it (loaded, if the driver took
    /// it, or last saved); saves are serialised by the lock
    cache_saved: std::sync::Mutex<u64>,
    /// bytes of every buffer created through these helpers (buffers live as long as the model
    /// and its batch plans, so this is the peak)
    bytes: AtomicU64,
    /// why the device was lost (driver reset, removal, `destroy`), set by wgpu's device-lost
    /// callback: once set, nothing more can run on this device
    lost: Arc<std::sync::Mutex<Option<String>>>,
    /// every kernel compiled on this device, by `ops::KernelSource` key
    kernels: KernelCache,
    /// the modules of those kernels as the device received them, in compile order
    compiled: std::sync::Mutex<Vec<CompiledKernel>>,
}

/// One kernel as a device received it: the complete WGSL module, its entry point and its
/// override constants (what a browser test compiles with its own WebGPU device).
#[derive(Clone, Debug)]
pub struct CompiledKernel {
    pub name: String,
    pub wgsl: String,
    pub entry: String,
    pub constants: Vec<(String, f64)>,
}

/// Compiled pipelines and their bind-group layouts, by kernel key (`ops::KernelSource::key`).
type KernelCache = std::sync::Mutex<
    std::collections::HashMap<String, (wgpu::ComputePipeline, wgpu::BindGroupLayout)>,
>;

/// The GPU device is gone (driver reset, GPU removed, out of memory past recovery): work
/// submitted to it never completes and every later call fails. Callers stop (a batch job) or
/// report it (the Engine, the C ABI's `TRAVPRO_ERR_DEVICE_LOST`) instead of retrying.
#[derive(Debug, thiserror::Error)]
#[error("GPU device lost: {0}")]
pub struct DeviceLost(pub String);

/// Whether `e` (or an error it wraps) is [`DeviceLost`].
pub fn is_device_lost(e: &anyhow::Error) -> bool {
    e.chain().any(|c| c.is::<DeviceLost>())
}

/// Runs `f` to completion. Natively it blocks (pollster), which is how every native caller
/// uses the async bottom of this crate; a browser cannot block, so there it is `Ok` only when
/// `f` is already done at its first poll, and otherwise says to use the async API.
pub fn wait<F: std::future::Future>(f: F) -> Result<F::Output> {
    #[cfg(not(target_arch = "wasm32"))]
    {
        Ok(pollster::block_on(f))
    }
    #[cfg(target_arch = "wasm32")]
    {
        let mut f = std::pin::pin!(f);
        let mut cx = std::task::Context::from_waker(std::task::Waker::noop());
        match f.as_mut().poll(&mut cx) {
            std::task::Poll::Ready(v) => Ok(v),
            std::task::Poll::Pending => {
                bail!("this call waits on the GPU, which a browser cannot block on: use the async API")
            }
        }
    }
}

/// What an error scope caught, as far as is known now: natively its pop is waited for; in a
/// browser a scope resolves only when the event loop runs, so an error not yet reported is not
/// seen here: it reaches the submit's scopes ([`Scopes`]), which are awaited with the
/// read-back.
pub fn settled(pop: impl std::future::Future<Output = Option<wgpu::Error>>) -> Option<wgpu::Error> {
    wait(pop).ok().flatten()
}

/// The out-of-memory and validation scopes around one submit. Natively they are settled at
/// once (the submit fails); in a browser they are popped at once and awaited with the
/// read-back, which then fails with the same message.
pub struct Scopes {
    oom: wgpu::ErrorScopeGuard,
    invalid: wgpu::ErrorScopeGuard,
}

/// What a submit's two scopes caught: (validation, out of memory).
pub type ScopeResult = (Option<wgpu::Error>, Option<wgpu::Error>);

/// A submit's popped scopes, awaited later.
pub struct ScopeErrors(std::pin::Pin<Box<dyn std::future::Future<Output = ScopeResult>>>);

impl std::fmt::Debug for ScopeErrors {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ScopeErrors")
    }
}

impl std::future::Future for ScopeErrors {
    type Output = ScopeResult;
    fn poll(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Self::Output> {
        self.0.as_mut().poll(cx)
    }
}

impl Scopes {
    pub fn push(device: &wgpu::Device) -> Scopes {
        let oom = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let invalid = device.push_error_scope(wgpu::ErrorFilter::Validation);
        Scopes { oom, invalid }
    }

    /// Pops both (innermost first): (validation, out of memory) errors, when they are known.
    pub fn pop(self) -> ScopeErrors {
        let invalid = self.invalid.pop();
        let oom = self.oom.pop();
        ScopeErrors(Box::pin(async move { (invalid.await, oom.await) }))
    }
}

/// A one-shot slot a wgpu callback (`map_async`) fills through its [`Fill`] and a future
/// awaits: ready with `Some` once the callback has run, `None` if wgpu dropped the callback
/// unrun. Natively the device was polled to completion first, so the callback has run, or is
/// running on another thread that polled the same device (then the wait is short).
struct Callback<T>(Arc<std::sync::Mutex<Slot<T>>>);

struct Slot<T> {
    value: Option<T>,
    dropped: bool,
    waker: Option<std::task::Waker>,
}

/// The callback's end of a [`Callback`]; dropped unfilled, it ends the wait with `None`.
struct Fill<T>(Arc<std::sync::Mutex<Slot<T>>>);

impl<T> Callback<T> {
    fn new() -> (Callback<T>, Fill<T>) {
        let slot = Arc::new(std::sync::Mutex::new(Slot {
            value: None,
            dropped: false,
            waker: None,
        }));
        (Callback(slot.clone()), Fill(slot))
    }
}

impl<T> Fill<T> {
    fn set(self, v: T) {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).value = Some(v);
        // Drop wakes the waiting future
    }
}

impl<T> Drop for Fill<T> {
    fn drop(&mut self) {
        let mut slot = self.0.lock().unwrap_or_else(|e| e.into_inner());
        slot.dropped = true;
        if let Some(w) = slot.waker.take() {
            w.wake();
        }
    }
}

impl<T> std::future::Future for Callback<T> {
    type Output = Option<T>;
    fn poll(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<T>> {
        let mut slot = self.0.lock().unwrap_or_else(|e| e.into_inner());
        match slot.value.take() {
            Some(v) => std::task::Poll::Ready(Some(v)),
            None if slot.dropped => std::task::Poll::Ready(None),
            None => {
                slot.waker = Some(cx.waker().clone());
                std::task::Poll::Pending
            }
        }
    }
}

/// Registers wgpu's device-lost callback, which records the reason in the returned cell.
fn watch_lost(device: &wgpu::Device) -> Arc<std::sync::Mutex<Option<String>>> {
    let lost = Arc::new(std::sync::Mutex::new(None));
    let cell = lost.clone();
    device.set_device_lost_callback(move |reason, msg| {
        if let Ok(mut l) = cell.lock() {
            *l = Some(if msg.is_empty() {
                format!("{reason:?}")
            } else {
                format!("{reason:?}: {msg}")
            });
        }
    });
    lost
}

/// Where compiled pipelines are kept between runs: `TRAVPRO_PIPELINE_CACHE` (a directory, or
/// `0`/`off` for none), else `$XDG_CACHE_HOME/travpro`, else `~/.cache/travpro`.
pub fn pipeline_cache_dir_from_env() -> Option<PathBuf> {
    match std::env::var_os("TRAVPRO_PIPELINE_CACHE") {
        Some(v) if v == "0" || v == "off" || v.is_empty() => None,
        Some(v) => Some(PathBuf::from(v)),
        None => std::env::var_os("XDG_CACHE_HOME")
            .map(PathBuf::from)
            .or_else(|| std::env::var_os("HOME").map(|h| Path::new(&h).join(".cache")))
            .map(|d| d.join("travpro")),
    }
}

/// The instance over the backends selected by `WGPU_BACKEND`.
fn instance_from_env() -> wgpu::Instance {
    wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env())
}

/// The backend as its users name it (wgpu's `Debug` prints `Gl`, `Dx12`, `BrowserWebGpu`).
pub fn backend_name(backend: wgpu::Backend) -> &'static str {
    match backend {
        wgpu::Backend::Noop => "noop",
        wgpu::Backend::Vulkan => "Vulkan",
        wgpu::Backend::Metal => "Metal",
        wgpu::Backend::Dx12 => "DX12",
        wgpu::Backend::Gl => "GL",
        wgpu::Backend::BrowserWebGpu => "WebGPU",
    }
}

/// The device type in words (`Cpu`: a software driver such as lavapipe, SwiftShader, llvmpipe).
pub fn device_type_name(t: wgpu::DeviceType) -> &'static str {
    match t {
        wgpu::DeviceType::Other => "other",
        wgpu::DeviceType::IntegratedGpu => "integrated GPU",
        wgpu::DeviceType::DiscreteGpu => "discrete GPU",
        wgpu::DeviceType::VirtualGpu => "virtual GPU",
        wgpu::DeviceType::Cpu => "CPU",
    }
}

/// The names `WGPU_BACKEND` takes (comma-separated), as wgpu parses them.
pub const BACKEND_NAMES: &str =
    "vulkan (vk), dx12 (d3d12), metal (mtl), gl (opengl, gles), webgpu, noop";

/// The backends `WGPU_BACKEND` selects (default: wgpu's primary ones: Vulkan, Metal, DX12,
/// WebGPU); an unknown or empty name is an error listing the valid ones (wgpu itself would
/// ignore it and find no adapter).
pub fn backends_from_env() -> Result<wgpu::Backends> {
    let Ok(v) = std::env::var("WGPU_BACKEND") else {
        return Ok(wgpu::Backends::PRIMARY);
    };
    for item in v.to_lowercase().split(',').map(str::trim) {
        let known = [
            "vulkan", "vk", "dx12", "d3d12", "metal", "mtl", "opengl", "gles", "gl", "webgpu",
            "noop",
        ];
        if !known.contains(&item) {
            bail!("WGPU_BACKEND={v:?}: unknown backend {item:?}; valid (comma-separated): {BACKEND_NAMES}");
        }
    }
    Ok(wgpu::Backends::from_comma_list(&v))
}

/// `WGPU_POWER_PREF`: low, high (the default) or none; anything else is an error.
pub fn power_preference_from_env() -> Result<wgpu::PowerPreference> {
    match std::env::var("WGPU_POWER_PREF") {
        Err(_) => Ok(wgpu::PowerPreference::HighPerformance),
        Ok(v) => match v.to_lowercase().as_str() {
            "low" => Ok(wgpu::PowerPreference::LowPower),
            "high" => Ok(wgpu::PowerPreference::HighPerformance),
            "none" => Ok(wgpu::PowerPreference::None),
            _ => bail!("WGPU_POWER_PREF={v:?}: valid values are low, high, none"),
        },
    }
}

/// Every adapter the environment's backends offer, in the order `travpro info` numbers them
/// (the numbers `--gpu` takes).
pub fn list_adapters() -> Result<Vec<wgpu::Adapter>> {
    let backends = backends_from_env()?;
    let instance = instance_from_env();
    wait(instance.enumerate_adapters(backends))
}

/// The adapter index `--gpu` / [`select_gpu`] asked for (`usize::MAX`: none).
static SELECTED_GPU: AtomicU64 = AtomicU64::new(u64::MAX);

/// Devices opened by [`Gpu::new`], [`Gpu::open`] and [`Gpu::open_with`] after this call use
/// adapter `index` of [`list_adapters`] (`None`: the environment's choice). The CLI's `--gpu`.
pub fn select_gpu(index: Option<usize>) {
    SELECTED_GPU.store(index.map_or(u64::MAX, |i| i as u64), Ordering::Relaxed);
}

/// The index [`select_gpu`] set, if any.
pub fn selected_gpu() -> Option<usize> {
    match SELECTED_GPU.load(Ordering::Relaxed) {
        u64::MAX => None,
        i => Some(i as usize),
    }
}

/// What to install when no adapter is found under `WGPU_BACKEND` (`backend`, as given).
pub fn no_adapter_hint(backend: Option<&str>) -> String {
    let gl = backend.is_some_and(|b| wgpu::Backends::from_comma_list(b) == wgpu::Backends::GL);
    if gl {
        // the GL backend needs EGL and a Mesa GL driver, none of which a Vulkan driver brings
        "on Linux install EGL and Mesa's GL drivers (e.g. `apt-get install libegl1 libegl-mesa0 \
         libgl1-mesa-dri` for llvmpipe), or unset WGPU_BACKEND for Vulkan"
            .to_string()
    } else {
        "on Linux install a Vulkan driver (e.g. `apt-get install mesa-vulkan-drivers` for the CPU \
         driver lavapipe)"
            .to_string()
    }
}

/// Which of `adapters` a command uses: `index` (`--gpu N`), else the first whose name contains
/// `WGPU_ADAPTER_NAME` (case-insensitive), else the first by `WGPU_POWER_PREF` (high: discrete,
/// integrated, other, virtual, CPU; low: integrated first; none: the first), as wgpu's
/// `request_adapter` orders them.
pub fn choose_adapter(adapters: &[wgpu::Adapter], index: Option<usize>) -> Result<usize> {
    let names = || {
        if adapters.is_empty() {
            "none".to_string()
        } else {
            adapters
                .iter()
                .enumerate()
                .map(|(i, a)| format!("{i}: {}", a.get_info().name))
                .collect::<Vec<_>>()
                .join(", ")
        }
    };
    let backend = std::env::var("WGPU_BACKEND").map_or("default".to_string(), |v| format!("{v:?}"));
    if let Some(i) = index {
        if i >= adapters.len() {
            bail!(
                "GPU adapter {i} asked for (--gpu, TRAVPRO_GPU): there {} under WGPU_BACKEND={backend} ({}); `travpro info` lists them",
                match adapters.len() {
                    1 => "is 1 adapter".to_string(),
                    n => format!("are {n} adapters"),
                },
                names()
            );
        }
        return Ok(i);
    }
    if adapters.is_empty() {
        bail!(
            "no GPU adapter found under WGPU_BACKEND={backend}; {}",
            no_adapter_hint(std::env::var("WGPU_BACKEND").ok().as_deref())
        );
    }
    if let Ok(name) = std::env::var("WGPU_ADAPTER_NAME") {
        let want = name.to_lowercase();
        return adapters
            .iter()
            .position(|a| a.get_info().name.to_lowercase().contains(&want))
            .ok_or_else(|| {
                anyhow!(
                    "WGPU_ADAPTER_NAME={name:?} matches no adapter; available: {}",
                    names()
                )
            });
    }
    let pref = power_preference_from_env()?;
    let order = |t: wgpu::DeviceType| -> u8 {
        let low = pref == wgpu::PowerPreference::LowPower;
        match t {
            wgpu::DeviceType::DiscreteGpu if low => 2,
            wgpu::DeviceType::IntegratedGpu if low => 1,
            wgpu::DeviceType::DiscreteGpu => 1,
            wgpu::DeviceType::IntegratedGpu => 2,
            wgpu::DeviceType::Other => 3,
            wgpu::DeviceType::VirtualGpu => 4,
            wgpu::DeviceType::Cpu => 5,
        }
    };
    if pref == wgpu::PowerPreference::None {
        return Ok(0);
    }
    Ok((0..adapters.len())
        .min_by_key(|&i| (order(adapters[i].get_info().device_type), i))
        .expect("not empty"))
}

fn pick_adapter(index: Option<usize>) -> Result<wgpu::Adapter> {
    power_preference_from_env()?;
    let mut adapters = list_adapters()?;
    let i = choose_adapter(&adapters, index)?;
    Ok(adapters.swap_remove(i))
}

/// Whether to open the device with cooperative matrices: the adapter offers them with a
/// 16×16×16 f16 × f16 → f32 configuration, and `TRAVPRO_COOP_MATRIX` is not `0`.
static COOP_REQUESTED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Devices opened after this call ask for cooperative matrices where the adapter offers them
/// (wgpu's `EXPERIMENTAL_COOPERATIVE_MATRIX`: experimental, so off unless asked for; also
/// `TRAVPRO_COOP_MATRIX=1`; `=0` keeps it off whatever is asked).
pub fn request_coop_matrix(on: bool) {
    COOP_REQUESTED.store(on, Ordering::Relaxed);
}

fn coop_matrix_wanted(adapter: &wgpu::Adapter) -> bool {
    let asked = match std::env::var("TRAVPRO_COOP_MATRIX").as_deref() {
        Ok("0") => false,
        Ok("1") => true,
        _ => COOP_REQUESTED.load(Ordering::Relaxed),
    };
    if !asked {
        return false;
    }
    let feature = wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX;
    adapter.features().contains(feature)
        && adapter.cooperative_matrix_properties().iter().any(|p| {
            (p.m_size, p.n_size, p.k_size) == (16, 16, 16)
                && p.ab_type == wgpu::CooperativeScalarType::F16
                && p.cr_type == wgpu::CooperativeScalarType::F32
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
        Gpu::new_on(selected_gpu())
    }

    /// As [`Gpu::new`] on adapter `index` of [`list_adapters`] (`None`: the environment's
    /// choice, [`choose_adapter`]).
    pub fn new_on(index: Option<usize>) -> Result<Arc<Gpu>> {
        let want = match std::env::var("TRAVPRO_UNIFIED_MEMORY").as_deref() {
            Ok("0") => Some(false),
            Ok("1") => Some(true),
            _ => None,
        };
        Gpu::open_on(index, want, pipeline_cache_dir_from_env().as_deref())
    }

    /// As [`Gpu::new`], with unified memory on (`Some(true)`, where the adapter allows), off, or
    /// chosen by the device type (`None`: integrated GPUs only).
    pub fn open(unified_memory: Option<bool>) -> Result<Arc<Gpu>> {
        Gpu::open_with(unified_memory, pipeline_cache_dir_from_env().as_deref())
    }

    /// As [`Gpu::open`], keeping compiled pipelines in `cache_dir` (none: no pipeline cache).
    pub fn open_with(unified_memory: Option<bool>, cache_dir: Option<&Path>) -> Result<Arc<Gpu>> {
        Gpu::open_on(selected_gpu(), unified_memory, cache_dir)
    }

    /// As [`Gpu::open_with`] on adapter `index` of [`list_adapters`] (`None`: the
    /// environment's choice, [`choose_adapter`]).
    pub fn open_on(
        index: Option<usize>,
        unified_memory: Option<bool>,
        cache_dir: Option<&Path>,
    ) -> Result<Arc<Gpu>> {
        let adapter = pick_adapter(index)?;
        wait(Gpu::open_adapter(adapter, unified_memory, cache_dir))?
    }

    /// The browser's WebGPU adapter (high performance) and a device with its limits: no
    /// pipeline cache, no unified memory, no SUBGROUP (the emulated cooperative-matrix kernels
    /// stay native), SHADER_F16 where the browser offers `shader-f16`.
    #[cfg(target_arch = "wasm32")]
    pub async fn new_web() -> Result<Arc<Gpu>> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
            backends: wgpu::Backends::BROWSER_WEBGPU,
            ..wgpu::InstanceDescriptor::new_without_display_handle()
        });
        let adapter = instance
            .request_adapter(&wgpu::RequestAdapterOptions {
                power_preference: wgpu::PowerPreference::HighPerformance,
                ..Default::default()
            })
            .await
            .map_err(|_| {
                anyhow!(
                    "this browser has WebGPU but gave no WebGPU adapter (it may be switched off: \
                     Chromium on Linux needs --enable-unsafe-webgpu --enable-features=Vulkan; \
                     chrome://gpu says why)"
                )
            })?;
        Gpu::open_adapter(adapter, Some(false), None).await
    }

    /// Requests a device from `adapter` with the adapter's own limits (see [`Gpu::new`]).
    pub async fn open_adapter(
        adapter: wgpu::Adapter,
        unified_memory: Option<bool>,
        cache_dir: Option<&Path>,
    ) -> Result<Arc<Gpu>> {
        let info = adapter.get_info();
        let limits = adapter.limits();
        let mappable = wgpu::Features::MAPPABLE_PRIMARY_BUFFERS;
        let unified = unified_memory.unwrap_or(info.device_type == wgpu::DeviceType::IntegratedGpu)
            && adapter.features().contains(mappable);
        let mut wanted = if cfg!(target_arch = "wasm32") {
            wgpu::Features::SHADER_F16
        } else {
            wgpu::Features::SHADER_F16
                | wgpu::Features::SUBGROUP
                | wgpu::Features::TIMESTAMP_QUERY
                | wgpu::Features::PIPELINE_CACHE
        };
        if unified {
            wanted |= mappable;
        }
        let coop = coop_matrix_wanted(&adapter);
        if coop {
            wanted |= wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX;
        }
        let features = adapter.features() & wanted;
        let (device, queue) = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("travpro"),
                required_features: features,
                required_limits: limits.clone(),
                experimental_features: if coop {
                    // SAFETY: the only experimental feature requested is cooperative matrices, used
                    // only by `ops::coop` (its own kernels, validated by naga in tests/coop.rs).
                    unsafe { wgpu::ExperimentalFeatures::enabled() }
                } else {
                    wgpu::ExperimentalFeatures::disabled()
                },
                memory_hints: wgpu::MemoryHints::Performance,
                trace: wgpu::Trace::Off,
            })
            .await
            .with_context(|| format!("requesting a device from adapter {:?}", info.name))?;
        device.on_uncaptured_error(Arc::new(|e| {
            eprintln!("travpro: GPU error: {e}");
        }));
        let cache_file = cache_dir
            .filter(|_| features.contains(wgpu::Features::PIPELINE_CACHE))
            .and_then(|d| wgpu::util::pipeline_cache_key(&info).map(|k| d.join(k)));
        let data = cache_file.as_ref().and_then(|f| std::fs::read(f).ok());
        let cache = cache_file.as_ref().map(|_| {
            // SAFETY: `data` is what `get_data` wrote for this adapter key; wgpu and the driver
            // check its header (vendor, device, driver) and `fallback` starts empty if it is stale.
            unsafe {
                device.create_pipeline_cache(&wgpu::PipelineCacheDescriptor {
                    label: Some("travpro"),
                    data: data.as_deref(),
                    fallback: true,
                })
            }
        });
        // a file the driver rejected (stale, corrupt) reads back as another (empty) cache: then
        // the disk copy is not what we hold, and the next save replaces it
        let on_disk = match (&cache, &data) {
            (Some(c), Some(d)) if c.get_data().as_deref() == Some(&d[..]) => {
                crate::seed::fnv1a64_bytes(d)
            }
            _ => 0,
        };
        Ok(Arc::new(Gpu {
            adapter,
            queue,
            info,
            limits,
            unified_memory: unified,
            cache,
            cache_file,
            cache_loaded: data.as_ref().map_or(0, |d| d.len()),
            cache_saved: std::sync::Mutex::new(on_disk),
            bytes: AtomicU64::new(0),
            lost: watch_lost(&device),
            device,
            kernels: Default::default(),
            compiled: Default::default(),
        }))
    }

    /// Wraps a device the caller opened (an application that already uses wgpu shares its
    /// device): its own features and limits apply; no pipeline cache, no unified-memory staging.
    /// Its device-lost callback stays the application's: a loss then comes back as the GPU
    /// errors it causes, not as [`DeviceLost`].
    pub fn from_device(
        adapter: wgpu::Adapter,
        device: wgpu::Device,
        queue: wgpu::Queue,
    ) -> Arc<Gpu> {
        let info = adapter.get_info();
        let limits = device.limits();
        Arc::new(Gpu {
            adapter,
            queue,
            info,
            limits,
            unified_memory: false,
            cache: None,
            cache_file: None,
            cache_loaded: 0,
            cache_saved: std::sync::Mutex::new(0),
            bytes: AtomicU64::new(0),
            // the application owns this device's lost callback (wgpu keeps one): not replaced
            lost: Arc::new(std::sync::Mutex::new(None)),
            device,
            kernels: Default::default(),
            compiled: Default::default(),
        })
    }

    /// Why the device was lost, if it was (wgpu reports it on the next poll after the loss).
    pub fn lost(&self) -> Option<String> {
        self.lost.lock().ok().and_then(|l| l.clone())
    }

    /// `Err(DeviceLost)` once the device is gone.
    pub fn alive(&self) -> Result<()> {
        match self.lost() {
            Some(why) => Err(DeviceLost(why).into()),
            None => Ok(()),
        }
    }

    /// The kernel compiled under `key` on this device: from the cache, or made by `build` and
    /// kept (a failed build is not kept).
    pub fn kernel_cache(
        &self,
        key: &str,
        build: impl FnOnce() -> Result<(wgpu::ComputePipeline, wgpu::BindGroupLayout)>,
    ) -> Result<(wgpu::ComputePipeline, wgpu::BindGroupLayout)> {
        let mut map = self
            .kernels
            .lock()
            .map_err(|_| anyhow::anyhow!("kernel cache poisoned"))?;
        if let Some(k) = map.get(key) {
            return Ok(k.clone());
        }
        let k = build()?;
        map.insert(key.to_string(), k.clone());
        Ok(k)
    }

    /// Keeps `k` in [`Gpu::compiled_kernels`] (called once per kernel compiled).
    pub fn record_kernel(&self, k: CompiledKernel) {
        self.compiled
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(k);
    }

    /// Every kernel compiled on this device so far, in compile order.
    pub fn compiled_kernels(&self) -> Vec<CompiledKernel> {
        self.compiled
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// The pipeline cache every kernel is compiled through, if any.
    pub fn pipeline_cache(&self) -> Option<&wgpu::PipelineCache> {
        self.cache.as_ref()
    }

    /// Bytes of pipeline cache read at start (0: none or cold).
    pub fn pipeline_cache_loaded(&self) -> usize {
        self.cache_loaded
    }

    /// Writes the pipeline cache to disk (atomically: a temporary file renamed) when it differs
    /// from what is there. Saves from several threads are serialised.
    /// Failing to write is not an error for the caller's work: it returns the reason.
    pub fn save_pipeline_cache(&self) -> Result<()> {
        let (Some(cache), Some(file)) = (&self.cache, &self.cache_file) else {
            return Ok(());
        };
        // one save at a time in the process (every Gpu writes the same temporary name)
        static SAVING: std::sync::Mutex<()> = std::sync::Mutex::new(());
        let _one = SAVING.lock().unwrap_or_else(|e| e.into_inner());
        let mut saved = self.cache_saved.lock().unwrap_or_else(|e| e.into_inner());
        let Some(data) = cache.get_data() else {
            return Ok(());
        };
        let hash = crate::seed::fnv1a64_bytes(&data);
        if hash == *saved {
            return Ok(());
        }
        if let Some(dir) = file.parent() {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("creating the pipeline cache folder {}", dir.display()))?;
        }
        crate::util::write_atomic(file, &data)
            .with_context(|| format!("writing the pipeline cache {}", file.display()))?;
        *saved = hash;
        Ok(())
    }

    /// Bytes of all buffers created so far (weights, activations, staging, readback).
    pub fn buffer_bytes(&self) -> u64 {
        self.bytes.load(Ordering::Relaxed)
    }

    /// `bytes` rounded up to whole words (at least one), refused past one storage binding
    /// (`hint` ends the message), and counted.
    fn binding_size(&self, label: &str, bytes: u64, hint: &str) -> Result<u64> {
        let size = bytes.max(4).div_ceil(4) * 4;
        if size > self.max_binding() {
            bail!(
                "buffer {label:?} needs {size} bytes but this adapter binds at most {} bytes{hint}",
                self.max_binding()
            );
        }
        self.count(size);
        Ok(size)
    }

    fn count(&self, size: u64) {
        self.bytes.fetch_add(size, Ordering::Relaxed);
    }

    /// A one-line description: adapter name, backend, device type.
    pub fn describe(&self) -> String {
        format!(
            "{} ({}, {}{})",
            self.info.name,
            backend_name(self.info.backend),
            device_type_name(self.info.device_type),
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

    /// The device has cooperative matrices (16×16×16 f16 × f16 → f32): `ops::coop` can run.
    pub fn coop_matrix(&self) -> bool {
        self.device
            .features()
            .contains(wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX)
    }

    /// A storage buffer of `bytes` bytes (rounded up to 4), zero-initialised.
    pub fn storage(&self, label: &str, bytes: u64) -> Result<wgpu::Buffer> {
        let size = self.binding_size(
            label,
            bytes,
            " (max_storage_buffer_binding_size); use a smaller --batch",
        )?;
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
        let size = self.binding_size(label, bytes, "")?;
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
        let size = bytes.max(4).div_ceil(4) * 4;
        self.count(size);
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// Maps `buf` (a readback buffer whose copy has been submitted), reads `len` floats, unmaps.
    /// Waits for every submission so far.
    pub fn read_mapped(&self, buf: &wgpu::Buffer, len: usize) -> Result<Vec<f32>> {
        self.read_mapped_after(buf, len, None)
    }

    /// [`Gpu::read_mapped`], waiting only for `submission` (the one that copied into `buf`) when
    /// given: a batch read back while the next one is in flight does not wait for that one.
    /// Blocks ([`wait`]): native only; a browser awaits [`Gpu::read_mapped_async`].
    pub fn read_mapped_after(
        &self,
        buf: &wgpu::Buffer,
        len: usize,
        submission: Option<wgpu::SubmissionIndex>,
    ) -> Result<Vec<f32>> {
        wait(self.read_mapped_async(buf, len, submission))?
    }

    /// The one read-back: maps `buf`, reads `len` floats, unmaps. Natively it drives the device
    /// (polls until `submission`, or everything, is done, so the map callback has fired when it
    /// is first polled); in a browser `poll` does nothing and the map resolves when the event
    /// loop runs, so it is awaited.
    pub async fn read_mapped_async(
        &self,
        buf: &wgpu::Buffer,
        len: usize,
        submission: Option<wgpu::SubmissionIndex>,
    ) -> Result<Vec<f32>> {
        let bytes = (len * 4) as u64;
        let slice = buf.slice(..bytes.max(4));
        let (mapped, fill) = Callback::new();
        slice.map_async(wgpu::MapMode::Read, move |r| fill.set(r));
        if cfg!(not(target_arch = "wasm32")) {
            self.device
                .poll(wgpu::PollType::Wait {
                    submission_index: submission,
                    timeout: None,
                })
                .map_err(|e| anyhow!("GPU poll failed: {e}"))?;
        }
        mapped
            .await
            .ok_or_else(|| anyhow!("GPU readback never completed"))?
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
/// `travpro info`: every adapter under `WGPU_BACKEND`, numbered as `--gpu` takes them, the one a
/// command would use (with `index`, `WGPU_ADAPTER_NAME`, `WGPU_POWER_PREF`) marked
/// `<- used`. The second value says why none would be used, if so.
pub fn info_report(index: Option<usize>) -> Result<(String, Result<usize>)> {
    use std::fmt::Write;
    let mut s = String::new();
    power_preference_from_env()?;
    let adapters = list_adapters()?;
    let chosen = choose_adapter(&adapters, index);
    for (i, a) in adapters.iter().enumerate() {
        let info = a.get_info();
        let l = a.limits();
        let mark = if chosen.as_ref().ok() == Some(&i) {
            "  <- used"
        } else {
            ""
        };
        let _ = writeln!(s, "adapter {i}: {}{mark}", info.name);
        let _ = writeln!(
            s,
            "  backend: {}, type: {}",
            backend_name(info.backend),
            device_type_name(info.device_type)
        );
        let _ = writeln!(s, "  driver: {} {}", info.driver, info.driver_info);
        let _ = writeln!(s, "  features: {:?}", a.features());
        let coop: Vec<String> = a
            .cooperative_matrix_properties()
            .iter()
            .map(|p| {
                format!(
                    "{}x{}x{} {:?}->{:?}",
                    p.m_size, p.n_size, p.k_size, p.ab_type, p.cr_type
                )
            })
            .collect();
        let _ = writeln!(s, "  cooperative matrix: [{}]", coop.join(", "));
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
    Ok((s, chosen))
}
