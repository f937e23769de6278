//! The batch driver behind `travpro score`: decode the next batch on CPU threads while the GPU
//! scores the current one, write every requested output, report failures by path and go on.

use super::bev::{Bev, Projection};
use super::inputs::Job;
use super::output::{write_all, OverlayOptions, SaveSet};
use super::preprocess;
use crate::model::student::{Maps, Pending};
use crate::model::Student;
use anyhow::Result;
use image::RgbImage;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use rayon::prelude::*;
use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

#[derive(Clone, Debug)]
pub struct ScoreOptions {
    pub save: SaveSet,
    /// how `.png` overlays are drawn
    pub overlay: OverlayOptions,
    pub batch: usize,
    /// Draw a progress bar (only on a terminal).
    pub progress: bool,
    /// Stop at the first failed image.
    pub fail_fast: bool,
}

/// What a run did.
#[derive(Debug, Default)]
pub struct Summary {
    pub scored: usize,
    pub failed: Vec<(PathBuf, String)>,
    pub seconds: f64,
    /// the device was lost (why): the run stopped there
    pub device_lost: Option<String>,
    /// images neither scored nor failed because the run stopped (device lost, `fail_fast`)
    pub not_scored: usize,
}

impl Summary {
    pub fn images_per_second(&self) -> f64 {
        if self.seconds > 0.0 {
            self.scored as f64 / self.seconds
        } else {
            0.0
        }
    }
}

struct Decoded {
    jobs: Vec<Job>,
    /// decoded 8-bit RGB, at the file's size: resized and normalised on the GPU
    originals: Vec<RgbImage>,
    failed: Vec<(PathBuf, String)>,
}

/// Where a batch's pixels come from: image files ([`Files`]) or, for bags, their messages
/// (`pipeline::bag::BagDecoder`). Runs on the decoding thread, one batch ahead of the GPU.
pub trait Decode: Send {
    /// Each job's 8-bit RGB (at least one pixel) or why not, in job order.
    fn decode(&mut self, jobs: &[Job]) -> Vec<Result<RgbImage>>;
}

/// Decodes image files on CPU threads.
pub struct Files;

impl Decode for Files {
    fn decode(&mut self, jobs: &[Job]) -> Vec<Result<RgbImage>> {
        jobs.par_iter()
            .map(|j| preprocess::decode_rgb(&j.input))
            .collect()
    }
}

/// Receives every scored image after its files were written (`--mcap-out`), with its maps on
/// the ground when the run has a camera; an error fails that image.
pub trait Sink {
    fn scored(
        &mut self,
        job: &Job,
        original: &RgbImage,
        maps: &Maps,
        ground: Option<(&Bev, &Projection)>,
    ) -> Result<()>;
}

/// The ground projection of a job's frame (`--camera`): the camera file's, or a bag frame's
/// with its CameraInfo and `/tf_static`; an error fails that image.
pub trait Ground: Sync {
    fn projection(&self, job: &Job, width: u32, height: u32) -> Result<Arc<Projection>>;
}

fn decode_batch(decoder: &mut dyn Decode, jobs: &[Job]) -> Decoded {
    let results = decoder.decode(jobs);
    let mut d = Decoded {
        jobs: vec![],
        originals: vec![],
        failed: vec![],
    };
    for (job, r) in jobs.iter().cloned().zip(results) {
        match r {
            Ok(orig) => {
                d.jobs.push(job);
                d.originals.push(orig);
            }
            Err(e) => d.failed.push((job.input, format!("{e:#}"))),
        }
    }
    d
}

