//! Input discovery (files and directories, recursive, sorted) and output naming:
//! `OUT/<path relative to the input root>/<stem>.<kind>`, or, with more than one directory
//! argument, `OUT/<the directory's own name>/<path relative to it>/<stem>.<kind>`.
//!
//! Outputs never destroy inputs: an output directory that is an input directory, or an output
//! file that is an input file, is refused before any work ([`refuse_overwrite`],
//! [`refuse_output_is_input`]); walking a directory skips the output directory and every file
//! travpro writes (`*.preference.npy`, `*.nonground.npy`, `*.features.npy`, `*.teacher.npy`,
//! `*.alpha.npy`, and overlays, which carry a `Software: travpro` PNG text chunk).

use anyhow::{bail, Result};
use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

/// Extensions `score` picks up when walking a directory (files named explicitly are always tried).
pub const IMAGE_EXTENSIONS: &[&str] = &["png", "jpg", "jpeg"];

/// Extensions `teacher` and `teacher-norm` pick up when walking a directory.
pub const TOKEN_EXTENSIONS: &[&str] = &["safetensors", "npy"];

/// One image to score and where its outputs go (without the `.kind.ext` suffix).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Job {
    pub input: PathBuf,
    /// `OUT/<rel dir>/<stem>`
    pub output_stem: PathBuf,
    /// index of the command-line input argument (file or directory) the job came from
    pub arg: usize,
}

/// Suffixes of the `.npy` files travpro writes: never picked up as inputs when walking.
pub const OUTPUT_SUFFIXES: &[&str] = &[
    ".preference.npy",
    ".nonground.npy",
    ".features.npy",
    ".teacher.npy",
    ".alpha.npy",
];

/// The PNG text chunk (keyword, value prefix) that marks a travpro overlay (and every PNG
/// travpro writes).
pub const OVERLAY_MARK: (&str, &str) = ("Software", "travpro");

/// The second text chunk (keyword, value) of a non-ground mask `travpro pairs` wrote: image walks
/// skip it (it carries [`OVERLAY_MARK`] too), `grid-masks` takes it.
pub const NONGROUND_MASK_MARK: (&str, &str) = ("travpro", "nonground mask");

/// What a PNG's travpro text chunks say it is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PngMark {
    /// not a PNG travpro wrote (or not a readable PNG)
    None,
    Overlay,
    NongroundMask,
}

/// Whether `p` is a file travpro wrote: an output `.npy` suffix, or a PNG with the overlay mark.
pub fn is_travpro_output(p: &Path) -> bool {
    let name = p
        .file_name()
        .map(|n| n.to_string_lossy().to_ascii_lowercase());
    let Some(name) = name else { return false };
    if OUTPUT_SUFFIXES.iter().any(|s| name.ends_with(s)) {
        return true;
    }
    name.ends_with(".png") && png_mark(p) != PngMark::None
}

/// Reads a PNG's header and text chunks for travpro's marks.
pub fn png_mark(p: &Path) -> PngMark {
    let Ok(f) = std::fs::File::open(p) else {
        return PngMark::None;
    };
    let dec = png::Decoder::new(std::io::BufReader::new(f));
    let Ok(reader) = dec.read_info() else {
        return PngMark::None;
    };
    let text = &reader.info().uncompressed_latin1_text;
    let has = |(k, v): (&str, &str)| text.iter().any(|t| t.keyword == k && t.text.starts_with(v));
    if !has(OVERLAY_MARK) {
        PngMark::None
    } else if has(NONGROUND_MASK_MARK) {
        PngMark::NongroundMask
    } else {
        PngMark::Overlay
    }
}

/// The canonical form of `p`, or `p` itself where it does not exist.
fn canonical(p: &Path) -> PathBuf {
    p.canonicalize().unwrap_or_else(|_| p.to_path_buf())
}

/// A directory argument's own name (`tokens/siteA/` → `siteA`, `.` → the current directory's).
fn dir_name(dir: &Path) -> Result<PathBuf> {
    let c = canonical(dir);
    match dir
        .file_name()
        .filter(|n| *n != "." && *n != "..")
        .or(c.file_name())
    {
        Some(n) => Ok(PathBuf::from(n)),
        None => bail!(
            "{}: a directory without a name cannot be one of several input directories",
            dir.display()
        ),
    }
}

fn has_extension(p: &Path, exts: &[&str]) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| exts.contains(&e.to_ascii_lowercase().as_str()))
}

/// Expands inputs into jobs. A file maps to `OUT/<stem>`; a directory's images map to
/// `OUT/<path below the directory>/<stem>`, or with more than one directory argument to
/// `OUT/<directory name>/<path below it>/<stem>`. Two inputs with one output stem, two directory
/// arguments with one name, and `out` equal to an input directory are errors before any work.
/// Walks skip `out` and travpro's own outputs ([`is_travpro_output`]). Unreadable directory
/// entries are reported in the second value.
pub fn collect(inputs: &[PathBuf], out: &Path) -> Result<(Vec<Job>, Vec<String>)> {
    collect_with(inputs, out, IMAGE_EXTENSIONS)
}

