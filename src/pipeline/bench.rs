//! `travpro bench`: startup (device, pipelines cold and from the pipeline cache), latency p50/p90
//! per batch, images/s one batch at a time and with two batches in flight, GPU time per kernel
//! family from timestamp queries, achieved GFLOP/s and GB/s, and the GPU buffer memory held.
//!
//! Inputs are seeded 8-bit RGB frames at the model's input size, so the timed path is what a
//! robot runs: frame upload → GPU preprocessing → student → π, d read back.

use crate::gpu::Gpu;
use crate::model::Student;
use crate::ops::{frame::Frame, Cost, Family};
use anyhow::{bail, Context, Result};
use serde::Serialize;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

#[derive(Clone, Debug)]
pub struct BenchOptions {
    pub batches: Vec<usize>,
    /// timed batches per batch size (after `warmup`), and batches of the two-in-flight stream
    pub iters: usize,
    pub warmup: usize,
    /// profiled runs per batch size (the fastest time of each launch is kept)
    pub profile_reps: usize,
    /// seconds per batch size after which no further run is added once every figure has one
    /// (see [`Budget`]); `None`: every run asked for
    pub budget_s: Option<f64>,
}

/// When to stop adding runs. Each batch size gets `budget_s`, shared out as deadlines (measured
/// from that batch size's first run): warm-up runs are added until 10 %, timed runs until 40 %,
/// two-in-flight batches until 70 %, profiled runs until 100 %; past its deadline a phase adds
/// runs only while its figure has fewer than its minimum (1 timed run, 2 batches in flight, 1
/// profiled run). So a fast device does every run asked for, and a slow one (ViT-B on lavapipe,
/// about a minute a forward) does 3 forwards per batch size: the first two batches go in flight
/// together, and when the first takes [`SLOW_RUN_S`] or longer its latency is kept as the first
/// timed run and the pair as the two-in-flight figure instead of being thrown away as warm-ups
/// (at that length, what a warm-up removes — lazy allocation, first-use caches: milliseconds —
/// is noise); then one profiled run.
#[derive(Clone, Copy, Debug)]
pub struct Budget {
    pub seconds: Option<f64>,
}

/// A first batch at least this long counts as a timed run (see [`Budget`]).
pub const SLOW_RUN_S: f64 = 1.0;

/// The phases of one batch size, with their share of the budget and the runs their figure needs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    Warmup,
    Timed,
    Pipelined,
    Profiled,
}

impl Phase {
    fn share(self) -> f64 {
        match self {
            Phase::Warmup => 0.1,
            Phase::Timed => 0.4,
            Phase::Pipelined => 0.7,
            Phase::Profiled => 1.0,
        }
    }
    fn min(self) -> usize {
        match self {
            Phase::Warmup => 0,
            Phase::Timed | Phase::Profiled => 1,
            Phase::Pipelined => 2,
        }
    }
}

impl Budget {
    /// Whether `phase`, with `done` of the `asked` runs done, adds another `elapsed` seconds
    /// into its batch size.
    pub fn another(&self, phase: Phase, done: usize, asked: usize, elapsed: f64) -> bool {
        if done < phase.min() {
            return true;
        }
        done < asked && self.seconds.is_none_or(|b| elapsed < b * phase.share())
    }
}

/// What one batch size's runs are made of, so that the schedule ([`schedule`]) is tested with a
/// fake clock and fake runs (tests/bench.rs) and driven by the student here.
pub trait Runs {
    /// seconds since an arbitrary origin
    fn now(&self) -> f64;
    /// one batch, submitted and read back
    fn run(&mut self) -> Result<()>;
    /// submits a batch into stream slot `slot` (0 or 1) without waiting; `finish` reads back
    /// the oldest batch in flight
    fn submit(&mut self, slot: usize) -> Result<()>;
    fn finish(&mut self) -> Result<()>;
    /// one profiled run: per-launch (family, seconds, cost)
    fn profile(&mut self) -> Result<Vec<(Family, f64, Cost)>>;
}

