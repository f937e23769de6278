//! The student on the GPU: DINOv3 ViT (LoRA merged) → adaptive pooling to the output grid →
//! φ = GELU(proj) → π = σ(nonground·φ), d = preference·φ (+ the site residual).
//!
//! Weights are uploaded once, one struct per block of the model (`blocks`: `Embeddings`,
//! `Block` with its `Attention` and `Mlp`, each projection an `Affine`, every buffer a
//! `GpuTensor` that carries its shape). For each batch size a `Plan` (activation tensors,
//! bind groups, the recorded dispatch list: `plan`'s `record_embed`, `record_block` per layer,
//! `record_heads`) is built once and replayed: one submit per batch. `kernels` compiles the ops.

mod blocks;
mod kernels;
mod plan;

use super::config::ModelConfig;
use super::site::Site;
use super::weights::StudentWeights;
use crate::gpu::{DeviceLost, Gpu};
use crate::ops::frame::{self, Frame};
use crate::ops::linear::{Precision, Tile};
use crate::ops::{Cost, DType, Dispatch, Family};
use anyhow::{anyhow, bail, Result};
use blocks::{concat, Uploader, Weights};
use kernels::{AttentionKernel, GemmKernel, Kernels};
use plan::{Plan, Staging};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// The student's outputs for one image, at the output grid (row-major [grid_h, grid_w]).
#[derive(Clone, Debug, PartialEq)]
pub struct Maps {
    pub grid_h: usize,
    pub grid_w: usize,
    /// π, non-ground probability
    pub nonground: Vec<f32>,
    /// d (or d′ when a site is active)
    pub preference: Vec<f32>,
    /// φ [grid_h, grid_w, C′], when asked for
    pub features: Option<Vec<f32>>,
}

/// Which GEMM kernels the student runs.
#[derive(Clone, Copy, PartialEq, Eq, Debug, Default)]
pub enum GemmPath {
    /// `ops::linear`: register-blocked tiles on any adapter
    #[default]
    Portable,
    /// `ops::coop`: cooperative matrices (tensor cores), f16 weights; an error where the adapter
    /// offers no 16×16×16 f16→f32 configuration
    Coop,
    /// Coop where the adapter offers it and the precision is f16, else Portable
    Auto,
}

impl std::str::FromStr for GemmPath {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<GemmPath> {
        match s.trim().to_ascii_lowercase().as_str() {
            "portable" => Ok(GemmPath::Portable),
            "coop" => Ok(GemmPath::Coop),
            "auto" => Ok(GemmPath::Auto),
            _ => bail!("unknown GEMM path {s:?}: expected portable, coop or auto"),
        }
    }
}

/// How the student is built: GEMM precision, GEMM kernels and (portable) tile.
#[derive(Clone, Copy, Debug, Default)]
pub struct StudentOptions {
    pub precision: Precision,
    pub gemm: GemmPath,
    pub tile: Tile,
}

/// A batch submitted with [`Student::submit_frames`] whose maps are not read back yet.
#[derive(Debug)]
#[must_use = "a submitted batch must be finished to read its maps and free its slot"]
pub struct Pending {
    key: (usize, usize),
    want_features: bool,
    /// the submit that copies this batch's maps out: reading them back waits for it alone
    submission: wgpu::SubmissionIndex,
    /// in a browser, the submit's error scopes, known only once the event loop has run:
    /// awaited with the read-back (natively they were settled by the submit)
    #[cfg(target_arch = "wasm32")]
    scopes: crate::gpu::ScopeErrors,
}

impl Pending {
    pub fn batch(&self) -> usize {
        self.key.0
    }
}

