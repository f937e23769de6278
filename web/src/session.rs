//! The web Engine's logic, target-independent: what `engine.score`, `engine.overlay` and
//! `engine.setSite` do, on the same core Engine `travpro score` uses.

use anyhow::{anyhow, bail, Result};
use std::sync::Arc;
use travpro_core::gpu::Gpu;
use travpro_core::model::{PrecisionChoice, StudentWeights};
use travpro_core::overlay::{overlay_with, OverlayOptions, Scale};
use travpro_core::{Engine, EngineOptions, Frame, Maps, PixelFormat};

/// A model on a GPU with at most one active site.
pub struct Session {
    engine: Engine,
    adapter: String,
}

/// `rgba` holds a `width` × `height` RGBA8 frame (as `ImageData.data` does), row-major, no padding.
pub fn check_rgba(len: usize, width: u32, height: u32) -> Result<()> {
    let want = 4 * width as u64 * height as u64;
    if len as u64 != want {
        bail!(
            "rgba has {len} bytes, but a {width}×{height} RGBA frame has 4·{width}·{height} = {want}"
        );
    }
    Ok(())
}

impl Session {
    /// The packed model `model` (a `travpro convert` file's bytes; `None`: the embedded demo
    /// model) on `gpu` at `precision` ("f32", "f16" or "auto").
    pub fn new(gpu: Arc<Gpu>, model: Option<&[u8]>, precision: &str) -> Result<Session> {
        let precision = PrecisionChoice::parse(precision)?;
        let weights = match model {
            Some(bytes) => StudentWeights::parse_packed(bytes, "the model bytes")?,
            None => StudentWeights::parse_packed(travpro_core::DEMO_MODEL, "embedded demo model")?,
        };
        let adapter = gpu.info.name.clone();
        let options = EngineOptions {
            precision,
            ..EngineOptions::default()
        };
        let engine = Engine::with_gpu(gpu, &weights, options)?;
        Ok(Session { engine, adapter })
    }

    /// The adapter's name.
    pub fn adapter(&self) -> &str {
        &self.adapter
    }

    /// The output grid (rows, columns).
    pub fn grid(&self) -> (usize, usize) {
        self.engine.grid()
    }

    /// The engine underneath (the GPU, its kernels).
    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    /// π and d (d′ with a site) of one RGBA frame of any size (alpha ignored), resized and
    /// normalised on the GPU as `travpro score` does.
    pub async fn score(&mut self, rgba: &[u8], width: u32, height: u32) -> Result<Maps> {
        check_rgba(rgba.len(), width, height)?;
        let frame = Frame {
            pixels: rgba,
            width,
            height,
            stride: 4 * width,
            format: PixelFormat::Rgba8,
        };
        frame.validate()?;
        let mut maps = self
            .engine
            .infer_batch_async(std::slice::from_ref(&frame), false)
            .await?;
        maps.pop().ok_or_else(|| anyhow!("no maps came back"))
    }

    /// The overlay of `score --save png` (per-image scale; the legend band below when `legend`)
    /// as RGBA8: (pixels, width, height).
    pub async fn overlay(
        &mut self,
        rgba: &[u8],
        width: u32,
        height: u32,
        legend: bool,
    ) -> Result<(Vec<u8>, u32, u32)> {
        let maps = self.score(rgba, width, height).await?;
        let rgb: Vec<u8> = rgba
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect();
        let img = image::RgbImage::from_raw(width, height, rgb)
            .ok_or_else(|| anyhow!("frame of {width}×{height} has the wrong size"))?;
        let opts = OverlayOptions {
            scale: Scale::PerImage,
            legend,
        };
        let out = overlay_with(&img, &maps, &opts);
        let (w, h) = out.dimensions();
        let rgba = out.pixels().flat_map(|p| [p[0], p[1], p[2], 255]).collect();
        Ok((rgba, w, h))
    }

    /// Activates the site adapter in `bytes` (a site file: d′ = d + wᵀφ + b), checked against
    /// the model; a bad file leaves the active site as it was.
    pub fn set_site(&mut self, bytes: &[u8]) -> Result<()> {
        let id = self.engine.load_site_bytes(bytes, "the site bytes")?;
        self.engine.set_site(Some(id))
    }

    /// Back to the model's own d.
    pub fn clear_site(&mut self) -> Result<()> {
        self.engine.set_site(None)
    }
}
