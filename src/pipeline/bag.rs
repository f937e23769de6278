//! ROS 2 bags (MCAP) in and out. In: every `sensor_msgs/msg/Image` (rgb8, bgr8, rgba8, bgra8,
//! mono8) and `sensor_msgs/msg/CompressedImage` (jpeg, png) message of the chosen topics becomes
//! one scoring job named `OUT/<bag stem>/<topic, / as _>/<header stamp ns>`; the pixels are
//! fetched and decoded only when the job's batch is decoded, so no bag is held in memory. Out:
//! the maps as `sensor_msgs/msg/Image` 32FC1 and the overlay as a PNG `CompressedImage`, with
//! the input message's header, in one MCAP written atomically.
//!
//! Damage is contained: with a summary, each chunk is read on its own, so a corrupt chunk costs
//! its own messages only; without one (a truncated recording), the file is read linearly up to
//! the damage and every message before it is kept.

use super::bev::{Bev, Camera, CameraInfo, Grounds, Pose, Projection};
use super::cdr;
use super::inputs::Job;
use super::preprocess;
use super::score::{Decode, Ground, Sink};
use crate::model::student::Maps;
use anyhow::{anyhow, bail, Context, Result};
use image::RgbImage;
use mcap::read::{MessageStream, Options, Summary};
use rayon::prelude::*;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

pub const IMAGE: &str = "sensor_msgs/msg/Image";
pub const COMPRESSED_IMAGE: &str = "sensor_msgs/msg/CompressedImage";
pub const CAMERA_INFO: &str = "sensor_msgs/msg/CameraInfo";
pub const TF_MESSAGE: &str = "tf2_msgs/msg/TFMessage";
pub const OCCUPANCY_GRID: &str = "nav_msgs/msg/OccupancyGrid";
/// Raw encodings read (8 bits a channel).
pub const ENCODINGS: &[&str] = &["rgb8", "bgr8", "rgba8", "bgra8", "mono8"];

/// Which messages of a bag are scored.
#[derive(Clone, Debug, Default)]
pub struct BagOptions {
    /// Topics to score; empty: every Image and CompressedImage topic.
    pub topics: Vec<String>,
    /// Keep every N-th message of each topic (1: all).
    pub every: usize,
    /// Seconds from the bag's first message: keep log times in [start, end).
    pub start: Option<f64>,
    pub end: Option<f64>,
    /// `--camera`: each frame's intrinsics from its camera's CameraInfo and its pose from
    /// `/tf_static` where the bag has them, else the file's
    pub camera: Option<Camera>,
}

pub fn is_bag(p: &Path) -> bool {
    p.is_file()
        && p.extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| e.eq_ignore_ascii_case("mcap"))
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    Raw,
    Compressed,
}

/// Where a message lies: the i-th message of chunk c, or the i-th message of a linear read.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum Loc {
    Chunk(usize, usize),
    Linear(usize),
}

/// One image message of a bag, found by [`collect`].
#[derive(Clone, Debug)]
pub struct BagFrame {
    bag: usize,
    loc: Loc,
    kind: Kind,
    pub topic: String,
    pub header: cdr::Header,
    pub log_time: u64,
    /// its camera when the bag overrides the file's (an index into [`Bags::views`])
    pub view: Option<usize>,
}

struct Bag {
    path: PathBuf,
    map: memmap2::Mmap,
    /// with its chunks in file order, when the file has a usable summary
    summary: Option<(Summary, Vec<mcap::records::ChunkIndex>)>,
}

/// The bags of one run and the frames its jobs point at (keyed by output stem).
pub struct Bags {
    bags: Vec<Bag>,
    frames: HashMap<PathBuf, BagFrame>,
    /// the cameras of frames whose CameraInfo or `/tf_static` override the camera file
    pub views: Vec<Camera>,
    /// per bag and image topic, where its frames' intrinsics and extrinsic came from
    pub sources: BTreeMap<(PathBuf, String), std::collections::BTreeSet<String>>,
}

