//! The robot-side library API: a model loaded once, camera frames in, maps out.
//!
//! ```no_run
//! # use std::path::Path;
//! # use travpro_core::{Engine, EngineOptions, Frame, Maps, PixelFormat};
//! # fn plan(_: Maps) {}
//! # fn main() -> anyhow::Result<()> {
//! # let weights = travpro_core::model::StudentWeights::read_packed(Path::new("travpro.safetensors"))?;
//! # let (pixels, width, height, stride) = (&[0u8; 3][..], 1, 1, 3);
//! # let camera: Vec<Frame> = Vec::new();
//! let mut engine = Engine::new(&weights, EngineOptions::default())?;
//! let site = engine.load_site(Path::new("site.safetensors"))?;
//! engine.set_site(Some(site))?;                       // d′ from now on; no reload
//! let maps = engine.infer(&Frame { pixels, width, height, stride, format: PixelFormat::Bgr8 })?;
//! // streaming: frame i + 1 is uploaded and submitted before frame i is read back
//! for frame in camera { if let Some(maps) = engine.push(&frame)? { plan(maps) } }
//! let last = engine.flush()?;
//! # Ok(())
//! # }
//! ```
//!
//! Frames of any size, stride and channel order are unpacked, resized and normalised on the GPU
//! (`ops::frame`), in the same submit as the model: the CPU copies the pixels once into wgpu's
//! staging memory and does nothing else. GPU buffers are allocated on first use of each slot (and
//! when a bigger frame arrives), never per frame.
//!
//! Double buffering: [`Engine::push`] has two slots (two sets of activation, staging and readback
//! buffers). It submits the new frame into the free slot, then waits for the older one and returns
//! its maps, so the upload and submit of frame i + 1 overlap the GPU work of frame i and the
//! steady-state period is the GPU time. The price is one frame of latency in the returned maps
//! (and the memory of a second plan). [`Engine::infer`] / [`Engine::infer_batch`] use a third,
//! synchronous slot and may be mixed with `push`.

use crate::gpu::Gpu;
use crate::model::student::Pending;
use crate::model::{Maps, Precision, PrecisionChoice, Site, Student, StudentWeights};
use crate::ops::frame::Frame;
use anyhow::{anyhow, Result};
use std::collections::VecDeque;
use std::path::Path;
use std::sync::Arc;

/// A loaded site adapter, by the order of [`Engine::load_site`] calls.
pub type SiteId = usize;

#[derive(Clone, Debug)]
pub struct EngineOptions {
    /// Also read back φ [grid_h, grid_w, C′] for every frame.
    pub want_features: bool,
    /// GEMM precision: f32 (the default, what `travpro score` computes), f16, or auto (f16
    /// where the adapter has SHADER_F16). The C API reads `TRAVPRO_PRECISION`.
    pub precision: PrecisionChoice,
    /// Run the student at this input size instead of the model's own (`--input-size`; the C API
    /// reads `TRAVPRO_INPUT_SIZE`): same grid, other resolution.
    pub input_size: Option<crate::model::InputSize>,
    /// The adapter, by its number in `travpro info` under the same WGPU_BACKEND
    /// ([`crate::gpu::list_adapters`]); `None`: the environment's choice (WGPU_ADAPTER_NAME,
    /// WGPU_POWER_PREF). The C API reads `TRAVPRO_GPU`.
    pub gpu: Option<usize>,
}

impl Default for EngineOptions {
    fn default() -> EngineOptions {
        EngineOptions {
            want_features: false,
            precision: PrecisionChoice::Fixed(Precision::F32),
            input_size: None,
            gpu: None,
        }
    }
}

const STREAM_SLOTS: usize = 2;
const SYNC_SLOT: usize = STREAM_SLOTS;

pub struct Engine {
    student: Student,
    options: EngineOptions,
    sites: Vec<Site>,
    active: Option<SiteId>,
    /// stream frames submitted, oldest first (at most one between calls)
    in_flight: VecDeque<Pending>,
    next_slot: usize,
}

impl Engine {
    /// Opens adapter `options.gpu`, or the one the environment selects (WGPU_BACKEND,
    /// WGPU_ADAPTER_NAME, WGPU_POWER_PREF), and uploads the model.
    pub fn new(weights: &StudentWeights, options: EngineOptions) -> Result<Engine> {
        let gpu = match options.gpu {
            Some(i) => Gpu::new_on(Some(i))?,
            None => Gpu::new()?,
        };
        Engine::with_gpu(gpu, weights, options)
    }

    pub fn with_gpu(
        gpu: Arc<Gpu>,
        weights: &StudentWeights,
        options: EngineOptions,
    ) -> Result<Engine> {
        let resized;
        let weights = match options.input_size {
            Some(size) => {
                let mut w = weights.clone();
                size.apply(&mut w)?;
                resized = w;
                &resized
            }
            None => weights,
        };
        let student =
            Student::with_precision(gpu.clone(), weights, options.precision.resolve(&gpu))?;
        Ok(Engine::from_student(student, options))
    }

    /// An engine around a student already on its GPU (the `travpro` crate's commands build
    /// theirs through `pipeline::command::ModelSource::engine`); `options.precision` and `options.input_size`
    /// were the student's to apply and are not looked at again.
    pub fn from_student(student: Student, options: EngineOptions) -> Engine {
        Engine {
            student,
            options,
            sites: Vec::new(),
            active: None,
            in_flight: VecDeque::new(),
            next_slot: 0,
        }
    }

    /// A packed model file, or the embedded demo model for `None`.
    pub fn from_file(path: Option<&Path>, options: EngineOptions) -> Result<Engine> {
        let weights = match path {
            Some(p) => StudentWeights::read_packed(p)?,
            None => StudentWeights::parse_packed(crate::DEMO_MODEL, "embedded demo model")?,
        };
        Engine::new(&weights, options)
    }