/// The measurements of one batch size and how many runs stand behind each.
#[derive(Clone, Debug, Default)]
pub struct Schedule {
    pub warmup_runs: usize,
    /// seconds per timed run, sorted
    pub latencies: Vec<f64>,
    /// whether the first timed run was preceded by a warm-up
    pub warmed: bool,
    pub pipelined_batches: usize,
    pub pipelined_s: f64,
    pub profile_runs: usize,
    /// the fastest profiled time of each launch
    pub per_launch: Vec<(Family, f64, Cost)>,
}

/// Runs one batch size under `budget`: a first pair of batches in flight, warm-ups, timed runs,
/// a two-in-flight stream, profiled runs (`profile`: the adapter has timestamp queries).
pub fn schedule(
    r: &mut dyn Runs,
    opts: &BenchOptions,
    budget: Budget,
    profile: bool,
) -> Result<Schedule> {
    let mut s = Schedule::default();
    let t0 = r.now();
    let since = |r: &dyn Runs| r.now() - t0;
    // The first two batches go in flight together (both stream slots built): on a fast device
    // they are warm-ups; on a slow one batch 0's latency (submit → read back; batch 1 waits
    // behind it, its recording overlapped) is the first timed run and the pair is the stream.
    let (first, pair) = first_pair(r)?;
    let kept = first >= SLOW_RUN_S || opts.warmup == 0;
    if kept {
        s.latencies.push(first);
        s.pipelined_batches = 2;
        s.pipelined_s = pair;
    } else {
        s.warmup_runs = 2;
        s.warmed = true;
        while budget.another(Phase::Warmup, s.warmup_runs, opts.warmup, since(r)) {
            r.run()?;
            s.warmup_runs += 1;
        }
    }
    while budget.another(Phase::Timed, s.latencies.len(), opts.iters, since(r)) {
        let t = r.now();
        r.run()?;
        s.latencies.push(r.now() - t);
    }
    s.latencies.sort_by(f64::total_cmp);
    // a kept pair is the stream's figure unless a fresh stream would hold more batches before
    // the deadline
    let asked = opts.iters.max(2);
    let fresh = !kept
        || budget.another(
            Phase::Pipelined,
            s.pipelined_batches,
            asked,
            since(r) + pair,
        );
    if fresh {
        let t = r.now();
        r.submit(0)?;
        s.pipelined_batches = 1;
        while budget.another(Phase::Pipelined, s.pipelined_batches, asked, since(r)) {
            r.submit(s.pipelined_batches % 2)?;
            s.pipelined_batches += 1;
            r.finish()?;
        }
        r.finish()?;
        s.pipelined_s = r.now() - t;
    }
    if profile {
        while budget.another(Phase::Profiled, s.profile_runs, opts.profile_reps, since(r)) {
            let p = r.profile()?;
            if s.profile_runs == 0 {
                s.per_launch = p;
            } else {
                for (a, b) in s.per_launch.iter_mut().zip(p) {
                    a.1 = a.1.min(b.1);
                }
            }
            s.profile_runs += 1;
        }
    }
    Ok(s)
}

/// Batches 0 and 1 submitted together into the two slots: (seconds until batch 0 is read back,
/// seconds until both are).
fn first_pair(r: &mut dyn Runs) -> Result<(f64, f64)> {
    let t = r.now();
    r.submit(0)?;
    r.submit(1)?;
    r.finish()?;
    let first = r.now() - t;
    r.finish()?;
    Ok((first, r.now() - t))
}

/// [`Runs`] on the student with `batch` copies of one frame.
struct StudentRuns<'a> {
    student: &'a mut Student,
    frames: Vec<Frame<'a>>,
    batch: usize,
    inflight: std::collections::VecDeque<crate::model::student::Pending>,
    origin: Instant,
}