fn open(path: &Path) -> Result<Bag> {
    let file =
        std::fs::File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
    // SAFETY: the map is read only; a bag rewritten under a running job gives wrong pixels or
    // a decode error for that message, not undefined behaviour in safe code that reads bytes.
    let map = unsafe { memmap2::Mmap::map(&file) }
        .with_context(|| format!("{}: cannot map", path.display()))?;
    if map.len() < 8 || &map[..8] != mcap::MAGIC {
        bail!("{}: not an MCAP file (no MCAP magic)", path.display());
    }
    let len = map.len() as u64;
    let summary = match Summary::read(&map) {
        Ok(Some(s)) if !s.chunk_indexes.is_empty() => {
            let mut chunks = s.chunk_indexes.clone();
            // an index pointing outside the file (or shorter than a record header) would make
            // the reader slice out of bounds: such a summary is not used
            let sane = chunks.iter().all(|c| {
                c.chunk_length >= 9
                    && c.chunk_start_offset
                        .checked_add(c.chunk_length)
                        .is_some_and(|e| e <= len)
            });
            chunks.sort_by_key(|c| c.chunk_start_offset);
            sane.then_some((s, chunks))
        }
        _ => None,
    };
    Ok(Bag {
        path: path.to_path_buf(),
        map,
        summary,
    })
}

fn kind_of(m: &mcap::Message) -> Option<Kind> {
    let schema = m.channel.schema.as_ref()?;
    if m.channel.message_encoding != "cdr" {
        return None;
    }
    match schema.name.as_str() {
        IMAGE => Some(Kind::Raw),
        COMPRESSED_IMAGE => Some(Kind::Compressed),
        _ => None,
    }
}

fn header_of(kind: Kind, data: &[u8]) -> Result<cdr::Header> {
    match kind {
        Kind::Raw => cdr::image(data).map(|i| i.header),
        Kind::Compressed => cdr::compressed_image(data).map(|i| i.header),
    }
}

/// Every message of a bag in file order, with its location; damage ends a chunk (or, without a
/// summary, the read) and is reported in `problems`.
fn scan(bag: &Bag, mut visit: impl FnMut(Loc, &mcap::Message), problems: &mut Vec<String>) {
    let name = bag.path.display();
    if let Some((summary, chunks)) = &bag.summary {
        for (c, index) in chunks.iter().enumerate() {
            let stream = match summary.stream_chunk(&bag.map, index) {
                Ok(s) => s,
                Err(e) => {
                    problems.push(format!(
                        "{name}: chunk {c} (byte {}): {e}; its messages are lost, the rest are scored",
                        index.chunk_start_offset
                    ));
                    continue;
                }
            };
            // a chunk counts whole or not at all: its CRC is checked at its end, so messages
            // read before a failure may hold damaged bytes
            let mut kept = vec![];
            let mut damaged = None;
            for m in stream {
                match m {
                    Ok(m) => kept.push(m),
                    Err(e) => {
                        damaged = Some(e);
                        break;
                    }
                }
            }
            match damaged {
                None => {
                    for (i, m) in kept.iter().enumerate() {
                        visit(Loc::Chunk(c, i), m);
                    }
                }
                Some(e) => problems.push(format!(
                    "{name}: chunk {c} (byte {}) is damaged: {e}; its messages are lost, the rest are scored",
                    index.chunk_start_offset
                )),
            }
        }
        return;
    }
    let stream = match MessageStream::new_with_options(&bag.map, Options::IgnoreEndMagic.into()) {
        Ok(s) => s,
        Err(e) => {
            problems.push(format!("{name}: cannot read: {e}"));
            return;
        }
    };
    for (i, m) in stream.enumerate() {
        match m {
            Ok(m) => visit(Loc::Linear(i), &m),
            Err(e) => {
                problems.push(format!(
                    "{name}: truncated or damaged after {i} messages ({e}); the messages before it are scored"
                ));
                return;
            }
        }
    }
}

/// The file-system name of a topic: `/cam/image_raw` → `_cam_image_raw`.
pub fn topic_dir(topic: &str) -> String {
    topic.replace('/', "_")
}