pub struct Student {
    gpu: Arc<Gpu>,
    pub config: ModelConfig,
    precision: Precision,
    kernels: Kernels,
    w: Weights,
    head_rows: (Vec<f32>, [f32; 2]),
    /// by (batch size, slot): slots let one batch be in flight while the next is uploaded
    plans: HashMap<(usize, usize), Plan>,
    /// seconds spent compiling the kernels in [`Student::new`]
    compile_s: f64,
    /// bytes of the weight buffers
    weight_bytes: u64,
    /// unified memory: batches staged through the mapped buffer, and how many of them had to
    /// wait on the queue for the mapping (see [`Student::unified_uploads`])
    mapped_uploads: usize,
    queue_waits: usize,
    /// submits so far, and the one (1-based) that fails on purpose: the test-only failure hook
    /// `TRAVPRO_TEST_FAIL_SUBMIT=N` (a GPU error mid-run, as a validation error would give)
    submits: usize,
    fail_submit: Option<usize>,
    /// the submit (1-based) before which the device is destroyed: the test-only device-loss
    /// hook `TRAVPRO_TEST_LOSE_DEVICE=N`
    lose_device: Option<usize>,
}

impl Student {
    /// Uploads the weights and compiles the kernels (f32 GEMMs).
    pub fn new(gpu: Arc<Gpu>, weights: &StudentWeights) -> Result<Student> {
        Student::with_precision(gpu, weights, Precision::F32)
    }

    /// As [`Student::new`], with the GEMM weights (qkv, o, up/gate_up, down, patch embedding,
    /// proj) stored and multiplied at `precision`; everything else stays f32. F16 on an adapter
    /// without `SHADER_F16` is an error ([`Precision::auto`] falls back to F32).
    pub fn with_precision(
        gpu: Arc<Gpu>,
        weights: &StudentWeights,
        precision: Precision,
    ) -> Result<Student> {
        let options = StudentOptions {
            precision,
            ..Default::default()
        };
        Student::with_options(gpu, weights, options)
    }

    /// As [`Student::new`], built as `options` says. The cooperative-matrix GEMM reads f16
    /// weights: [`GemmPath::Coop`] needs [`Precision::F16`].
    pub fn with_options(
        gpu: Arc<Gpu>,
        weights: &StudentWeights,
        options: StudentOptions,
    ) -> Result<Student> {
        let precision = options.precision;
        let coop = match options.gemm {
            GemmPath::Portable => false,
            GemmPath::Auto => precision == Precision::F16 && gpu.coop_matrix(),
            GemmPath::Coop => {
                if precision != Precision::F16 {
                    bail!("the cooperative-matrix GEMM reads f16 weights: use precision f16");
                }
                true
            }
        };
        weights.validate_shapes()?;
        let c = weights.config.clone();
        // every buffer sized on the CPU first: a model that cannot fit is refused before upload
        crate::model::sizes::check_fits(
            &c,
            DType::from(precision).size() as u64,
            gpu.max_binding(),
        )?;
        let bytes_before = gpu.buffer_bytes();
        let t = web_time::Instant::now();
        let kernels = Kernels::new(&gpu, &c, options, coop)?;
        let compile_s = t.elapsed().as_secs_f64();
        let uploader = Uploader {
            gpu: &gpu,
            weights,
            gemm: precision.into(),
        };
        let w = uploader.weights(&c)?;
        let head_rows = (
            concat(&[
                &weights.get("nonground.weight").data,
                &weights.get("preference.weight").data,
            ]),
            [
                weights.get("nonground.bias").data[0],
                weights.get("preference.bias").data[0],
            ],
        );
        let env = |name: &str| std::env::var(name).ok().and_then(|v| v.parse().ok());
        let mut s = Student {
            gpu,
            config: c,
            precision,
            kernels,
            w,
            head_rows,
            plans: HashMap::new(),
            compile_s,
            weight_bytes: 0,
            mapped_uploads: 0,
            queue_waits: 0,
            submits: 0,
            fail_submit: env("TRAVPRO_TEST_FAIL_SUBMIT"),
            lose_device: env("TRAVPRO_TEST_LOSE_DEVICE"),
        };
        s.weight_bytes = s.gpu.buffer_bytes() - bytes_before;
        s.set_site(None)?;
        if let Err(e) = s.gpu.save_pipeline_cache() {
            eprintln!("travpro: warning: {e:#}");
        }
        Ok(s)
    }

    pub fn gpu(&self) -> &Arc<Gpu> {
        &self.gpu
    }