/// [`collect`] for files with the given extensions (lower case, without the dot).
pub fn collect_with(
    inputs: &[PathBuf],
    out: &Path,
    extensions: &[&str],
) -> Result<(Vec<Job>, Vec<String>)> {
    collect_filtered(inputs, out, extensions, false)
}

/// [`collect_with`] for `grid-masks`: PNG masks, the non-ground masks `travpro pairs` wrote
/// included (other travpro outputs are still skipped).
pub fn collect_masks(inputs: &[PathBuf], out: &Path) -> Result<(Vec<Job>, Vec<String>)> {
    collect_filtered(inputs, out, &["png"], true)
}

/// Every entry below `top` (links followed), sorted by file name, never entering the folder whose
/// canonical path is `skip` (an output folder inside the inputs).
pub fn walk_sorted(
    top: &Path,
    skip: Option<PathBuf>,
) -> impl Iterator<Item = walkdir::Result<walkdir::DirEntry>> {
    walkdir::WalkDir::new(top)
        .follow_links(true)
        .sort_by_file_name()
        .into_iter()
        .filter_entry(move |e| {
            e.depth() == 0
                || !e.file_type().is_dir()
                || skip.is_none()
                || e.path().canonicalize().ok() != skip
        })
}

fn collect_filtered(
    inputs: &[PathBuf],
    out: &Path,
    extensions: &[&str],
    keep_masks: bool,
) -> Result<(Vec<Job>, Vec<String>)> {
    let skipped =
        |p: &Path| is_travpro_output(p) && !(keep_masks && png_mark(p) == PngMark::NongroundMask);
    let mut jobs = Vec::new();
    let mut problems = Vec::new();
    let out_c = out.canonicalize().ok();
    let dirs: Vec<&PathBuf> = inputs.iter().filter(|p| p.is_dir()).collect();
    for d in &dirs {
        if out_c.is_some() && d.canonicalize().ok() == out_c {
            bail!(
                "the output directory {} is the input directory {}: outputs would be written among \
                 (and over) the inputs; choose another output directory",
                out.display(),
                d.display()
            );
        }
    }
    let prefix_names = dirs.len() > 1;
    if prefix_names {
        let mut names: BTreeMap<PathBuf, &Path> = BTreeMap::new();
        for d in &dirs {
            if let Some(prev) = names.insert(dir_name(d)?, d) {
                bail!(
                    "input directories {} and {} have the same name: their outputs would mix in {}; \
                     rename one or run them into different output directories",
                    prev.display(),
                    d.display(),
                    out.join(dir_name(d)?).display()
                );
            }
        }
    }
    for (arg, input) in inputs.iter().enumerate() {
        if input.is_dir() {
            let mut found: Vec<PathBuf> = Vec::new();
            // the output directory (e.g. `-o IN/out IN`) is never walked
            for entry in walk_sorted(input, out_c.clone()) {
                match entry {
                    Ok(e)
                        if e.file_type().is_file()
                            && has_extension(e.path(), extensions)
                            && !skipped(e.path()) =>
                    {
                        found.push(e.into_path())
                    }
                    Ok(_) => {}
                    Err(e) => {
                        problems.push(format!("{}: {e}", e.path().unwrap_or(input).display()))
                    }
                }
            }
            let base = if prefix_names {
                out.join(dir_name(input)?)
            } else {
                out.to_path_buf()
            };
            for f in found {
                let rel = f.strip_prefix(input).unwrap_or(&f);
                let stem = rel.with_extension("");
                jobs.push(Job {
                    output_stem: base.join(stem),
                    input: f,
                    arg,
                });
            }
        } else if input.exists() {
            let stem = input
                .file_stem()
                .map(PathBuf::from)
                .unwrap_or_else(|| PathBuf::from("image"));
            jobs.push(Job {
                output_stem: out.join(stem),
                input: input.clone(),
                arg,
            });
        } else {
            bail!("{}: no such file or directory", input.display());
        }
    }
    let mut seen: BTreeMap<&Path, &Path> = BTreeMap::new();
    for j in &jobs {
        if let Some(prev) = seen.insert(&j.output_stem, &j.input) {
            bail!(
                "{} and {} would both write {}.*; rename one or run them into different output directories",
                prev.display(),
                j.input.display(),
                j.output_stem.display()
            );
        }
    }
    Ok((jobs, problems))
}

