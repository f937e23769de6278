//! Camera frames to model input on the GPU: unpack 8-bit RGB8/BGR8/RGBA8 pixels with a row
//! stride, resize like PIL's antialiased BILINEAR when the size differs, normalise with the
//! ImageNet mean and std into CHW floats. Kernel: `shaders/frame.wgsl`.

use super::{grid_1d, Access, Dispatch, Kernel, KernelSource};
use crate::gpu::Gpu;
use anyhow::{bail, Result};

const SRC: &str = include_str!("../../shaders/frame.wgsl");

pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// The largest frame side accepted.
pub const MAX_SIDE: u32 = 16384;

/// How a frame's pixels are laid out in memory (8 bits per channel).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PixelFormat {
    Rgb8,
    Bgr8,
    /// alpha is ignored
    Rgba8,
}

impl PixelFormat {
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Rgb8 | PixelFormat::Bgr8 => 3,
            PixelFormat::Rgba8 => 4,
        }
    }

    /// The kernel's (and the C API's) code: 0 RGB8, 1 BGR8, 2 RGBA8.
    pub fn code(self) -> u32 {
        match self {
            PixelFormat::Rgb8 => 0,
            PixelFormat::Bgr8 => 1,
            PixelFormat::Rgba8 => 2,
        }
    }

    pub fn from_code(code: u32) -> Option<PixelFormat> {
        match code {
            0 => Some(PixelFormat::Rgb8),
            1 => Some(PixelFormat::Bgr8),
            2 => Some(PixelFormat::Rgba8),
            _ => None,
        }
    }
}

/// Borrowed 8-bit pixels: `height` rows of `width` pixels, each row starting `stride` bytes after
/// the previous one (`stride ≥ width · bytes_per_pixel`; camera buffers are often padded).
#[derive(Clone, Copy, Debug)]
pub struct Frame<'a> {
    pub pixels: &'a [u8],
    pub width: u32,
    pub height: u32,
    pub stride: u32,
    pub format: PixelFormat,
}

impl<'a> Frame<'a> {
    /// Tightly packed RGB8 pixels (`stride = 3 · width`).
    pub fn rgb(pixels: &'a [u8], width: u32, height: u32) -> Frame<'a> {
        Frame {
            pixels,
            width,
            height,
            stride: width.saturating_mul(3),
            format: PixelFormat::Rgb8,
        }
    }

    /// The bytes the frame spans: every row's stride but the last row's, which ends at its pixels.
    pub fn span(&self) -> usize {
        if self.height == 0 {
            return 0;
        }
        (self.height as usize - 1) * self.stride as usize
            + self.width as usize * self.format.bytes_per_pixel()
    }

    /// Checks the sizes against the pixel buffer.
    pub fn validate(&self) -> Result<()> {
        if self.width == 0 || self.height == 0 {
            bail!("frame is {}×{}: no pixels", self.width, self.height);
        }
        if self.width > MAX_SIDE || self.height > MAX_SIDE {
            bail!(
                "frame is {}×{}: at most {MAX_SIDE} pixels a side",
                self.width,
                self.height
            );
        }
        let row = self.width as usize * self.format.bytes_per_pixel();
        if (self.stride as usize) < row {
            bail!(
                "frame stride {} is less than a row of {} {:?} pixels ({row} bytes)",
                self.stride,
                self.width,
                self.format
            );
        }
        if self.pixels.len() < self.span() {
            bail!(
                "frame of {}×{} {:?} with stride {} needs {} bytes, the buffer has {}",
                self.width,
                self.height,
                self.format,
                self.stride,
                self.span(),
                self.pixels.len()
            );
        }
        Ok(())
    }
}

crate::uniform! {
    pub struct Params {
        pub src_w: u32,
        pub src_h: u32,
        pub stride: u32,
        pub format: u32,
        pub src_offset: u32,
        pub dst_w: u32,
        pub dst_h: u32,
        pub dst_offset: u32,
    }
}

impl Params {
    /// The frame at byte `src_offset` of the staging buffer into image `dst_offset` (floats).
    pub fn new(
        f: &Frame,
        src_offset: usize,
        dst_w: usize,
        dst_h: usize,
        dst_offset: usize,
    ) -> Params {
        Params {
            src_w: f.width,
            src_h: f.height,
            stride: f.stride,
            format: f.format.code(),
            src_offset: src_offset as u32,
            dst_w: dst_w as u32,
            dst_h: dst_h as u32,
            dst_offset: dst_offset as u32,
        }
    }
}

pub fn source() -> KernelSource {
    KernelSource::new::<Params>("frame", SRC, "main", &[Access::Read, Access::ReadWrite])
}

pub struct FrameOp {
    kernel: Kernel,
}

impl FrameOp {
    pub fn new(gpu: &Gpu) -> Result<FrameOp> {
        Ok(FrameOp {
            kernel: source().compile(gpu)?,
        })
    }