    /// Which GEMM (and attention) kernels run: `portable (tile …)`, or `coop` with
    /// `+ coop attention` where the attention runs on cooperative matrices too.
    pub fn gemm_path(&self) -> String {
        let gemm = match &self.kernels.linear {
            GemmKernel::Portable(l) => format!("portable ({:?} tiles)", l.tile()),
            GemmKernel::Coop(_) => "coop".into(),
        };
        match self.kernels.attention {
            AttentionKernel::Coop(_) => format!("{gemm} + coop attention"),
            AttentionKernel::Portable(_) => gemm,
        }
    }

    /// The GEMMs' precision.
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// Activates a site adapter (`Some`) or none: d′ = d + residual(φ). No reload, no rebuild.
    pub fn set_site(&mut self, site: Option<&Site>) -> Result<()> {
        let cp = self.config.heads.channels;
        let mut w = self.head_rows.0.clone();
        let mut b = vec![self.head_rows.1[0], self.head_rows.1[1], 0.0, 0.0];
        match site {
            Some(s) => {
                if s.weight.len() != cp {
                    bail!(
                        "site adapter has C′ = {}, the model has C′ = {cp}",
                        s.weight.len()
                    );
                }
                w.extend_from_slice(&s.weight);
                b[2] = s.bias;
            }
            None => w.extend(std::iter::repeat_n(0.0, cp)),
        }
        self.gpu.queue.write_buffer(
            &self.w.heads.heads.weight.buffer,
            0,
            bytemuck::cast_slice(&w),
        );
        self.gpu
            .queue
            .write_buffer(&self.w.heads.heads.bias.buffer, 0, bytemuck::cast_slice(&b));
        Ok(())
    }

    /// Bytes per image of the largest activation buffer (each must fit one storage binding).
    fn largest_per_image(&self) -> u64 {
        // checked in Student::new (check_fits): a batch of one's sizes do not overflow
        crate::model::sizes::plan_sizes(&self.config, 1, 4)
            .map(|s| s.largest_activation())
            .unwrap_or(u64::MAX)
            .max(1)
    }

    /// The largest batch whose activations fit this adapter's storage-binding limit.
    pub fn max_batch(&self) -> usize {
        (self.gpu.max_binding() / self.largest_per_image()).max(1) as usize
    }

    /// Input floats per image: normalized CHW at the model's input size.
    pub fn input_len(&self) -> usize {
        let h = &self.config.heads;
        self.config.backbone.num_channels * h.image_h * h.image_w
    }

    fn ensure_plan(&mut self, key: (usize, usize)) -> Result<()> {
        if self.plans.contains_key(&key) {
            return Ok(());
        }
        let batch = key.0;
        let oom = self
            .gpu
            .device
            .push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let plan = self.build_plan(batch);
        if let Some(e) = crate::gpu::settled(oom.pop()) {
            bail!(
                "GPU out of memory allocating the activations of a batch of {batch}: {e}; try --batch {}",
                (batch / 2).max(1)
            );
        }
        self.plans.insert(key, plan?);
        if let Err(e) = self.gpu.save_pipeline_cache() {
            eprintln!("travpro: warning: {e:#}");
        }
        Ok(())
    }

    /// Runs a batch. `images` holds `batch` normalized CHW images at the model's input size
    /// ([`Student::input_len`] floats each). One submit; blocks until the maps are read back.
    pub fn run(&mut self, images: &[f32], want_features: bool) -> Result<Vec<Maps>> {
        self.gpu.alive()?;
        let per = self.input_len();
        if images.is_empty() || !images.len().is_multiple_of(per) {
            bail!(
                "input holds {} floats, not a whole number of {per}-float images",
                images.len()
            );
        }
        let batch = images.len() / per;
        if batch > self.max_batch() {
            let mut out = Vec::with_capacity(batch);
            for chunk in images.chunks(self.max_batch() * per) {
                out.extend(self.run(chunk, want_features)?);
            }
            return Ok(out);
        }
        let key = (batch, 0);
        self.ensure_plan(key)?;
        let plan = &self.plans[&key];
        if plan.busy {
            bail!("slot 0 still holds a submitted batch of {batch}; finish it first");
        }
        self.gpu
            .queue
            .write_buffer(&plan.acts.image.buffer, 0, bytemuck::cast_slice(images));
        let pending = self
            .submit(key, want_features, false)
            .map_err(|e| self.lost_or(e))?;
        self.finish(pending)
    }