impl Runs for StudentRuns<'_> {
    fn now(&self) -> f64 {
        self.origin.elapsed().as_secs_f64()
    }
    fn run(&mut self) -> Result<()> {
        self.student.run_frames(&self.frames, false).map(|_| ())
    }
    fn submit(&mut self, slot: usize) -> Result<()> {
        let p = self.student.submit_frames(slot, &self.frames, false)?;
        self.inflight.push_back(p);
        Ok(())
    }
    fn finish(&mut self) -> Result<()> {
        if let Some(p) = self.inflight.pop_front() {
            self.student.finish(p)?;
        }
        Ok(())
    }
    fn profile(&mut self) -> Result<Vec<(Family, f64, Cost)>> {
        self.student.profile(self.batch)
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct Startup {
    /// instance, adapter and device
    pub device_s: f64,
    /// kernels compiled and weights uploaded, with an empty pipeline cache
    pub model_cold_s: f64,
    /// the same with the pipeline cache written by the cold start (null: the backend has none)
    pub model_cached_s: Option<f64>,
    /// of which compiling the kernels, cold and cached
    pub pipelines_cold_s: f64,
    pub pipelines_cached_s: Option<f64>,
    pub cache_bytes: usize,
}

#[derive(Clone, Debug, Serialize)]
pub struct FamilyTime {
    pub family: String,
    pub launches: usize,
    pub gpu_ms: f64,
    /// share of the summed GPU time
    pub share: f64,
    pub gflop: f64,
    /// counted global-memory traffic, GB (each tensor read or written once)
    pub gbytes: f64,
    pub gflops: f64,
    /// counted bytes (each tensor once) / GPU time
    pub gbps: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct BatchReport {
    pub batch: usize,
    /// how many runs stand behind each figure (see [`Budget`])
    pub warmup_runs: usize,
    /// behind p50/p90/min and images/s
    pub timed_runs: usize,
    /// false: the first timed run was not preceded by a warm-up (a slow device)
    pub warmed: bool,
    /// behind pipelined_images_per_s
    pub pipelined_batches: usize,
    /// behind gpu_ms, gflops and families (0: no timestamp queries)
    pub profile_runs: usize,
    /// wall-clock per batch: upload, submit, wait, read back
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub min_ms: f64,
    /// batch / p50
    pub images_per_s: f64,
    /// two batches in flight (the next submitted before the last is read back)
    pub pipelined_images_per_s: f64,
    /// summed timestamp time of every launch of one batch (absent without timestamp queries)
    pub gpu_ms: Option<f64>,
    pub gflop: f64,
    /// counted FLOPs / summed GPU time
    pub gflops: Option<f64>,
    pub families: Vec<FamilyTime>,
    /// bytes of all GPU buffers held after this batch size ran (weights + every plan so far)
    pub buffer_bytes: u64,
}

#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    pub adapter: String,
    pub model: String,
    /// the student's input, HxW pixels (`--input-size` or the model's own)
    pub input_size: String,
    pub precision: String,
    /// the GEMM kernels: portable (tile) or coop
    pub gemm: String,
    pub startup: Option<Startup>,
    pub weight_bytes: u64,
    pub runs: Vec<BatchReport>,
    /// set when the adapter is a CPU driver (lavapipe, SwiftShader): not GPU numbers
    pub note: Option<String>,
}

/// The warning a CPU adapter's report carries.
pub fn cpu_adapter_note(gpu: &Gpu) -> Option<String> {
    (gpu.info.device_type == wgpu::DeviceType::Cpu).then(|| {
        format!(
            "this adapter is a CPU {} driver (a correctness device): these are not GPU numbers",
            crate::gpu::backend_name(gpu.info.backend)
        )
    })
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i]
}