/// Finds the image messages of `paths` that `opts` selects and makes one job per message:
/// `OUT/<bag stem>/<topic dir>/<stamp ns>` (`-1`, `-2`, … for later messages, in log order, with
/// a stamp already taken on that topic). Problems (damage, unknown topics, messages whose header
/// cannot be read, bags without image topics) are returned, not fatal: every good message is
/// still scored.
///
/// With `opts.camera`, a frame's camera comes from the bag where it can (its CameraInfo, `/tf_static`); a
/// malformed CameraInfo or `/tf_static` message is an error (named by topic and log time), before
/// anything is scored.
pub fn collect(
    paths: &[PathBuf],
    out: &Path,
    opts: &BagOptions,
) -> Result<(Vec<Job>, Bags, Vec<String>)> {
    let mut bags = Bags {
        bags: vec![],
        frames: HashMap::new(),
        views: vec![],
        sources: BTreeMap::new(),
    };
    let mut jobs = vec![];
    let mut problems = vec![];
    for path in paths {
        let bag = match open(path) {
            Ok(b) => b,
            Err(e) => {
                problems.push(format!("{e:#}"));
                continue;
            }
        };
        let index = bags.bags.len();
        let mut found: Vec<BagFrame> = vec![];
        let mut image_topics: BTreeMap<String, ()> = BTreeMap::new();
        let mut first_log = u64::MAX;
        let mut bad_headers = vec![];
        let mut geometry = Geometry::default();
        scan(
            &bag,
            |loc, m| {
                first_log = first_log.min(m.log_time);
                if opts.camera.is_some() {
                    geometry.keep(m);
                }
                let Some(kind) = kind_of(m) else { return };
                image_topics.insert(m.channel.topic.clone(), ());
                if !opts.topics.is_empty() && !opts.topics.contains(&m.channel.topic) {
                    return;
                }
                match header_of(kind, &m.data) {
                    Ok(header) => found.push(BagFrame {
                        bag: index,
                        loc,
                        kind,
                        topic: m.channel.topic.clone(),
                        header,
                        log_time: m.log_time,
                        view: None,
                    }),
                    Err(e) => bad_headers.push(format!(
                        "{}: {} message at log time {} ns: {e:#}",
                        path.display(),
                        m.channel.topic,
                        m.log_time
                    )),
                }
            },
            &mut problems,
        );
        problems.extend(bad_headers);
        if image_topics.is_empty() {
            problems.push(format!(
                "{}: no {IMAGE} or {COMPRESSED_IMAGE} topic (CDR) in this bag",
                path.display()
            ));
        }
        for t in &opts.topics {
            if !image_topics.contains_key(t) {
                problems.push(format!(
                    "{}: no image topic {t} (image topics: {})",
                    path.display(),
                    image_topics.keys().cloned().collect::<Vec<_>>().join(", ")
                ));
            }
        }
        if let Some(camera) = &opts.camera {
            geometry.assign(path, camera, &mut found, &mut bags)?;
        }
        jobs.extend(name_jobs(
            path,
            out,
            found,
            first_log,
            opts,
            &mut bags.frames,
            index,
        ));
        bags.bags.push(bag);
    }
    Ok((jobs, bags, problems))
}

/// The camera_info topic of an image topic, as image_transport names it: `/cam/image_raw` and
/// `/cam/image_raw/compressed` → `/cam/camera_info`.
pub fn camera_info_topic(image_topic: &str) -> String {
    let t = image_topic
        .strip_suffix("/compressed")
        .unwrap_or(image_topic);
    match t.rfind('/') {
        Some(i) => format!("{}/camera_info", &t[..i]),
        None => "camera_info".into(),
    }
}

/// What makes a frame's camera: its CameraInfo (topic, message index) and its `/tf_static` frame.
type ViewKey = (Option<(String, usize)>, Option<String>);

/// A bag's CameraInfo messages (by topic, in log order) and its `/tf_static` transforms.
#[derive(Default)]
struct Geometry {
    infos: HashMap<String, Vec<(u64, Vec<u8>)>>,
    tf_static: Vec<(u64, Vec<u8>)>,
}

impl Geometry {
    fn keep(&mut self, m: &mcap::Message) {
        let Some(schema) = m.channel.schema.as_ref() else {
            return;
        };
        if m.channel.message_encoding != "cdr" {
            return;
        }
        if schema.name == CAMERA_INFO {
            self.infos
                .entry(m.channel.topic.clone())
                .or_default()
                .push((m.log_time, m.data.to_vec()));
        } else if schema.name == TF_MESSAGE && m.channel.topic == "/tf_static" {
            self.tf_static.push((m.log_time, m.data.to_vec()));
        }
    }