    /// Runs a batch of raw 8-bit frames (any size, stride and channel order): unpacked, resized
    /// and normalised on the GPU in the same submit as the model. Blocks until the maps are read.
    pub fn run_frames(&mut self, frames: &[Frame], want_features: bool) -> Result<Vec<Maps>> {
        let mut out = Vec::with_capacity(frames.len());
        let mut rest = frames;
        while !rest.is_empty() {
            let n = self.frames_per_submit(rest);
            let p = self.submit_frames(0, &rest[..n], want_features)?;
            out.extend(self.finish(p)?);
            rest = &rest[n..];
        }
        Ok(out)
    }

    /// How many of `frames` (at least one) one submit takes: at most [`Student::max_batch`], and
    /// no more pixels than one staging buffer (one storage binding) holds.
    pub fn frames_per_submit(&self, frames: &[Frame]) -> usize {
        let budget = self.max_frame_bytes();
        let mut bytes = 0usize;
        let mut n = 0;
        for f in frames.iter().take(self.max_batch()) {
            bytes += frame::staged_len(f);
            if n > 0 && bytes > budget {
                break;
            }
            n += 1;
        }
        n.max(1)
    }

    /// The most pixel bytes one submit may stage (a frame larger than this must be shrunk on
    /// the CPU first: the `travpro` crate's `pipeline::preprocess::shrink_for_gpu`).
    pub fn max_frame_bytes(&self) -> usize {
        (self.gpu.max_binding() as usize).saturating_sub(1 << 16)
    }

    /// Uploads `frames` (at most [`Student::max_batch`]) into slot `slot`'s buffers and submits
    /// them without waiting. A second slot can be submitted while the first is in flight; each
    /// slot holds one batch until [`Student::finish`] reads it. Buffers are allocated on a slot's
    /// first use and when a batch needs more staging bytes than before, never otherwise.
    pub fn submit_frames(
        &mut self,
        slot: usize,
        frames: &[Frame],
        want_features: bool,
    ) -> Result<Pending> {
        self.gpu.alive()?;
        self.stage_and_submit(slot, frames, want_features)
            .map_err(|e| self.lost_or(e))
    }

    /// A failure on a lost device is reported as [`DeviceLost`] (wgpu runs the device-lost
    /// callback on a poll), whatever error the loss caused first.
    fn lost_or(&self, e: anyhow::Error) -> anyhow::Error {
        let _ = self.gpu.device.poll(wgpu::PollType::Poll);
        match self.gpu.lost() {
            Some(why) if !crate::gpu::is_device_lost(&e) => {
                DeviceLost(format!("{why} ({e:#})")).into()
            }
            _ => e,
        }
    }

    fn stage_and_submit(
        &mut self,
        slot: usize,
        frames: &[Frame],
        want_features: bool,
    ) -> Result<Pending> {
        if frames.is_empty() {
            bail!("no frames to score");
        }
        if frames.len() > self.max_batch() {
            bail!(
                "{} frames in one submit; this adapter fits at most {}",
                frames.len(),
                self.max_batch()
            );
        }
        for (i, f) in frames.iter().enumerate() {
            f.validate().map_err(|e| anyhow!("frame {i}: {e:#}"))?;
        }
        let key = (frames.len(), slot);
        self.ensure_plan(key)?;
        if self.plans[&key].busy {
            bail!(
                "slot {slot} still holds a submitted batch of {}; finish it first",
                key.0
            );
        }
        let need: usize = frames.iter().map(frame::staged_len).sum();
        if need as u64 >= u32::MAX as u64 {
            bail!("frames of {need} bytes in one batch: at most 4 GiB");
        }
        self.ensure_staging(key, frames, need)?;
        if self.gpu.unified_memory {
            self.write_mapped(key, frames)?;
            self.mapped_uploads += 1;
        } else {
            self.write_queued(key, frames)?;
        }
        self.submit(key, want_features, true)
    }