    /// `src` (packed bytes) → `dst` (normalized CHW floats at `dst_w`×`dst_h`). The frame itself
    /// is set per launch with [`Dispatch::write_params`].
    pub fn record(
        &self,
        gpu: &Gpu,
        params: &Params,
        src: &wgpu::Buffer,
        dst: &wgpu::Buffer,
    ) -> Dispatch {
        let grid = grid_1d(params.dst_w as usize * params.dst_h as usize, 64);
        self.kernel.dispatch(gpu, params, &[src, dst], grid)
    }
}

/// The frame's bytes copied into a staging area, padded with zeros to a multiple of 4.
pub fn pack(f: &Frame, out: &mut [u8]) {
    let n = f.span();
    out[..n].copy_from_slice(&f.pixels[..n]);
    out[n..].fill(0);
}

/// Bytes a frame takes in a staging buffer (its span rounded up to 4).
pub fn staged_len(f: &Frame) -> usize {
    f.span().div_ceil(4) * 4
}

/// PIL's window `[lo, hi)` and normalised weights for output `i` of `n_out` over `n_in`.
fn weights(i: usize, n_in: usize, n_out: usize) -> (usize, Vec<f64>) {
    let scale = n_in as f64 / n_out as f64;
    let fscale = scale.max(1.0);
    let center = (i as f64 + 0.5) * scale;
    let lo = ((center - fscale + 0.5).floor() as i64).max(0) as usize;
    let hi = ((center + fscale + 0.5).floor() as i64).min(n_in as i64) as usize;
    let w: Vec<f64> = (lo..hi)
        .map(|x| (1.0 - ((x as f64 - center + 0.5) / fscale).abs()).max(0.0))
        .collect();
    let s: f64 = w.iter().sum();
    (lo, w.into_iter().map(|v| v / s).collect())
}

/// CPU reference: the frame resized (in f64, no rounding between passes) and normalised.
pub fn cpu(f: &Frame, dst_w: u32, dst_h: u32) -> Vec<f32> {
    let (w, h) = (f.width as usize, f.height as usize);
    let (dst_w, dst_h) = (dst_w as usize, dst_h as usize);
    let bpp = f.format.bytes_per_pixel();
    let px = |x: usize, y: usize, c: usize| -> f64 {
        let c = if f.format == PixelFormat::Bgr8 {
            2 - c
        } else {
            c
        };
        f.pixels[y * f.stride as usize + x * bpp + c] as f64
    };
    let plane = dst_w * dst_h;
    let mut out = vec![0f32; 3 * plane];
    let cols: Vec<_> = (0..dst_w).map(|i| weights(i, w, dst_w)).collect();
    for oy in 0..dst_h {
        let (ylo, wy) = weights(oy, h, dst_h);
        for (ox, (xlo, wx)) in cols.iter().enumerate() {
            for c in 0..3 {
                let v = if w == dst_w && h == dst_h {
                    px(ox, oy, c)
                } else {
                    let mut acc = 0f64;
                    for (j, a) in wy.iter().enumerate() {
                        for (i, b) in wx.iter().enumerate() {
                            acc += a * b * px(xlo + i, ylo + j, c);
                        }
                    }
                    acc
                };
                out[c * plane + oy * dst_w + ox] =
                    ((v / 255.0 - IMAGENET_MEAN[c] as f64) / IMAGENET_STD[c] as f64) as f32;
            }
        }
    }
    out
}

/// One frame through the kernel (tests and one-off use; allocates its buffers).
pub fn run_once(gpu: &Gpu, f: &Frame, dst_w: u32, dst_h: u32) -> Result<Vec<f32>> {
    f.validate()?;
    let (dst_w, dst_h) = (dst_w as usize, dst_h as usize);
    let op = FrameOp::new(gpu)?;
    let mut staged = vec![0u8; staged_len(f)];
    pack(f, &mut staged);
    let src = gpu.storage("frame.src", staged.len() as u64)?;
    gpu.queue.write_buffer(&src, 0, &staged);
    let dst = gpu.storage("frame.dst", (3 * dst_w * dst_h * 4) as u64)?;
    let d = op.record(gpu, &Params::new(f, 0, dst_w, dst_h, 0), &src, &dst);
    super::run(gpu, &[d]);
    gpu.download(&dst, 3 * dst_w * dst_h)
}