    /// Every transform of `/tf_static` (a later message's transform of a child replaces an
    /// earlier one, as tf2's static buffer does).
    fn transforms(&self, bag: &Path) -> Result<HashMap<String, cdr::Transform>> {
        let mut by_child = HashMap::new();
        let mut msgs: Vec<_> = self.tf_static.iter().collect();
        msgs.sort_by_key(|(t, _)| *t);
        for (t, data) in msgs {
            let ts = cdr::tf_message(data).with_context(|| {
                format!("{}: /tf_static message at log time {t} ns", bag.display())
            })?;
            for tr in ts {
                let child = tr.child.trim_start_matches('/').to_string();
                by_child.insert(child, tr);
            }
        }
        Ok(by_child)
    }

    /// Gives each frame the camera the bag says it has, where that differs from the file's.
    fn assign(
        &self,
        bag: &Path,
        camera: &Camera,
        frames: &mut [BagFrame],
        bags: &mut Bags,
    ) -> Result<()> {
        let tf = self.transforms(bag)?;
        // (CameraInfo topic and message, tf frame) → view
        let mut views: HashMap<ViewKey, usize> = HashMap::new();
        // each CameraInfo message used, decoded and checked once: the file's camera with its intrinsics
        let mut with_info: HashMap<(String, usize), Camera> = HashMap::new();
        // each frame id's pose in the base frame (None: not connected by /tf_static)
        let mut poses: HashMap<String, Option<Pose>> = HashMap::new();
        for f in frames.iter_mut() {
            let info_topic = camera_info_topic(&f.topic);
            // the latest CameraInfo logged at or before the frame
            let info = self.infos.get(&info_topic).and_then(|v| {
                let i = v.partition_point(|(t, _)| *t <= f.log_time);
                (i > 0).then(|| (info_topic.clone(), i - 1))
            });
            if let Some(key) = &info {
                if !with_info.contains_key(key) {
                    let (t, data) = &self.infos[&key.0][key.1];
                    let what =
                        || format!("{}: {} CameraInfo at log time {t} ns", bag.display(), key.0);
                    let m = cdr::camera_info(data).with_context(what)?;
                    let info = CameraInfo {
                        width: m.width,
                        height: m.height,
                        distortion_model: m.distortion_model,
                        d: m.d,
                        k: m.k,
                        p: m.p,
                    };
                    with_info.insert(key.clone(), camera.with_info(&info).with_context(what)?);
                }
            }
            let frame_id = f.header.frame_id.trim_start_matches('/').to_string();
            let pose = match poses.get(&frame_id) {
                Some(p) => *p,
                None => {
                    let p = chain(&tf, &camera.base_frame, &frame_id)
                        .transpose()
                        .with_context(|| format!("{}: /tf_static", bag.display()))?;
                    poses.insert(frame_id.clone(), p);
                    p
                }
            };
            let intrinsics = match &info {
                Some((topic, _)) => format!("intrinsics from {topic} (CameraInfo)"),
                None => "intrinsics from the camera file".to_string(),
            };
            let extrinsic = match &pose {
                Some(_) => format!(
                    "extrinsic from /tf_static ({} → {frame_id})",
                    camera.base_frame
                ),
                None => "extrinsic from the camera file".to_string(),
            };
            bags.sources
                .entry((bag.to_path_buf(), f.topic.clone()))
                .or_default()
                .insert(format!("{intrinsics}, {extrinsic}"));
            let key = (info, pose.is_some().then_some(frame_id));
            if key == (None, None) {
                continue;
            }
            let view = *views.entry(key).or_insert_with_key(|(info, _)| {
                let c = info.as_ref().map_or(camera, |k| &with_info[k]);
                bags.views.push(match pose {
                    Some(p) => c.with_pose(p),
                    None => c.clone(),
                });
                bags.views.len() - 1
            });
            f.view = Some(view);
        }
        Ok(())
    }
}