    /// Slot `key`'s frame buffer (`need` bytes at least) and its frame launches, built on the
    /// slot's first frames and rebuilt only when a batch needs more bytes.
    fn ensure_staging(&mut self, key: (usize, usize), frames: &[Frame], need: usize) -> Result<()> {
        let (g, per) = (self.gpu.clone(), self.input_len());
        let (w, h) = (self.config.heads.image_w, self.config.heads.image_h);
        let plan = self.plans.get_mut(&key).expect("plan was built");
        if plan.staging.as_ref().is_some_and(|s| s.bytes >= need) {
            return Ok(());
        }
        let bytes = need.div_ceil(1 << 16) << 16;
        let buf = if g.unified_memory {
            g.mapped_storage("frames", bytes as u64)?
        } else {
            g.storage("frames", bytes as u64)?
        };
        let dispatches = (0..key.0)
            .map(|i| {
                let p = frame::Params::new(&frames[i], 0, w, h, i * per);
                let cost = Cost::pass(per, 20.0);
                self.kernels
                    .frame
                    .record(&g, &p, &buf, &plan.acts.image.buffer)
                    .tagged(Family::Preprocess, cost)
            })
            .collect();
        plan.staging = Some(Staging {
            buf,
            bytes,
            dispatches,
            mapped: Arc::new(AtomicBool::new(g.unified_memory)),
            map_requested: false,
        });
        Ok(())
    }

    /// Unified memory: writes `frames` into slot `key`'s mapped frame buffer (waiting for the
    /// mapping if it is not done yet) and unmaps it.
    fn write_mapped(&mut self, key: (usize, usize), frames: &[Frame]) -> Result<()> {
        let (g, per) = (self.gpu.clone(), self.input_len());
        let (w, h) = (self.config.heads.image_w, self.config.heads.image_h);
        let plan = self.plans.get_mut(&key).expect("plan was built");
        let st = plan.staging.as_mut().expect("staging was built");
        // mapped again by `finish` right after its readback, so this is normally set; if
        // not (the slot was never finished since), a non-blocking poll, then a wait
        if !st.mapped.load(Ordering::Acquire) {
            if !st.map_requested {
                map_for_writing(st);
                st.map_requested = true;
            }
            g.device
                .poll(wgpu::PollType::Poll)
                .map_err(|e| anyhow!("GPU poll failed: {e}"))?;
            if !st.mapped.load(Ordering::Acquire) {
                self.queue_waits += 1;
                g.device
                    .poll(wgpu::PollType::wait_indefinitely())
                    .map_err(|e| anyhow!("GPU poll failed: {e}"))?;
            }
        }
        st.map_requested = false;
        let st = plan.staging.as_ref().expect("staging was built");
        if !st.mapped.load(Ordering::Acquire) {
            bail!("mapping the frame buffer for writing failed");
        }
        let mut offset = 0;
        for (i, f) in frames.iter().enumerate() {
            let len = frame::staged_len(f);
            let span = f.span();
            {
                let mut view = st
                    .buf
                    .get_mapped_range_mut(offset as u64..(offset + len) as u64)
                    .map_err(|e| anyhow!("writing frame {i}: {e:?}"))?;
                view.slice(..span).copy_from_slice(&f.pixels[..span]);
                if len > span {
                    view.slice(span..).copy_from_slice(&[0u8; 4][..len - span]);
                }
            }
            st.dispatches[i].write_params(&g, &frame::Params::new(f, offset, w, h, i * per));
            offset += len;
        }
        st.buf.unmap();
        st.mapped.store(false, Ordering::Release);
        Ok(())
    }

    /// The copy path: writes `frames` into slot `key`'s frame buffer through the queue.
    fn write_queued(&self, key: (usize, usize), frames: &[Frame]) -> Result<()> {
        let (g, per) = (&self.gpu, self.input_len());
        let (w, h) = (self.config.heads.image_w, self.config.heads.image_h);
        let st = self.plans[&key]
            .staging
            .as_ref()
            .expect("staging was built");
        let mut offset = 0;
        for (i, f) in frames.iter().enumerate() {
            let len = frame::staged_len(f);
            let size = wgpu::BufferSize::new(len as u64).expect("a frame has pixels");
            let mut view = g
                .queue
                .write_buffer_with(&st.buf, offset as u64, size)
                .ok_or_else(|| anyhow!("staging frame {i} failed"))?;
            let span = f.span();
            view.slice(..span).copy_from_slice(&f.pixels[..span]);
            if len > span {
                view.slice(span..).copy_from_slice(&[0u8; 4][..len - span]);
            }
            drop(view);
            st.dispatches[i].write_params(g, &frame::Params::new(f, offset, w, h, i * per));
            offset += len;
        }
        Ok(())
    }

