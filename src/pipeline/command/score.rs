//! `travpro score`: the preference map d, the non-ground map π and an overlay per image, for
//! image files, directories and ROS 2 bags.

use super::{load_site, JobChoice, ModelSource, Outcome};
use crate::gpu::Gpu;
use crate::pipeline::bev::{Camera, Grounds};
use crate::pipeline::output::{self, SaveSet};
use crate::pipeline::{bag, inputs, score};
use anyhow::{Context, Result};
use std::path::PathBuf;

/// `score`'s options for ROS 2 bags (.mcap inputs), as given.
#[derive(Clone, Debug, Default)]
pub struct BagFlags {
    /// topics to score (empty: every image topic)
    pub topics: Vec<String>,
    /// every N-th message of each topic
    pub every: usize,
    /// seconds after the bag's first message
    pub start: Option<f64>,
    pub end: Option<f64>,
    /// also write maps and overlays into this MCAP file
    pub mcap_out: Option<PathBuf>,
}

impl BagFlags {
    /// The checked bag options.
    pub fn options(&self, camera: Option<&Camera>) -> Result<bag::BagOptions> {
        if self.every == 0 {
            anyhow::bail!("--every must be at least 1");
        }
        for (name, v) in [("--start", self.start), ("--end", self.end)] {
            if v.is_some_and(|v| !v.is_finite() || v < 0.0) {
                anyhow::bail!("{name} must be a number of seconds >= 0");
            }
        }
        if let (Some(s), Some(e)) = (self.start, self.end) {
            if e <= s {
                anyhow::bail!("--end ({e}) must be after --start ({s})");
            }
        }
        Ok(bag::BagOptions {
            topics: self.topics.clone(),
            every: self.every,
            start: self.start,
            end: self.end,
            camera: camera.cloned(),
        })
    }
}

/// `score`'s inputs and flags.
#[derive(Clone, Debug)]
pub struct ScoreRun {
    pub model: ModelSource,
    /// site adapter: d′ = d + residual(φ)
    pub adapter: Option<PathBuf>,
    /// output directory (mirrors the inputs' relative paths)
    pub output: PathBuf,
    pub save: SaveSet,
    /// the camera file: the ground grid and the cost rule (`--save bev,costmap`, the bag's
    /// costmap topic)
    pub camera: Option<PathBuf>,
    pub overlay: output::OverlayOptions,
    /// images per GPU batch
    pub batch: usize,
    /// a progress bar
    pub progress: bool,
    pub jobs: JobChoice,
    pub bags: BagFlags,
    /// image files or directories, and ROS 2 bags (.mcap files)
    pub inputs: Vec<PathBuf>,
}

/// Runs `score`. Some inputs failed: [`Outcome::SomeFailed`] (each printed as it happened).
pub fn run(o: &ScoreRun) -> Result<Outcome> {
    let output = &o.output;
    if o.batch == 0 {
        anyhow::bail!("--batch must be at least 1");
    }
    let (bag_paths, inputs): (Vec<PathBuf>, Vec<PathBuf>) =
        o.inputs.iter().cloned().partition(|p| bag::is_bag(p));
    if o.bags.mcap_out.is_some() && bag_paths.is_empty() {
        anyhow::bail!("--mcap-out needs a .mcap input");
    }
    if o.save.needs_camera() && o.camera.is_none() {
        anyhow::bail!(
            "--save bev/costmap needs --camera camera.toml (the grid, the camera's pose and the cost rule)"
        );
    }
    let camera = o.camera.as_deref().map(Camera::read).transpose()?;
    let (mut jobs, mut walk_problems) = inputs::collect(&inputs, output)?;
    let (bag_jobs, bags, bag_problems) =
        bag::collect(&bag_paths, output, &o.bags.options(camera.as_ref())?)?;
    for ((path, topic), used) in &bags.sources {
        for u in used {
            println!("{}: {topic}: {u}", path.display());
        }
    }
    jobs.extend(bag_jobs);
    walk_problems.extend(bag_problems);
    let kinds = o.save.kinds();
    inputs::refuse_overwrite(&jobs, &kinds, &[])?;
    let found = jobs.len();
    let jobs = inputs::select(
        jobs,
        output,
        o.jobs.shard,
        o.jobs.skip_existing.then_some(&kinds[..]),
        "score",
    );
    let weights = o.model.load()?;
    let site = o
        .adapter
        .as_deref()
        .map(|p| load_site(p, &weights))
        .transpose()?;
    let gpu = Gpu::new()?;
    let mut student = o.model.student(gpu.clone(), &weights)?;
    student.set_site(site.as_ref())?;
    std::fs::create_dir_all(output)
        .with_context(|| format!("{}: cannot create the output directory", output.display()))?;
    for p in &walk_problems {
        eprintln!("travpro: skipped {p}");
    }
    if found == 0 {
        eprintln!("travpro: no images found in the inputs");
    }
    let opts = score::ScoreOptions {
        save: o.save,
        overlay: o.overlay,
        batch: o.batch,
        progress: o.progress,
        fail_fast: o.jobs.fail_fast,
    };
    let mut writer = o
        .bags
        .mcap_out
        .as_deref()
        .map(|p| bag::BagWriter::create(p, &bags, opts.overlay))
        .transpose()?;
    let grounds = camera.map(Grounds::new);
    let ground = grounds.as_ref().map(|grounds| bag::BagGround {
        bags: &bags,
        grounds,
    });
    let summary = score::score_with(
        &mut student,
        &jobs,
        &opts,
        &mut bag::BagDecoder::new(&bags),
        writer.as_mut().map(|w| w as &mut dyn score::Sink),
        ground.as_ref().map(|g| g as &dyn score::Ground),
    );
    if let Some(w) = writer {
        w.finish()?;
    }
    let failed = summary.failed.len() + walk_problems.len();
    println!(
        "scored {} in {:.2} s ({:.2} images/s) on {}{}",
        inputs::count(summary.scored, "image"),
        summary.seconds,
        summary.images_per_second(),
        gpu.describe(),
        if failed > 0 {
            format!("; {failed} failed")
        } else {
            String::new()
        }
    );
    if let Some(why) = &summary.device_lost {
        eprintln!(
            "travpro: stopped: {why}; {} not scored (outputs already written are kept: run \
             again with --skip-existing for the rest)",
            inputs::count(summary.not_scored, "image")
        );
    }
    if failed > 0 {
        // each failure was printed once, as it happened
        eprintln!("travpro: {failed} failed: each is listed above as \"skipped\"");
        if o.jobs.fail_fast {
            eprintln!("travpro: stopped at the first failure (--fail-fast)");
        }
    }
    Ok(Outcome::of(failed == 0 && summary.device_lost.is_none()))
}