/// The pose of `frame` in `base` from static transforms keyed by child frame; `None` when the
/// two are not connected.
fn chain(tf: &HashMap<String, cdr::Transform>, base: &str, frame: &str) -> Option<Result<Pose>> {
    // each frame's pose in the root of its tree, walking up the parents
    let to_root = |start: &str| -> Result<(String, Pose)> {
        let (mut at, mut pose) = (start.to_string(), Pose::IDENTITY);
        for _ in 0..=tf.len() {
            let Some(t) = tf.get(&at) else {
                return Ok((at, pose));
            };
            let step = Pose::new(t.translation, t.rotation)
                .with_context(|| format!("{} → {}", t.parent, t.child))?;
            pose = step.then(&pose);
            at = t.parent.trim_start_matches('/').to_string();
        }
        bail!("a cycle in the transforms through {start}")
    };
    let run = || -> Result<Option<Pose>> {
        let (root_b, base_in_root) = to_root(base)?;
        let (root_f, frame_in_root) = to_root(frame)?;
        Ok(
            (root_b == root_f && (tf.contains_key(frame) || tf.contains_key(base)))
                .then(|| base_in_root.inverse().then(&frame_in_root)),
        )
    };
    run().transpose()
}

/// The ground projection of a scoring job: its bag frame's camera, or the camera file's.
pub struct BagGround<'a> {
    pub bags: &'a Bags,
    pub grounds: &'a Grounds,
}

impl Ground for BagGround<'_> {
    fn projection(&self, job: &Job, width: u32, height: u32) -> Result<std::sync::Arc<Projection>> {
        let view = self.bags.frame(job).and_then(|f| f.view);
        self.grounds
            .projection(view.map(|v| (v, &self.bags.views[v])), width, height)
    }
}

/// Applies --start/--end/--every and names the jobs (file order kept).
fn name_jobs(
    path: &Path,
    out: &Path,
    mut found: Vec<BagFrame>,
    first_log: u64,
    opts: &BagOptions,
    frames: &mut HashMap<PathBuf, BagFrame>,
    arg: usize,
) -> Vec<Job> {
    let secs = |f: &BagFrame| (f.log_time - first_log.min(f.log_time)) as f64 * 1e-9;
    found.retain(|f| {
        opts.start.is_none_or(|s| secs(f) >= s) && opts.end.is_none_or(|e| secs(f) < e)
    });
    // log order decides both --every and the -1, -2 suffixes; the sort is stable (file order on
    // equal log times)
    let mut order: Vec<usize> = (0..found.len()).collect();
    order.sort_by_key(|&i| found[i].log_time);
    let every = opts.every.max(1);
    let mut seen_per_topic: HashMap<&str, usize> = HashMap::new();
    let mut taken: HashMap<(&str, i64), usize> = HashMap::new();
    let mut names: Vec<Option<PathBuf>> = vec![None; found.len()];
    let stem = path
        .file_stem()
        .map(PathBuf::from)
        .unwrap_or_else(|| "bag".into());
    for &i in &order {
        let f = &found[i];
        let n = seen_per_topic.entry(&f.topic).or_insert(0);
        *n += 1;
        if !(*n - 1).is_multiple_of(every) {
            continue;
        }
        let dup = taken.entry((&f.topic, f.header.stamp_ns())).or_insert(0);
        let suffix = if *dup == 0 {
            String::new()
        } else {
            format!("-{dup}")
        };
        *dup += 1;
        names[i] = Some(
            out.join(&stem)
                .join(topic_dir(&f.topic))
                .join(format!("{}{suffix}", f.header.stamp_ns())),
        );
    }
    let mut jobs = vec![];
    for (f, name) in found.into_iter().zip(names) {
        if let Some(output_stem) = name {
            jobs.push(Job {
                input: PathBuf::from(format!(
                    "{}#{}@{}",
                    path.display(),
                    f.topic,
                    f.header.stamp_ns()
                )),
                output_stem: output_stem.clone(),
                arg,
            });
            frames.insert(output_stem, f);
        }
    }
    jobs
}

impl Bags {
    /// The bag message a job scores, if it is one.
    pub fn frame(&self, job: &Job) -> Option<&BagFrame> {
        self.frames.get(&job.output_stem)
    }

    pub fn is_empty(&self) -> bool {
        self.bags.is_empty()
    }
}