    /// Encodes (frame unpacking first when `frames`) the plan and the copies into its readback
    /// buffer, and submits.
    fn submit(
        &mut self,
        key: (usize, usize),
        want_features: bool,
        frames: bool,
    ) -> Result<Pending> {
        self.submits += 1;
        if self.lose_device == Some(self.submits) {
            // what a driver reset or a removed GPU does: every later call on the device fails
            self.gpu.device.destroy();
        }
        if self.fail_submit == Some(self.submits) {
            bail!(
                "GPU validation error while scoring a batch of {}: injected failure of submit {} \
                 (TRAVPRO_TEST_FAIL_SUBMIT)",
                key.0,
                self.submits
            );
        }
        let plan = self.plans.get_mut(&key).expect("plan was built");
        let g = &self.gpu;
        let batch = key.0;
        let cp = self.config.heads.channels;
        let total = batch * self.config.cells();
        let scopes = crate::gpu::Scopes::push(&g.device);
        let mut enc = g.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            if frames {
                for d in &plan
                    .staging
                    .as_ref()
                    .expect("frames were staged")
                    .dispatches
                {
                    d.encode(&mut pass);
                }
            }
            for d in &plan.dispatches {
                d.encode(&mut pass);
            }
        }
        let fb = 4u64;
        enc.copy_buffer_to_buffer(
            &plan.acts.pi.buffer,
            0,
            &plan.readback,
            0,
            Some(total as u64 * fb),
        );
        enc.copy_buffer_to_buffer(
            &plan.acts.d.buffer,
            0,
            &plan.readback,
            total as u64 * fb,
            Some(total as u64 * fb),
        );
        if want_features {
            enc.copy_buffer_to_buffer(
                &plan.acts.phi.buffer,
                0,
                &plan.readback,
                2 * total as u64 * fb,
                Some((total * cp) as u64 * fb),
            );
        }
        let submission = g.queue.submit([enc.finish()]);
        let scopes = scopes.pop();
        #[cfg(not(target_arch = "wasm32"))]
        scope_errors(crate::gpu::wait(scopes)?, batch)?;
        plan.busy = true;
        Ok(Pending {
            key,
            want_features,
            submission,
            #[cfg(target_arch = "wasm32")]
            scopes,
        })
    }

    /// Waits for a submitted batch and reads its maps back (blocking: native only; a browser
    /// awaits [`Student::finish_async`]).
    pub fn finish(&mut self, pending: Pending) -> Result<Vec<Maps>> {
        crate::gpu::wait(self.finish_async(pending))?
    }

    /// [`Student::finish`] as the one async read-back under it: in a browser the submit's
    /// error scopes, then the maps, resolve when the event loop runs.
    pub async fn finish_async(&mut self, pending: Pending) -> Result<Vec<Maps>> {
        self.gpu.alive()?;
        match self.read_back(pending).await {
            Ok(maps) => Ok(maps),
            Err(e) => Err(self.lost_or(e)),
        }
    }

    async fn read_back(&mut self, pending: Pending) -> Result<Vec<Maps>> {
        let (batch, cells) = (pending.key.0, self.config.cells());
        #[cfg(target_arch = "wasm32")]
        scope_errors(pending.scopes.await, batch)?;
        let cp = self.config.heads.channels;
        let total = batch * cells;
        let len = if pending.want_features {
            total * (2 + cp)
        } else {
            2 * total
        };
        let plan = self
            .plans
            .get_mut(&pending.key)
            .ok_or_else(|| anyhow!("unknown batch"))?;
        plan.busy = false;
        let data = self
            .gpu
            .read_mapped_async(&plan.readback, len, Some(pending.submission))
            .await?;
        if self.gpu.unified_memory {
            // the batch is done with the frame buffer: map it for the slot's next frames now,
            // so that submit_frames finds it mapped and does not wait
            if let Some(st) = plan.staging.as_mut() {
                if !st.mapped.load(Ordering::Acquire) && !st.map_requested {
                    map_for_writing(st);
                    st.map_requested = true;
                    self.gpu
                        .device
                        .poll(wgpu::PollType::Poll)
                        .map_err(|e| anyhow!("GPU poll failed: {e}"))?;
                }
            }
        }
        let (gh, gw) = (self.config.heads.grid_h, self.config.heads.grid_w);
        Ok((0..batch)
            .map(|i| Maps {
                grid_h: gh,
                grid_w: gw,
                nonground: data[i * cells..(i + 1) * cells].to_vec(),
                preference: data[total + i * cells..total + (i + 1) * cells].to_vec(),
                features: pending.want_features.then(|| {
                    data[2 * total + i * cells * cp..2 * total + (i + 1) * cells * cp].to_vec()
                }),
            })
            .collect())
    }
}