/// Times the cold and the cached start in a fresh pipeline-cache folder `dir`.
pub fn startup(
    dir: &Path,
    build: &dyn Fn(Arc<Gpu>) -> Result<Student>,
) -> Result<(Startup, Arc<Gpu>, Student)> {
    if dir.exists() {
        std::fs::remove_dir_all(dir).with_context(|| format!("clearing {}", dir.display()))?;
    }
    let t = Instant::now();
    let gpu = Gpu::open_with(None, Some(dir))?;
    let device_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let cold = build(gpu.clone())?;
    let model_cold_s = t.elapsed().as_secs_f64();
    let pipelines_cold_s = cold.compile_seconds();
    let has_cache = gpu.pipeline_cache().is_some();
    drop(cold);
    drop(gpu);
    let gpu = Gpu::open_with(None, Some(dir))?;
    let cache_bytes = gpu.pipeline_cache_loaded();
    let t = Instant::now();
    let warm = build(gpu.clone())?;
    let model_cached_s = t.elapsed().as_secs_f64();
    let s = Startup {
        device_s,
        model_cold_s,
        model_cached_s: has_cache.then_some(model_cached_s),
        pipelines_cold_s,
        pipelines_cached_s: has_cache.then_some(warm.compile_seconds()),
        cache_bytes,
    };
    Ok((s, gpu, warm))
}

/// Runs every batch size of `opts` on `student`.
pub fn run(student: &mut Student, opts: &BenchOptions) -> Result<Vec<BatchReport>> {
    let (h, w) = (student.config.heads.image_h, student.config.heads.image_w);
    let pixels = crate::model::synthetic::seeded_image(h, w);
    let frame = Frame::rgb(&pixels, w as u32, h as u32);
    let gpu = student.gpu().clone();
    let timestamps = gpu
        .device
        .features()
        .contains(wgpu::Features::TIMESTAMP_QUERY);
    let mut out = Vec::new();
    for &batch in &opts.batches {
        if batch == 0 || batch > student.max_batch() {
            bail!(
                "batch {batch}: this adapter fits 1..={} images of this model in one submit",
                student.max_batch()
            );
        }
        let mut runs = StudentRuns {
            student: &mut *student,
            frames: vec![frame; batch],
            batch,
            inflight: Default::default(),
            origin: Instant::now(),
        };
        let budget = Budget {
            seconds: opts.budget_s,
        };
        let sch = schedule(&mut runs, opts, budget, timestamps)?;
        let (lat, per) = (&sch.latencies, &sch.per_launch);
        let total_gpu: f64 = per.iter().map(|p| p.1).sum();
        let gflop = student_flops(student, batch) / 1e9;
        let mut families = Vec::new();
        for f in Family::ALL {
            let items: Vec<_> = per.iter().filter(|p| p.0 == f).collect();
            if items.is_empty() {
                continue;
            }
            let s: f64 = items.iter().map(|p| p.1).sum();
            let fl: f64 = items.iter().map(|p| p.2.flops).sum();
            let by: f64 = items.iter().map(|p| p.2.bytes).sum();
            families.push(FamilyTime {
                family: f.name().to_string(),
                launches: items.len(),
                gpu_ms: s * 1e3,
                share: if total_gpu > 0.0 { s / total_gpu } else { 0.0 },
                gflop: fl / 1e9,
                gbytes: by / 1e9,
                gflops: if s > 0.0 { fl / s / 1e9 } else { 0.0 },
                gbps: if s > 0.0 { by / s / 1e9 } else { 0.0 },
            });
        }
        let p50 = percentile(lat, 0.5);
        out.push(BatchReport {
            batch,
            warmup_runs: sch.warmup_runs,
            timed_runs: lat.len(),
            warmed: sch.warmed,
            pipelined_batches: sch.pipelined_batches,
            profile_runs: sch.profile_runs,
            p50_ms: p50 * 1e3,
            p90_ms: percentile(lat, 0.9) * 1e3,
            min_ms: lat[0] * 1e3,
            images_per_s: batch as f64 / p50,
            pipelined_images_per_s: (sch.pipelined_batches * batch) as f64 / sch.pipelined_s,
            gpu_ms: timestamps.then_some(total_gpu * 1e3),
            gflop,
            gflops: (timestamps && total_gpu > 0.0).then(|| gflop / total_gpu),
            families,
            buffer_bytes: gpu.buffer_bytes(),
        });
    }
    Ok(out)
}