/// Writes one scored batch's outputs (in parallel), or fails its images with the GPU error.
fn deliver(
    d: &Decoded,
    maps: Result<Vec<Maps>>,
    summary: &mut Summary,
    report: &dyn Fn(&ProgressBar, &PathBuf, &str),
    pb: &ProgressBar,
    w: &mut Writers<'_, '_, '_>,
) {
    let (opts, channels, ground) = (w.opts, w.channels, w.ground);
    match maps {
        Ok(maps) => {
            let mut written: Vec<_> = d
                .jobs
                .par_iter()
                .zip(&d.originals)
                .zip(&maps)
                .map(|((j, orig), m)| {
                    let on_ground = ground.map(|g| on_the_ground(g, j, orig, m)).transpose();
                    let r = on_ground.and_then(|b| {
                        let g = b.as_ref().map(|(bev, p)| (bev, &p.camera().grid));
                        write_all(
                            &j.output_stem,
                            opts.save,
                            orig,
                            m,
                            channels,
                            &opts.overlay,
                            g,
                        )?;
                        Ok(b)
                    });
                    (j, r)
                })
                .collect();
            if let Some(sink) = w.sink.as_mut() {
                for (i, (j, r)) in written.iter_mut().enumerate() {
                    if let Ok(b) = r {
                        let g = b.as_ref().map(|(bev, p)| (bev, p.as_ref()));
                        if let Err(e) = sink.scored(j, &d.originals[i], &maps[i], g) {
                            *r = Err(e);
                        }
                    }
                }
            }
            for (j, r) in written {
                match r {
                    Ok(_) => summary.scored += 1,
                    Err(e) => {
                        let msg = format!("writing outputs: {e:#}");
                        report(pb, &j.input, &msg);
                        summary.failed.push((j.input.clone(), msg));
                    }
                }
            }
        }
        Err(e) => {
            if summary.device_lost.is_none() {
                summary.device_lost = e
                    .chain()
                    .find_map(|c| c.downcast_ref::<crate::gpu::DeviceLost>())
                    .map(|l| l.to_string());
            }
            for j in &d.jobs {
                let msg = format!("GPU error: {e:#}");
                report(pb, &j.input, &msg);
                summary.failed.push((j.input.clone(), msg));
            }
        }
    }
    pb.inc(d.jobs.len() as u64);
}

/// A frame's maps on the ground, with the projection that put them there.
fn on_the_ground(
    ground: &dyn Ground,
    job: &Job,
    original: &RgbImage,
    maps: &Maps,
) -> Result<(Bev, Arc<Projection>)> {
    let p = ground.projection(job, original.width(), original.height())?;
    let bev = p.apply(&maps.nonground, &maps.preference, maps.grid_h, maps.grid_w)?;
    Ok((bev, p))
}

/// Reads back a submitted batch and delivers it.
fn land(
    student: &mut Student,
    (d, submitted): (Decoded, Result<Pending>),
    summary: &mut Summary,
    report: &dyn Fn(&ProgressBar, &PathBuf, &str),
    pb: &ProgressBar,
    w: &mut Writers<'_, '_, '_>,
) {
    let maps = submitted.and_then(|p| student.finish(p));
    deliver(&d, maps, summary, report, pb, w);
}

/// Where a scored batch goes: its files (`opts.save`) and the sink, if any.
struct Writers<'a, 's, 'g> {
    opts: &'a ScoreOptions,
    channels: usize,
    sink: Option<&'s mut dyn Sink>,
    ground: Option<&'g dyn Ground>,
}

/// Scores image files: [`score_with`] decoding with [`Files`] and no sink.
pub fn score(student: &mut Student, jobs: &[Job], opts: &ScoreOptions) -> Summary {
    score_with(student, jobs, opts, &mut Files, None, None)
}