impl Student {
    /// Why the device was lost, once it is (then every call fails with [`DeviceLost`]).
    pub fn device_lost(&self) -> Option<String> {
        self.gpu.lost()
    }

    /// Unified memory: `(batches staged through the mapped frame buffer, of them those whose
    /// submit had to wait on the queue for the mapping)`. (0, 0) on the copy path.
    pub fn unified_uploads(&self) -> (usize, usize) {
        (self.mapped_uploads, self.queue_waits)
    }

    /// Seconds [`Student::new`] spent compiling kernels (through the pipeline cache, if any).
    pub fn compile_seconds(&self) -> f64 {
        self.compile_s
    }

    /// Bytes of GPU buffers holding the weights.
    pub fn weight_bytes(&self) -> u64 {
        self.weight_bytes
    }

    /// The summed counted cost of one batch of `batch` (built plan in slot 0 needed).
    pub fn counted_cost(&self, batch: usize) -> Option<Cost> {
        let plan = self.plans.get(&(batch, 0))?;
        Some(plan.launches().fold(Cost::default(), |a, d| Cost {
            flops: a.flops + d.cost.flops,
            bytes: a.bytes + d.cost.bytes,
        }))
    }

    /// The counted cost of every launch of one batch of `batch`, in launch order (built plan in
    /// slot 0 needed): the hardware-independent work a roofline model needs.
    pub fn counted_costs(&self, batch: usize) -> Option<Vec<(Family, Cost)>> {
        let plan = self.plans.get(&(batch, 0))?;
        Some(plan.launches().map(|d| (d.family, d.cost)).collect())
    }

    /// GPU time of every launch of the last batch submitted in slot 0 with `batch` images
    /// (frame preprocessing first when that batch came as frames), by timestamp queries:
    /// `(family, seconds, counted cost)` in launch order. Runs the batch once more; blocks.
    pub fn profile(&mut self, batch: usize) -> Result<Vec<(Family, f64, Cost)>> {
        let plan = self
            .plans
            .get(&(batch, 0))
            .ok_or_else(|| anyhow!("run a batch of {batch} before profiling it"))?;
        if plan.busy {
            bail!("a batch of {batch} is still in flight; finish it first");
        }
        let all: Vec<&Dispatch> = plan.launches().collect();
        let times = crate::ops::profile(&self.gpu, &all)?;
        Ok(all
            .iter()
            .zip(times)
            .map(|(d, t)| (d.family, t, d.cost))
            .collect())
    }
}

/// A submit's (validation, out-of-memory) errors as the caller's error.
fn scope_errors(errors: crate::gpu::ScopeResult, batch: usize) -> Result<()> {
    if let Some(e) = errors.0 {
        bail!("GPU validation error while scoring a batch of {batch}: {e}");
    }
    if let Some(e) = errors.1 {
        bail!(
            "GPU out of memory scoring a batch of {batch}: {e}; try --batch {}",
            (batch / 2).max(1)
        );
    }
    Ok(())
}

/// Asks for `st.buf` to be mapped for writing; `st.mapped` is set when the next poll completes it.
fn map_for_writing(st: &Staging) {
    let flag = st.mapped.clone();
    st.buf.slice(..).map_async(wgpu::MapMode::Write, move |r| {
        flag.store(r.is_ok(), Ordering::Release);
    });
}
