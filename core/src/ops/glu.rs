//! Gated MLP activation `act(gate) · up` (DINOv3's SwiGLU variant, `use_gated_mlp`).
//! Kernel: `shaders/glu.wgsl`.

use super::{grid_1d, Access, Dispatch, GpuTensor, Kernel, KernelSource};
use crate::gpu::Gpu;
use anyhow::Result;

const SRC: &str = include_str!("../../shaders/glu.wgsl");

crate::uniform! {
    pub struct Params {
        pub rows: u32,
        pub i: u32,
        pub _pad: [u32; 2],
    }
}

/// The gate's activation.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub enum Act {
    Gelu,
    Silu,
}

/// The kernel for one gate activation (override `ACT`).
pub fn source(act: Act) -> KernelSource {
    let code = match act {
        Act::Gelu => 0.0,
        Act::Silu => 1.0,
    };
    KernelSource::new::<Params>("glu", SRC, "main", &[Access::Read, Access::ReadWrite])
        .constant("ACT", code)
}

pub struct Glu {
    kernel: Kernel,
}

impl Glu {
    pub fn new(gpu: &Gpu, act: Act) -> Result<Glu> {
        Ok(Glu {
            kernel: source(act).compile(gpu)?,
        })
    }

    /// `g` [rows, 2·I] (gate | up) → `y` [rows, I].
    pub fn record(&self, gpu: &Gpu, g: &GpuTensor, y: &GpuTensor) -> Dispatch {
        let (rows, inter) = (y.rows(), y.cols());
        g.assert_shape("glu: gate and up", &[rows, 2 * inter]);
        let (g, y) = (&g.buffer, &y.buffer);
        let params = Params {
            rows: rows as u32,
            i: inter as u32,
            _pad: [0; 2],
        };
        self.kernel
            .dispatch(gpu, &params, &[g, y], grid_1d(rows * inter, 256))
    }
}

/// CPU reference.
pub fn cpu(act: Act, g: &[f32], rows: usize, inter: usize) -> Vec<f32> {
    let mut y = vec![0f32; rows * inter];
    for r in 0..rows {
        for i in 0..inter {
            let gate = g[r * 2 * inter + i];
            let up = g[r * 2 * inter + inter + i];
            let a = match act {
                Act::Gelu => super::gelu_ref(gate),
                Act::Silu => super::silu_ref(gate),
            };
            y[r * inter + i] = a * up;
        }
    }
    y
}