/// Decodes a message's pixels to 8-bit RGB.
fn pixels(kind: Kind, data: &[u8]) -> Result<RgbImage> {
    match kind {
        Kind::Raw => raw_pixels(&cdr::image(data)?),
        Kind::Compressed => {
            let c = cdr::compressed_image(data)?;
            let f = c.format.to_ascii_lowercase();
            if !(f.contains("jpeg") || f.contains("jpg") || f.contains("png")) {
                bail!(
                    "compressed format {:?}: travpro reads jpeg and png",
                    c.format
                );
            }
            preprocess::decode_bytes(c.data)
        }
    }
}

/// Converts a raw `sensor_msgs/Image` to RGB8 (rows may be padded: `step` ≥ width · channels).
pub fn raw_pixels(img: &cdr::Image) -> Result<RgbImage> {
    let ch = match img.encoding.as_str() {
        "rgb8" | "bgr8" => 3,
        "rgba8" | "bgra8" => 4,
        "mono8" => 1,
        e => bail!(
            "encoding {e:?} is not supported (travpro reads {})",
            ENCODINGS.join(", ")
        ),
    };
    let (w, h) = (img.width, img.height);
    if w == 0 || h == 0 || w > preprocess::MAX_SIDE || h > preprocess::MAX_SIDE {
        bail!(
            "image of {w}×{h} pixels: need 1 to {} a side",
            preprocess::MAX_SIDE
        );
    }
    let row = w as usize * ch;
    let step = img.step as usize;
    if step < row {
        bail!(
            "step {step} is shorter than a row of {w} {} pixels ({row} bytes)",
            img.encoding
        );
    }
    let need = step * (h as usize - 1) + row; // ≤ 2^32 · 2^14: no overflow in usize (64-bit)
    if img.data.len() < need {
        bail!(
            "{} bytes of pixel data, {need} needed for {w}×{h} at step {step}",
            img.data.len()
        );
    }
    let mut rgb = Vec::with_capacity(w as usize * h as usize * 3);
    for y in 0..h as usize {
        let r = &img.data[y * step..y * step + row];
        for p in r.chunks_exact(ch) {
            match img.encoding.as_str() {
                "rgb8" | "rgba8" => rgb.extend_from_slice(&p[..3]),
                "bgr8" | "bgra8" => rgb.extend_from_slice(&[p[2], p[1], p[0]]),
                _ => rgb.extend_from_slice(&[p[0], p[0], p[0]]),
            }
        }
    }
    RgbImage::from_raw(w, h, rgb).ok_or_else(|| anyhow!("internal: pixel buffer size"))
}

/// Fetches message bytes in job order: a chunk is decompressed once for all its jobs of a batch;
/// a linear read goes on from where the last batch stopped (jobs come in file order).
struct Cursor<'a> {
    bag: &'a Bag,
    chunk: Option<(usize, Vec<Vec<u8>>)>,
    linear: Option<(usize, MessageStream<'a>)>,
}

impl<'a> Cursor<'a> {
    fn new(bag: &'a Bag) -> Cursor<'a> {
        Cursor {
            bag,
            chunk: None,
            linear: None,
        }
    }

    fn fetch(&mut self, loc: Loc) -> Result<Vec<u8>> {
        match loc {
            Loc::Chunk(c, i) => {
                if self.chunk.as_ref().is_none_or(|(k, _)| *k != c) {
                    let (summary, chunks) = self.bag.summary.as_ref().expect("chunk loc");
                    let msgs = summary
                        .stream_chunk(&self.bag.map, &chunks[c])?
                        .map(|m| m.map(|m| m.data.into_owned()))
                        .collect::<mcap::McapResult<Vec<_>>>()?;
                    self.chunk = Some((c, msgs));
                }
                let (_, msgs) = self.chunk.as_ref().expect("just set");
                msgs.get(i)
                    .cloned()
                    .ok_or_else(|| anyhow!("message {i} of chunk {c} is gone"))
            }
            Loc::Linear(i) => {
                if self.linear.as_ref().is_none_or(|(next, _)| *next > i) {
                    let s = MessageStream::new_with_options(
                        &self.bag.map,
                        Options::IgnoreEndMagic.into(),
                    )?;
                    self.linear = Some((0, s));
                }
                let (next, stream) = self.linear.as_mut().expect("just set");
                loop {
                    let m = stream
                        .next()
                        .ok_or_else(|| anyhow!("message {i} is gone"))??;
                    *next += 1;
                    if *next - 1 == i {
                        return Ok(m.data.into_owned());
                    }
                }
            }
        }
    }
}

/// The score driver's decoder for a run with bags: bag jobs are fetched from their bag, image
/// files decoded as `score` always does.
pub struct BagDecoder<'a> {
    bags: &'a Bags,
    cursors: Vec<Cursor<'a>>,
}

