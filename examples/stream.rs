//! Plays a folder of images as a camera would: frames arrive at a fixed rate (`--hz`) on a
//! driver thread, the engine scores them with double buffering (`Engine::push`), and the
//! per-frame latency (capture → maps) is reported as percentiles.
//!
//! ```text
//! cargo run --release --example stream -- examples/images --hz 10 --frames 30 [--drop-when-busy]
//! ```
//!
//! Without `--drop-when-busy` every frame is queued and scored (latency grows when the GPU is
//! slower than the camera); with it, a frame that arrives while the previous one still waits is
//! dropped, as a robot wants: the newest frame, not a backlog.

use anyhow::{bail, Context, Result};
use clap::Parser;
use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::mpsc::{self, TryRecvError, TrySendError};
use std::time::{Duration, Instant};
use travpro::pipeline::preprocess;
use travpro::{Engine, EngineOptions, Frame};

#[derive(Parser)]
struct Args {
    /// folder of PNG/JPEG frames (played in name order, looped)
    folder: PathBuf,
    /// packed model file (default: the embedded demo model)
    #[arg(long)]
    model: Option<PathBuf>,
    /// camera rate, frames per second
    #[arg(long, default_value_t = 10.0)]
    hz: f64,
    /// frames to play in all
    #[arg(long, default_value_t = 30)]
    frames: usize,
    /// drop a frame when the previous one has not been taken yet
    #[arg(long)]
    drop_when_busy: bool,
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((p / 100.0) * (sorted.len() - 1) as f64).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn main() -> Result<()> {
    let args = Args::parse();
    if !(args.hz > 0.0 && args.hz.is_finite()) {
        bail!("--hz must be positive");
    }
    let mut paths: Vec<PathBuf> = std::fs::read_dir(&args.folder)
        .with_context(|| format!("{}: cannot list", args.folder.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let ext = p.extension().and_then(|e| e.to_str()).unwrap_or("");
            matches!(ext.to_lowercase().as_str(), "png" | "jpg" | "jpeg")
        })
        .collect();
    paths.sort();
    if paths.is_empty() {
        bail!("{}: no PNG or JPEG frames", args.folder.display());
    }
    // the camera driver's buffers: decoded once, handed out by index
    let images = paths
        .iter()
        .map(|p| preprocess::decode_rgb(p))
        .collect::<Result<Vec<_>>>()?;
    let mut engine = Engine::from_file(args.model.as_deref(), EngineOptions::default())?;
    eprintln!(
        "{} frames from {} images at {} Hz on {}{}",
        args.frames,
        images.len(),
        args.hz,
        engine.student().gpu().describe(),
        if args.drop_when_busy {
            ", dropping frames when busy"
        } else {
            ""
        }
    );
    // warm-up: builds both stream slots' buffers outside the measurement
    let f0 = Frame::rgb(images[0].as_raw(), images[0].width(), images[0].height());
    engine.push(&f0)?;
    engine.push(&f0)?;
    engine.flush()?;

    let (tx, rx) =
        mpsc::sync_channel::<(usize, Instant)>(if args.drop_when_busy { 1 } else { 4096 });
    let period = Duration::from_secs_f64(1.0 / args.hz);
    let (n, drop) = (args.frames, args.drop_when_busy);
    let camera = std::thread::spawn(move || {
        let start = Instant::now();
        let mut dropped = 0;
        for i in 0..n {
            let due = start + period * i as u32;
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
            match tx.try_send((i, Instant::now())) {
                Ok(()) => {}
                Err(TrySendError::Full(m)) if !drop => {
                    if tx.send(m).is_err() {
                        break;
                    }
                }
                Err(TrySendError::Full(_)) => dropped += 1,
                Err(TrySendError::Disconnected(_)) => break,
            }
        }
        dropped
    });

    let mut latencies = Vec::with_capacity(n);
    let mut captured: VecDeque<Instant> = VecDeque::new();
    let start = Instant::now();
    let done =
        |t: Instant, latencies: &mut Vec<f64>| latencies.push(t.elapsed().as_secs_f64() * 1e3);
    loop {
        // a frame in flight and none waiting: read it back now rather than wait for the next
        let next = if engine.in_flight() > 0 {
            match rx.try_recv() {
                Ok(m) => Some(m),
                Err(TryRecvError::Empty) => {
                    engine.flush()?;
                    done(captured.pop_front().expect("in flight"), &mut latencies);
                    rx.recv().ok()
                }
                Err(TryRecvError::Disconnected) => None,
            }
        } else {
            rx.recv().ok()
        };
        let Some((i, t)) = next else { break };
        let img = &images[i % images.len()];
        captured.push_back(t);
        if engine
            .push(&Frame::rgb(img.as_raw(), img.width(), img.height()))?
            .is_some()
        {
            done(captured.pop_front().expect("in flight"), &mut latencies);
        }
    }
    if engine.flush()?.is_some() {
        done(captured.pop_front().expect("in flight"), &mut latencies);
    }
    let wall = start.elapsed().as_secs_f64();
    let dropped = camera.join().expect("camera thread");
    if latencies.is_empty() {
        bail!("no frames were scored");
    }
    latencies.sort_by(f64::total_cmp);
    println!(
        "scored {} frames, dropped {dropped}, {:.1} frames/s; latency ms: p50 {:.1}  p90 {:.1}  p99 {:.1}  max {:.1}",
        latencies.len(),
        latencies.len() as f64 / wall,
        percentile(&latencies, 50.0),
        percentile(&latencies, 90.0),
        percentile(&latencies, 99.0),
        latencies[latencies.len() - 1]
    );
    Ok(())
}