/// Counted FLOPs of one batch (every launch's cost, as the profiler sees it).
pub fn student_flops(student: &Student, batch: usize) -> f64 {
    student.counted_cost(batch).map_or(0.0, |c| c.flops)
}

/// The human-readable report.
pub fn format(r: &BenchReport) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let mib = |b: u64| b as f64 / (1 << 20) as f64;
    let _ = writeln!(s, "adapter:   {}", r.adapter);
    let _ = writeln!(
        s,
        "model:     {} at {}  precision {}  GEMM {}",
        r.model, r.input_size, r.precision, r.gemm
    );
    let _ = writeln!(s, "weights:   {:.1} MiB on the GPU", mib(r.weight_bytes));
    if let Some(n) = &r.note {
        let _ = writeln!(s, "note:      {n}");
    }
    if let Some(st) = &r.startup {
        let _ = writeln!(
            s,
            "startup:   device {:.3} s; model cold {:.3} s (pipelines {:.3} s){}",
            st.device_s,
            st.model_cold_s,
            st.pipelines_cold_s,
            match (st.model_cached_s, st.pipelines_cached_s) {
                (Some(m), Some(p)) => format!(
                    "; with the pipeline cache ({} bytes) {m:.3} s (pipelines {p:.3} s)",
                    st.cache_bytes
                ),
                _ => "; no pipeline cache on this backend".to_string(),
            }
        );
    }
    for b in &r.runs {
        let _ = writeln!(
            s,
            "\nbatch {}: latency p50 {:.2} ms  p90 {:.2} ms  min {:.2} ms  |  {:.2} images/s, {:.2} images/s with 2 in flight",
            b.batch, b.p50_ms, b.p90_ms, b.min_ms, b.images_per_s, b.pipelined_images_per_s
        );
        let _ = writeln!(
            s,
            "  runs behind the figures: {} timed ({}), {} batches in flight, {} profiled",
            b.timed_runs,
            if b.warmed {
                format!("after {} warm-up", b.warmup_runs)
            } else {
                "the first one unwarmed, the next batch in flight behind it: a slow device"
                    .to_string()
            },
            b.pipelined_batches,
            b.profile_runs
        );
        match (b.gpu_ms, b.gflops) {
            (Some(ms), Some(gf)) => {
                let _ = writeln!(
                    s,
                    "  GPU time {ms:.2} ms for {:.1} GFLOP: {gf:.1} GFLOP/s overall; GPU buffers {:.1} MiB",
                    b.gflop,
                    mib(b.buffer_bytes)
                );
                let _ = writeln!(
                    s,
                    "  {:<12} {:>8} {:>10} {:>7} {:>9} {:>10} {:>8}",
                    "family", "launches", "GPU ms", "share", "GFLOP", "GFLOP/s", "GB/s"
                );
                for f in &b.families {
                    let _ = writeln!(
                        s,
                        "  {:<12} {:>8} {:>10.3} {:>6.1}% {:>9.2} {:>10.1} {:>8.1}",
                        f.family,
                        f.launches,
                        f.gpu_ms,
                        100.0 * f.share,
                        f.gflop,
                        f.gflops,
                        f.gbps
                    );
                }
            }
            _ => {
                let _ = writeln!(
                    s,
                    "  no timestamp queries on this adapter: no per-kernel times; GPU buffers {:.1} MiB",
                    mib(b.buffer_bytes)
                );
            }
        }
    }
    s
}