impl<'a> BagDecoder<'a> {
    pub fn new(bags: &'a Bags) -> BagDecoder<'a> {
        BagDecoder {
            bags,
            cursors: bags.bags.iter().map(Cursor::new).collect(),
        }
    }
}

impl Decode for BagDecoder<'_> {
    fn decode(&mut self, jobs: &[Job]) -> Vec<Result<RgbImage>> {
        // bytes in order (sequential: the cursors are stateful), pixels in parallel
        let fetched: Vec<Option<(Kind, Result<Vec<u8>>)>> = jobs
            .iter()
            .map(|j| {
                self.bags
                    .frame(j)
                    .map(|f| (f.kind, self.cursors[f.bag].fetch(f.loc)))
            })
            .collect();
        jobs.par_iter()
            .zip(fetched)
            .map(|(j, f)| match f {
                None => preprocess::decode_rgb(&j.input),
                Some((kind, bytes)) => bytes.and_then(|b| pixels(kind, &b)),
            })
            .collect()
    }
}

/// `--mcap-out`: the maps of every scored bag message, as ROS 2 messages beside the camera's.
pub struct BagWriter<'a> {
    bags: &'a Bags,
    path: PathBuf,
    tmp: PathBuf,
    writer: Option<mcap::Writer<std::io::BufWriter<std::fs::File>>>,
    schemas: (u16, u16, u16),
    channels: HashMap<String, u16>,
    sequence: u32,
    overlay: super::output::OverlayOptions,
}

impl<'a> BagWriter<'a> {
    /// Creates `path` (through a temporary file); overlays are drawn with `overlay`, as the
    /// `.png` files are.
    pub fn create(
        path: &Path,
        bags: &'a Bags,
        overlay: super::output::OverlayOptions,
    ) -> Result<BagWriter<'a>> {
        let dir = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
        let file = std::fs::File::create(&tmp)
            .with_context(|| format!("{}: cannot create (--mcap-out)", path.display()))?;
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile("ros2")
            .library(concat!("travpro ", env!("CARGO_PKG_VERSION")))
            .create(std::io::BufWriter::new(file))?;
        let image = writer.add_schema(IMAGE, "ros2msg", cdr::IMAGE_SCHEMA.as_bytes())?;
        let compressed = writer.add_schema(
            COMPRESSED_IMAGE,
            "ros2msg",
            cdr::COMPRESSED_IMAGE_SCHEMA.as_bytes(),
        )?;
        let grid = writer.add_schema(
            OCCUPANCY_GRID,
            "ros2msg",
            cdr::OCCUPANCY_GRID_SCHEMA.as_bytes(),
        )?;
        Ok(BagWriter {
            bags,
            path: path.to_path_buf(),
            tmp,
            writer: Some(writer),
            schemas: (image, compressed, grid),
            channels: HashMap::new(),
            sequence: 0,
            overlay,
        })
    }

    fn channel(&mut self, topic: String, schema: u16) -> Result<u16> {
        if let Some(&c) = self.channels.get(&topic) {
            return Ok(c);
        }
        let w = self.writer.as_mut().expect("open");
        let c = w.add_channel(schema, &topic, "cdr", &BTreeMap::new())?;
        self.channels.insert(topic, c);
        Ok(c)
    }

    fn put(&mut self, topic: String, schema: u16, log_time: u64, data: &[u8]) -> Result<()> {
        let channel_id = self.channel(topic, schema)?;
        self.sequence += 1;
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time,
            publish_time: log_time,
        };
        self.writer
            .as_mut()
            .expect("open")
            .write_to_known_channel(&header, data)?;
        Ok(())
    }

    /// Finishes the file and renames it into place.
    pub fn finish(mut self) -> Result<()> {
        let mut w = self.writer.take().expect("open");
        w.finish()?;
        let f = w.into_inner().into_inner().map_err(|e| e.into_error())?;
        f.sync_data().ok();
        std::fs::rename(&self.tmp, &self.path)
            .with_context(|| format!("renaming into {}", self.path.display()))
    }
}