/// Scores `jobs` in batches of `opts.batch`, the pixels from `decoder`, each scored image also
/// handed to `sink` (with its maps on the ground through `ground`, when given). Never stops at a
/// bad image: failures (decode, write) are collected with
/// their path and the rest are scored. A GPU error fails its batch's images (by path) and the
/// run goes on; a lost device stops it (`Summary::device_lost`, the rest `not_scored`).
pub fn score_with(
    student: &mut Student,
    jobs: &[Job],
    opts: &ScoreOptions,
    decoder: &mut dyn Decode,
    sink: Option<&mut dyn Sink>,
    ground: Option<&dyn Ground>,
) -> Summary {
    let start = Instant::now();
    let channels = student.config.heads.channels;
    let batch = opts.batch.clamp(1, student.max_batch());
    let pb = if opts.progress && std::io::stderr().is_terminal() {
        ProgressBar::with_draw_target(Some(jobs.len() as u64), ProgressDrawTarget::stderr())
    } else {
        ProgressBar::hidden()
    };
    pb.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} images  {per_sec}  eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut summary = Summary::default();
    let report = |pb: &ProgressBar, path: &PathBuf, msg: &str| {
        pb.suspend(|| eprintln!("travpro: skipped {}", super::inputs::with_path(path, msg)))
    };

    let want_features = opts.save.features;
    let mut writers = Writers {
        opts,
        channels,
        sink,
        ground,
    };
    std::thread::scope(|scope| {
        // one decoded batch in flight ahead of the GPU
        let (tx, rx) = std::sync::mpsc::sync_channel::<Decoded>(1);
        let chunks: Vec<Vec<Job>> = jobs.chunks(batch).map(|c| c.to_vec()).collect();
        scope.spawn(move || {
            for c in chunks {
                if tx.send(decode_batch(decoder, &c)).is_err() {
                    break;
                }
            }
        });
        // batch i + 1 is uploaded and submitted (alternating slots) before batch i is read back
        // and written, so the GPU never waits for the writers
        let mut inflight: Option<(Decoded, Result<Pending>)> = None;
        let mut slot = 0;
        let mut pipelined = !opts.fail_fast;
        for d in rx {
            if summary.device_lost.is_some() {
                break; // nothing more can run; the batch in flight fails below
            }
            if opts.fail_fast && !summary.failed.is_empty() {
                break; // dropping the receiver stops the decoder
            }
            for (p, e) in &d.failed {
                report(&pb, p, e);
            }
            pb.inc(d.failed.len() as u64);
            summary.failed.extend(d.failed.iter().cloned());
            if d.jobs.is_empty() || (opts.fail_fast && !summary.failed.is_empty()) {
                continue;
            }
            let (w, h, limit) = (
                student.config.heads.image_w as u32,
                student.config.heads.image_h as u32,
                student.max_frame_bytes(),
            );
            let shrunk: Vec<_> = d
                .originals
                .iter()
                .map(|o| preprocess::shrink_for_gpu(o, limit, w, h))
                .collect();
            let frames = preprocess::frames_or_shrunk(&d.originals, &shrunk);
            let submitted = (pipelined && student.frames_per_submit(&frames) == frames.len())
                .then(|| student.submit_frames(slot, &frames, want_features));
            // the second slot's plan doubles the activation memory: if it does not fit, go on
            // with one slot
            let second_slot_failed = slot == 1 && matches!(submitted, Some(Err(_)));
            match submitted {
                Some(s) if !second_slot_failed => {
                    slot = 1 - slot;
                    drop(frames);
                    if let Some(prev) = inflight.replace((d, s)) {
                        land(student, prev, &mut summary, &report, &pb, &mut writers);
                    }
                }
                _ => {
                    // fail-fast (nothing may be written after a failure), too big for one
                    // submit, or one slot only: drain, then score it synchronously (in pieces)
                    pipelined &= !second_slot_failed;
                    if let Some(prev) = inflight.take() {
                        land(student, prev, &mut summary, &report, &pb, &mut writers);
                    }
                    let maps = student.run_frames(&frames, want_features);
                    deliver(&d, maps, &mut summary, &report, &pb, &mut writers);
                }
            }
        }
        if let Some(prev) = inflight.take() {
            land(student, prev, &mut summary, &report, &pb, &mut writers);
        }
    });
    pb.finish_and_clear();
    summary.not_scored = jobs
        .len()
        .saturating_sub(summary.scored + summary.failed.len());
    summary.seconds = start.elapsed().as_secs_f64();
    summary
}
