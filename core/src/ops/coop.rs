//! `y = epilogue(x · wᵀ + bias)` on cooperative matrices (tensor cores; `wgpu_cooperative_matrix`,
//! Vulkan `VK_KHR_cooperative_matrix` or Metal simdgroup matrices): the interface and semantics of
//! [`linear::Linear::record`](super::linear::Linear::record) with f16 weights. Kernel:
//! `shaders/linear_coop.wgsl` (64×64 output tile per workgroup, four subgroups of 32×32, 16×16×16
//! f16 × f16 → f32 matrices).
//!
//! Buffers: `x` [m, k] f32 row-major (converted to f16 as it is staged, so |x| must stay below
//! 65504), `w` [n, k] **f16** row-major with its byte size rounded up to 16 and zero padded
//! (`Gpu::upload_f16`'s format), `bias` \[n\] f32, `gamma` \[n\] f32 (read by `Residual` only), `y`
//! the f32 output holding every scattered row. The CPU reference is [`cpu`] (f16-rounded x and w,
//! f64 accumulation).

use super::linear::{self, Epilogue, GemmArgs, HostLaunch, Launch};
use super::tensor::DType;
use super::{Access, Dispatch, Kernel, KernelSource};
use crate::gpu::Gpu;
use anyhow::{bail, Result};

const SRC: &str = include_str!("../../shaders/linear_coop.wgsl");
const TILE: usize = 64;
/// workgroup memory: As, Bs (64 × 40 f16 each) and Cs (64 × 68 f32)
const WORKGROUP_BYTES: u32 = 2 * 64 * 40 * 2 + 64 * 68 * 4;

const EPILOGUES: [Epilogue; 4] = [
    Epilogue::Bias,
    Epilogue::Gelu,
    Epilogue::Residual,
    Epilogue::Silu,
];

/// The uniform: the portable GEMM's (same M, N, K and scatter).
pub use super::linear::Params;

/// The kernel for one epilogue (override `EPI`) and workgroup size (define `WG`). `emulated`:
/// the matrix steps as scalar loops (see [`CoopLinear::emulated`]).
pub fn source(epi: Epilogue, workgroup: u32, emulated: bool) -> KernelSource {
    let access = [
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ];
    KernelSource::new::<Params>("linear_coop", SRC, "main", &access)
        .either("emul", "coop", emulated)
        .define("WG", workgroup)
        .constant("EPI", epi.code() as f64)
}

/// The complete module as the device receives it (directives, shared math, kernel; override
/// constants at their defaults): for validating the WGSL without a device that can run it.
pub fn full_wgsl(epi: Epilogue, workgroup: u32, emulated: bool) -> String {
    source(epi, workgroup, emulated)
        .full_wgsl()
        .unwrap_or_else(|e| panic!("{e:#}"))
}

/// The cooperative-matrix GEMM kernels, one pipeline per epilogue.
pub struct CoopLinear {
    kernels: Vec<(Epilogue, Kernel)>,
    workgroup: u32,
}

impl CoopLinear {
    /// Builds the kernels; an error (not a panic) where the device was not opened with
    /// cooperative matrices ([`Gpu::coop_matrix`]), `SHADER_F16` and `SUBGROUP`, or lacks the
    /// workgroup memory.
    pub fn new(gpu: &Gpu) -> Result<CoopLinear> {
        if !gpu.coop_matrix() {
            bail!(
                "cooperative-matrix GEMM: adapter {:?} offers no 16×16×16 f16×f16→f32 cooperative \
                 matrix (or TRAVPRO_COOP_MATRIX=0)",
                gpu.info.name
            );
        }
        let need = wgpu::Features::SHADER_F16 | wgpu::Features::SUBGROUP;
        if !gpu.device.features().contains(need) {
            bail!("cooperative-matrix GEMM: the device lacks SHADER_F16 or SUBGROUP");
        }
        // four subgroups at the largest subgroup size the driver may pick
        let sg = gpu.info.subgroup_max_size;
        if sg == 0 {
            bail!("cooperative-matrix GEMM: the adapter reports no subgroup size");
        }
        CoopLinear::build(gpu, 4 * sg, false)
    }