impl Drop for BagWriter<'_> {
    fn drop(&mut self) {
        if self.writer.is_some() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// The costmap as `nav_msgs/msg/OccupancyGrid`: the image's stamp, in the base frame, origin at
/// cell (0, 0)'s corner on the ground.
pub fn occupancy_grid(image: &cdr::Header, bev: &Bev, camera: &Camera) -> Vec<u8> {
    let g = &camera.grid;
    cdr::write_occupancy_grid(&cdr::OccupancyGrid {
        header: cdr::Header {
            frame_id: camera.base_frame.clone(),
            ..image.clone()
        },
        map_load_time: (image.sec, image.nanosec),
        resolution: g.resolution as f32,
        width: bev.cols as u32,
        height: bev.rows as u32,
        origin_position: [g.x0, g.y0, g.ground_z],
        origin_orientation: [0.0, 0.0, 0.0, 1.0],
        data: &bev.cost,
    })
}

fn map_image(header: &cdr::Header, map: &[f32], h: usize, w: usize) -> Vec<u8> {
    let data: Vec<u8> = map.iter().flat_map(|v| v.to_le_bytes()).collect();
    cdr::write_image(&cdr::Image {
        header: header.clone(),
        height: h as u32,
        width: w as u32,
        encoding: "32FC1".into(),
        is_bigendian: 0,
        step: (w * 4) as u32,
        data: &data,
    })
}

impl Sink for BagWriter<'_> {
    fn scored(
        &mut self,
        job: &Job,
        original: &RgbImage,
        maps: &Maps,
        ground: Option<(&Bev, &Projection)>,
    ) -> Result<()> {
        let Some(f) = self.bags.frame(job).cloned() else {
            return Ok(());
        };
        let (image, compressed, grid) = self.schemas;
        if let Some((bev, p)) = ground {
            let msg = occupancy_grid(&f.header, bev, p.camera());
            self.put(
                format!("{}/travpro/costmap", f.topic),
                grid,
                f.log_time,
                &msg,
            )?;
        }
        let (h, w) = (maps.grid_h, maps.grid_w);
        let t = &f.topic;
        self.put(
            format!("{t}/travpro/preference"),
            image,
            f.log_time,
            &map_image(&f.header, &maps.preference, h, w),
        )?;
        self.put(
            format!("{t}/travpro/nonground"),
            image,
            f.log_time,
            &map_image(&f.header, &maps.nonground, h, w),
        )?;
        let png =
            super::output::png_bytes(&super::output::overlay_with(original, maps, &self.overlay))?;
        let msg = cdr::write_compressed_image(&cdr::CompressedImage {
            header: f.header.clone(),
            format: "png".into(),
            data: &png,
        });
        self.put(format!("{t}/travpro/overlay"), compressed, f.log_time, &msg)
    }
}

/// One message of an MCAP file as [`read_all`] gives it.
#[derive(Clone, Debug)]
pub struct Record {
    pub topic: String,
    pub schema: String,
    pub log_time: u64,
    pub data: Vec<u8>,
}

/// Every message of an MCAP file (an `--mcap-out` file, say) in file order.
pub fn read_all(path: &Path) -> Result<Vec<Record>> {
    let bytes = std::fs::read(path).with_context(|| format!("{}: cannot read", path.display()))?;
    let mut out = vec![];
    for m in MessageStream::new(&bytes)? {
        let m = m?;
        let schema = m
            .channel
            .schema
            .as_ref()
            .map(|s| s.name.clone())
            .unwrap_or_default();
        out.push(Record {
            topic: m.channel.topic.clone(),
            schema,
            log_time: m.log_time,
            data: m.data.into_owned(),
        });
    }
    Ok(out)
}
