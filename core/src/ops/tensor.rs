//! A GPU buffer with its shape and element type ([`GpuTensor`]), and a weight matrix with its
//! bias ([`Affine`]): what the model hands the ops, so that an op checks shapes (rows, columns,
//! element type), not only byte sizes.

use crate::gpu::Gpu;
use anyhow::{bail, Result};

/// Element type of a [`GpuTensor`]: f32, or f16 as [`Gpu::upload_f16`] writes it (padded to
/// 16 bytes). A GEMM [`Precision`](super::linear::Precision) converts into it.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub enum DType {
    F32,
    F16,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::F32 => 4,
            DType::F16 => 2,
        }
    }
}

/// A storage buffer holding a row-major tensor of `shape` (the buffer may be larger: padding).
#[derive(Debug)]
pub struct GpuTensor {
    pub buffer: wgpu::Buffer,
    pub shape: Vec<usize>,
    pub dtype: DType,
}

impl GpuTensor {
    /// Wraps `buffer` as a tensor of `shape`; an error when the buffer is smaller than that.
    pub fn new(buffer: wgpu::Buffer, shape: &[usize], dtype: DType) -> Result<GpuTensor> {
        let t = GpuTensor {
            buffer,
            shape: shape.to_vec(),
            dtype,
        };
        if t.buffer.size() < t.bytes() as u64 {
            bail!(
                "tensor {:?} of {:?}: buffer of {} bytes, the shape needs {}",
                t.shape,
                t.dtype,
                t.buffer.size(),
                t.bytes()
            );
        }
        Ok(t)
    }

    /// `data` uploaded as an f32 tensor of `shape` (`data` must hold exactly its elements).
    pub fn upload(gpu: &Gpu, name: &str, data: &[f32], shape: &[usize]) -> Result<GpuTensor> {
        GpuTensor::upload_as(gpu, name, data, shape, DType::F32)
    }

    /// `data` uploaded as a tensor of `shape` stored as `dtype` (f16: rounded to nearest).
    pub fn upload_as(
        gpu: &Gpu,
        name: &str,
        data: &[f32],
        shape: &[usize],
        dtype: DType,
    ) -> Result<GpuTensor> {
        let len: usize = shape.iter().product();
        if data.len() != len {
            bail!("{name}: {} values for shape {shape:?}", data.len());
        }
        let buffer = match dtype {
            DType::F32 => gpu.upload(name, data)?,
            DType::F16 => gpu.upload_f16(name, data)?,
        };
        GpuTensor::new(buffer, shape, dtype)
    }

    /// A zeroed f32 storage tensor of `shape`, `bytes` long (at least the shape's bytes: the
    /// caller's checked size of the buffer).
    pub fn storage(gpu: &Gpu, name: &str, shape: &[usize], bytes: u64) -> Result<GpuTensor> {
        GpuTensor::new(gpu.storage(name, bytes)?, shape, DType::F32)
    }

    /// Elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Bytes the shape needs.
    pub fn bytes(&self) -> usize {
        self.len() * self.dtype.size()
    }

    /// Size of the last dimension (1 for a scalar).
    pub fn cols(&self) -> usize {
        self.shape.last().copied().unwrap_or(1)
    }

    /// Product of every dimension but the last: the rows of the tensor as a matrix.
    pub fn rows(&self) -> usize {
        self.shape[..self.shape.len().saturating_sub(1)]
            .iter()
            .product()
    }

    /// An error unless the tensor is `shape`.
    pub fn expect_shape(&self, what: &str, shape: &[usize]) -> Result<()> {
        if self.shape != shape {
            bail!("{what}: shape {:?}, expected {shape:?}", self.shape);
        }
        Ok(())
    }

    /// Panics (naming `what`) unless the tensor is `shape`: for ops whose `record` returns a
    /// dispatch, where a wrong shape is a bug in the caller's plan.
    pub fn assert_shape(&self, what: &str, shape: &[usize]) {
        self.expect_shape(what, shape)
            .unwrap_or_else(|e| panic!("{e:#}"))
    }
}

/// `y = x · weightᵀ + bias` (a projection; weight [out, in], bias \[out\]), or LayerNorm's scale
/// and shift (weight and bias \[d\]): a weight and its bias, named as in the checkpoint.
#[derive(Debug)]
pub struct Affine {
    pub weight: GpuTensor,
    pub bias: GpuTensor,
}
