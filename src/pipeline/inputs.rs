//! Input discovery (files and directories, recursive, sorted) and output naming:
//! `OUT/<path relative to the input root>/<stem>.<kind>`.

use anyhow::{bail, Result};
use std::collections::BTreeMap;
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
}

fn has_extension(p: &Path, exts: &[&str]) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| exts.contains(&e.to_ascii_lowercase().as_str()))
}

/// Expands inputs into jobs. A file maps to `OUT/<stem>`; a directory's images map to
/// `OUT/<path below the directory>/<stem>`. Two inputs with one output stem are an error
/// before any work. Unreadable directory entries are reported in the second value.
pub fn collect(inputs: &[PathBuf], out: &Path) -> Result<(Vec<Job>, Vec<String>)> {
    collect_with(inputs, out, IMAGE_EXTENSIONS)
}

/// [`collect`] for files with the given extensions (lower case, without the dot).
pub fn collect_with(
    inputs: &[PathBuf],
    out: &Path,
    extensions: &[&str],
) -> Result<(Vec<Job>, Vec<String>)> {
    let mut jobs = Vec::new();
    let mut problems = Vec::new();
    for input in inputs {
        if input.is_dir() {
            let mut found: Vec<PathBuf> = Vec::new();
            for entry in walkdir::WalkDir::new(input)
                .follow_links(true)
                .sort_by_file_name()
            {
                match entry {
                    Ok(e) if e.file_type().is_file() && has_extension(e.path(), extensions) => {
                        found.push(e.into_path())
                    }
                    Ok(_) => {}
                    Err(e) => {
                        problems.push(format!("{}: {e}", e.path().unwrap_or(input).display()))
                    }
                }
            }
            for f in found {
                let rel = f.strip_prefix(input).unwrap_or(&f);
                let stem = rel.with_extension("");
                jobs.push(Job {
                    output_stem: out.join(stem),
                    input: f,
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
            });
        } else {
            bail!("{}: no such file or directory", input.display());
        }
    }
    let mut seen: BTreeMap<&Path, &Path> = BTreeMap::new();
    for j in &jobs {
        if let Some(prev) = seen.insert(&j.output_stem, &j.input) {
            bail!(
                "{} and {} would both write {}.*; rename one or score them into different output directories",
                prev.display(),
                j.input.display(),
                j.output_stem.display()
            );
        }
    }
    Ok((jobs, problems))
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
/// what was left out on stderr.
pub fn select(
    mut jobs: Vec<Job>,
    out: &Path,
    shard: Option<Shard>,
    skip_existing: Option<&[&str]>,
) -> Vec<Job> {
    let found = jobs.len();
    if let Some(sh) = shard {
        jobs.retain(|j| sh.keeps(j, out));
        eprintln!(
            "travpro: shard {}/{}: {} of {found} inputs",
            sh.index,
            sh.count,
            jobs.len()
        );
    }
    if let Some(kinds) = skip_existing {
        let before = jobs.len();
        jobs.retain(|j| !kinds.iter().all(|k| j.output(k).is_file()));
        if before > jobs.len() {
            eprintln!(
                "travpro: --skip-existing: {} of {before} inputs already done",
                before - jobs.len()
            );
        }
    }
    jobs
}