/// Refuses, before any work, a run in which one of the outputs (`stem` + each of `kinds`, and
/// each of `extra`) is one of the jobs' input files: outputs never replace inputs.
pub fn refuse_overwrite(jobs: &[Job], kinds: &[&str], extra: &[PathBuf]) -> Result<()> {
    let existing: Vec<(PathBuf, &Path)> = jobs
        .iter()
        .flat_map(|j| kinds.iter().map(move |k| (j.output(k), j.input.as_path())))
        .chain(extra.iter().map(|p| (p.clone(), p.as_path())))
        .filter(|(p, _)| p.exists())
        .collect();
    if existing.is_empty() {
        return Ok(());
    }
    let inputs: HashSet<PathBuf> = jobs.iter().map(|j| canonical(&j.input)).collect();
    for (p, from) in existing {
        if inputs.contains(&canonical(&p)) {
            bail!(
                "{} would be written over the input {}{}; choose another output directory",
                p.display(),
                p.display(),
                if from != p {
                    format!(" (as an output of {})", from.display())
                } else {
                    String::new()
                }
            );
        }
    }
    Ok(())
}

/// Refuses, before any work, an output file that is one of `inputs` (`what` names the option).
pub fn refuse_output_is_input(output: &Path, inputs: &[&Path]) -> Result<()> {
    if !output.exists() {
        return Ok(());
    }
    let o = canonical(output);
    for i in inputs {
        if canonical(i) == o {
            bail!(
                "the output {} is also an input ({}): it would be written over; choose another output",
                output.display(),
                i.display()
            );
        }
    }
    Ok(())
}

/// `--shard K/N`: job `j` belongs to shard `fnv1a64(path of j below OUT) mod N`, a split that is
/// stable over runs and machines and needs no coordinator.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    pub index: u64,
    pub count: u64,
}

impl std::str::FromStr for Shard {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Shard> {
        let (k, n) = s
            .split_once('/')
            .ok_or_else(|| anyhow::anyhow!("--shard {s:?}: expected K/N, e.g. 0/4"))?;
        let (index, count): (u64, u64) = (
            k.trim()
                .parse()
                .map_err(|_| anyhow::anyhow!("--shard {s:?}: K is not a number"))?,
            n.trim()
                .parse()
                .map_err(|_| anyhow::anyhow!("--shard {s:?}: N is not a number"))?,
        );
        if count == 0 || index >= count {
            bail!("--shard {s:?}: need 0 <= K < N (shards are numbered from 0)");
        }
        Ok(Shard { index, count })
    }
}

impl Shard {
    pub fn keeps(&self, job: &Job, out: &Path) -> bool {
        let rel = job
            .output_stem
            .strip_prefix(out)
            .unwrap_or(&job.output_stem);
        let key = rel.to_string_lossy().replace('\\', "/");
        crate::seed::fnv1a64(&key) % self.count == self.index
    }
}

impl Job {
    /// `stem` + `kind`, e.g. `OUT/a/b` + `.preference.npy`.
    pub fn output(&self, kind: &str) -> PathBuf {
        let mut s = self.output_stem.as_os_str().to_owned();
        s.push(kind);
        PathBuf::from(s)
    }
}

/// Applies `--shard` and `--skip-existing` (jobs whose outputs of every `kind` exist) and says
/// what was left out on stderr (`verb`: what the command does, e.g. "score").
pub fn select(
    mut jobs: Vec<Job>,
    out: &Path,
    shard: Option<Shard>,
    skip_existing: Option<&[&str]>,
    verb: &str,
) -> Vec<Job> {
    let found = jobs.len();
    if let Some(sh) = shard {
        jobs.retain(|j| sh.keeps(j, out));
        eprintln!(
            "travpro: shard {}/{}: {} of {}",
            sh.index,
            sh.count,
            jobs.len(),
            count(found, "input")
        );
    }
    if let Some(kinds) = skip_existing {
        let before = jobs.len();
        jobs.retain(|j| !kinds.iter().all(|k| j.output(k).is_file()));
        if jobs.is_empty() && before > 0 {
            eprintln!(
                "travpro: --skip-existing: all {} already done: nothing to {verb}",
                count(before, "input")
            );
        } else if before > jobs.len() {
            eprintln!(
                "travpro: --skip-existing: {} of {} already done",
                before - jobs.len(),
                count(before, "input")
            );
        }
    }
    jobs
}

/// `n` and `noun`, plural when `n != 1`: "1 image", "3 images".
pub fn count(n: usize, noun: &str) -> String {
    if n == 1 {
        format!("1 {noun}")
    } else {
        format!("{n} {noun}s")
    }
}

/// A failure message that names `path` once: `msg` as it is when it already starts with the path,
/// else `path: msg`.
pub fn with_path(path: &Path, msg: &str) -> String {
    let p = path.display().to_string();
    if msg.starts_with(&p) {
        msg.to_string()
    } else {
        format!("{p}: {msg}")
    }
}
