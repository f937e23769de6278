//! `y = epilogue(x · wᵀ + bias)`: the GEMM behind every projection (QKV, out-proj, MLP, patch
//! embedding, head projection). Kernel: `shaders/linear.wgsl`.

use super::{Access, Dispatch, Kernel};
use crate::gpu::Gpu;
use anyhow::Result;

const SRC: &str = include_str!("../../shaders/linear.wgsl");
const TILE: usize = 64;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable, Default, Debug)]
pub struct Params {
    pub m: u32,
    pub n: u32,
    pub k: u32,
    pub rows_per_group: u32,
    pub group_stride: u32,
    pub group_offset: u32,
    pub _pad: [u32; 2],
}

/// What happens to `acc + bias` before it is stored.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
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
    fn code(self) -> u32 {
        match self {
            Epilogue::Bias => 0,
            Epilogue::Gelu => 1,
            Epilogue::Residual => 2,
            Epilogue::Silu => 3,
        }
    }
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
}

/// The GEMM kernels, one pipeline per epilogue.
pub struct Linear {
    kernels: Vec<(Epilogue, Kernel)>,
}

impl Linear {
    pub fn new(gpu: &Gpu) -> Result<Linear> {
        let access = [
            Access::Read,
            Access::Read,
            Access::Read,
            Access::Read,
            Access::ReadWrite,
        ];
        let mut kernels = Vec::new();
        for e in [
            Epilogue::Bias,
            Epilogue::Gelu,
            Epilogue::Residual,
            Epilogue::Silu,
        ] {
            let name = format!("linear_{e:?}").to_lowercase();
            let k = Kernel::new(
                gpu,
                &name,
                SRC,
                "main",
                &[("EPI", e.code() as f64)],
                &access,
            )?;
            kernels.push((e, k));
        }
        Ok(Linear { kernels })
    }

    /// Records `y[scatter(r), :] = epi(x[r, :] · wᵀ + bias)` for `r < m`; `w` is [n, k].
    /// `gamma` is read only by [`Epilogue::Residual`] (pass any buffer otherwise).
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &self,
        gpu: &Gpu,
        epi: Epilogue,
        x: &wgpu::Buffer,
        w: &wgpu::Buffer,
        bias: &wgpu::Buffer,
        gamma: &wgpu::Buffer,
        y: &wgpu::Buffer,
        (m, n, k): (usize, usize, usize),
        scatter: Scatter,
    ) -> Dispatch {
        let kernel = &self
            .kernels
            .iter()
            .find(|(e, _)| *e == epi)
            .expect("every epilogue is built")
            .1;
        let params = Params {
            m: m as u32,
            n: n as u32,
            k: k as u32,
            rows_per_group: scatter.rows_per_group as u32,
            group_stride: scatter.group_stride as u32,
            group_offset: scatter.group_offset as u32,
            _pad: [0; 2],
        };
        let grid = [n.div_ceil(TILE) as u32, m.div_ceil(TILE) as u32, 1];
        kernel.dispatch(gpu, &params, &[x, w, bias, gamma, y], grid)
    }
}

/// CPU reference (f64 accumulation). `y` must hold the scattered rows; for `Residual` it holds the
/// residual stream and is updated in place.
#[allow(clippy::too_many_arguments)]
pub fn cpu(
    epi: Epilogue,
    x: &[f32],
    w: &[f32],
    bias: &[f32],
    gamma: &[f32],
    y: &mut [f32],
    (m, n, k): (usize, usize, usize),
    scatter: Scatter,
) {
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