    pub fn student(&self) -> &Student {
        &self.student
    }

    /// The student itself, for passes the engine has no method for (the `travpro` crate's
    /// `eval`/`adapt` driver); the active site stays as [`Engine::set_site`] left it.
    pub fn student_mut(&mut self) -> &mut Student {
        &mut self.student
    }

    /// The model's input size (width, height): frames of another size are resized on the GPU.
    pub fn input_size(&self) -> (u32, u32) {
        let h = &self.student.config.heads;
        (h.image_w as u32, h.image_h as u32)
    }

    /// The output grid (rows, columns).
    pub fn grid(&self) -> (usize, usize) {
        let h = &self.student.config.heads;
        (h.grid_h, h.grid_w)
    }

    /// Why the GPU device was lost, once it is: from then on every call fails with
    /// [`crate::gpu::DeviceLost`] and the engine must be rebuilt (on a new [`Gpu`]).
    pub fn device_lost(&self) -> Option<String> {
        self.student.device_lost()
    }

    /// One frame, synchronously: π, d (d′ with a site) and optionally φ.
    pub fn infer(&mut self, frame: &Frame) -> Result<Maps> {
        let mut maps = self.infer_batch(std::slice::from_ref(frame))?;
        maps.pop().ok_or_else(|| anyhow!("no maps came back"))
    }

    /// Several frames (any mix of sizes and formats), one submit per chunk of
    /// [`Student::max_batch`] frames.
    pub fn infer_batch(&mut self, frames: &[Frame]) -> Result<Vec<Maps>> {
        self.infer_batch_with(frames, self.options.want_features)
    }

    /// As [`Engine::infer_batch`], reading φ back (`Maps::features`) when `want`,
    /// whatever [`EngineOptions::want_features`] says (the Python `Engine.features`).
    /// Blocking: native only; a browser awaits [`Engine::infer_batch_async`].
    pub fn infer_batch_with(&mut self, frames: &[Frame], want: bool) -> Result<Vec<Maps>> {
        crate::gpu::wait(self.infer_batch_async(frames, want))?
    }

    /// The one implementation of [`Engine::infer_batch_with`]: each chunk submitted, then its
    /// read-back awaited (natively the device is driven to it; in a browser the event loop).
    pub async fn infer_batch_async(
        &mut self,
        frames: &[Frame<'_>],
        want: bool,
    ) -> Result<Vec<Maps>> {
        let mut out = Vec::with_capacity(frames.len());
        for chunk in frames.chunks(self.student.max_batch()) {
            let p = self.student.submit_frames(SYNC_SLOT, chunk, want)?;
            out.extend(self.student.finish_async(p).await?);
        }
        Ok(out)
    }

    /// Streaming: submits `frame` and returns the maps of the frame pushed before it (`None` for
    /// the first). Frame i + 1 is on the GPU queue before frame i is read back.
    pub fn push(&mut self, frame: &Frame) -> Result<Option<Maps>> {
        let slot = self.next_slot;
        let p = self.student.submit_frames(
            slot,
            std::slice::from_ref(frame),
            self.options.want_features,
        )?;
        self.next_slot = (slot + 1) % STREAM_SLOTS;
        self.in_flight.push_back(p);
        if self.in_flight.len() < STREAM_SLOTS {
            return Ok(None);
        }
        self.finish_oldest()
    }

    /// The maps of the last pushed frame, if one is still in flight.
    pub fn flush(&mut self) -> Result<Option<Maps>> {
        self.finish_oldest()
    }

    /// Stream frames submitted and not yet returned (0 or 1 between calls).
    pub fn in_flight(&self) -> usize {
        self.in_flight.len()
    }

    fn finish_oldest(&mut self) -> Result<Option<Maps>> {
        match self.in_flight.pop_front() {
            Some(p) => Ok(self.student.finish(p)?.pop()),
            None => Ok(None),
        }
    }

    /// Reads a site adapter file (checked against the model's C′) and keeps it; activating it
    /// later is a 1 KiB buffer write.
    pub fn load_site(&mut self, path: &Path) -> Result<SiteId> {
        let site = Site::read(path, self.student.config.heads.channels)?;
        Ok(self.add_site(site))
    }

    /// As [`Engine::load_site`] from a site file's bytes (`what` names them in errors).
    pub fn load_site_bytes(&mut self, bytes: &[u8], what: &str) -> Result<SiteId> {
        let site = Site::from_bytes(bytes, what, self.student.config.heads.channels)?;
        Ok(self.add_site(site))
    }

    /// Keeps a site already in memory (read by the caller, or just fit by
    /// the `travpro` crate's `pipeline::adapt`); [`Engine::set_site`] activates it.
    pub fn add_site(&mut self, site: Site) -> SiteId {
        self.sites.push(site);
        self.sites.len() - 1
    }

    /// A loaded site.
    pub fn site_data(&self, id: SiteId) -> Option<&Site> {
        self.sites.get(id)
    }

    /// Activates a loaded site (d′ = d + wᵀφ + b) or none, for every frame submitted after this
    /// call (a frame already in flight keeps the adapter it was submitted with). No model reload,
    /// no pipeline rebuild.
    pub fn set_site(&mut self, id: Option<SiteId>) -> Result<()> {
        let site = match id {
            Some(i) => Some(self.sites.get(i).ok_or_else(|| {
                anyhow!("site {i} was never loaded ({} loaded)", self.sites.len())
            })?),
            None => None,
        };
        self.student.set_site(site)?;
        self.active = id;
        Ok(())
    }

    pub fn site(&self) -> Option<SiteId> {
        self.active
    }
}