    /// The same kernel with the three matrix steps (zeroed accumulators, multiply-add, store to
    /// the workgroup tile) replaced by scalar loops over the same workgroup tiles: for testing
    /// the staging (f32 → f16, the f16 unpacking of w), the epilogues and the scatter on any
    /// adapter with `SHADER_F16` and `SUBGROUP`. Not a fast path.
    pub fn emulated(gpu: &Gpu) -> Result<CoopLinear> {
        let need = wgpu::Features::SHADER_F16 | wgpu::Features::SUBGROUP;
        if !gpu.device.features().contains(need) {
            bail!("emulated cooperative-matrix GEMM: the device lacks SHADER_F16 or SUBGROUP");
        }
        CoopLinear::build(gpu, 64, true)
    }

    fn build(gpu: &Gpu, workgroup: u32, emulated: bool) -> Result<CoopLinear> {
        if gpu.limits.max_compute_workgroup_storage_size < WORKGROUP_BYTES {
            bail!(
                "cooperative-matrix GEMM: needs {WORKGROUP_BYTES} bytes of workgroup memory, the \
                 adapter has {}",
                gpu.limits.max_compute_workgroup_storage_size
            );
        }
        if workgroup > gpu.limits.max_compute_invocations_per_workgroup {
            bail!("cooperative-matrix GEMM: {workgroup} invocations per workgroup not allowed");
        }
        let mut kernels = Vec::new();
        for e in EPILOGUES {
            kernels.push((e, source(e, workgroup, emulated).compile(gpu)?));
        }
        Ok(CoopLinear { kernels, workgroup })
    }

    /// Invocations per workgroup (4 × the adapter's largest subgroup size).
    pub fn workgroup_size(&self) -> u32 {
        self.workgroup
    }

    /// Records `y[scatter(r), :] = epi(x[r, :] · wᵀ + bias)` for `r < m`; `w` is [n, k] f16.
    /// `gamma` is read only by [`Epilogue::Residual`] (pass any buffer otherwise). Panics when a
    /// buffer is smaller than the shape needs.
    pub fn record(&self, gpu: &Gpu, launch: &Launch) -> Dispatch {
        let (epi, (m, n, k)) = (launch.epi, launch.mnk);
        let kernel = &self
            .kernels
            .iter()
            .find(|(e, _)| *e == epi)
            .expect("every epilogue is built")
            .1;
        // w is read in 16-byte units: the f16 matrix padded to 16 bytes
        let w_bytes = (n * k * 2).max(1).div_ceil(16) * 16;
        let params = linear::launch_params(launch, w_bytes, false)
            .unwrap_or_else(|e| panic!("coop linear: {e:#}"));
        let grid = [n.div_ceil(TILE) as u32, m.div_ceil(TILE) as u32, 1];
        kernel.dispatch(gpu, &params, &launch.buffers(), grid)
    }

    /// [`CoopLinear::record`] of a GEMM on tensors (f16 weights), shapes checked first.
    pub fn record_gemm(&self, gpu: &Gpu, gemm: &GemmArgs) -> Result<Dispatch> {
        gemm.expect_weights(DType::F16)?;
        Ok(self.record(gpu, &gemm.launch()?))
    }
}

/// CPU reference: [`super::linear::cpu`] on x and w rounded to f16 (what the kernel
/// multiplies), f64 accumulation.
pub fn cpu(l: &HostLaunch, y: &mut [f32]) {
    let h =
        |v: &[f32]| -> Vec<f32> { v.iter().map(|&a| half::f16::from_f32(a).to_f32()).collect() };
    let (x, w) = (h(l.x), h(l.w));
    super::linear::cpu(&HostLaunch { x: &x, w: &w, ..*l }, y);
}
