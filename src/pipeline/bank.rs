//! The driver behind `travpro bank`: token files (as `teacher`/`teacher-norm` read them, with the
//! same ground-mask naming rule) streamed through `model::bank::kmeans`, and the partial bank
//! file that `fit-teacher` completes.
//!
//! Memory: one chunk of tokens (raw and normalised, chunk × C × 4 bytes each), one byte per token
//! of ground mask for every file (masks are read once, up front, so that a missing mask fails
//! before any work), the bank and its f64 sums (K × C × 12 bytes), the K farthest tokens
//! (K × C × 4) and, with k-means++, the sample (sample × C × 4 bytes, 2.7 GB at the default
//! 262,144 tokens of C = 2560) and its distances to the candidates.

use super::inputs::{self, Job};
use super::teacher::{check_channels, mask_path};
use super::tokens::{read_mask, TokenFile};
use crate::gpu::Gpu;
use crate::model::bank::{
    normalize_tokens, stats_hash, Init, KMeansOptions, KMeansResult, TokenStream,
};
use crate::model::weights::TensorFile;
use crate::model::Bank;
use anyhow::{anyhow, bail, Context, Result};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// What a missing ground mask means.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum MissingMask {
    /// every token of the file is ground (close-up images)
    Ground,
    /// the run fails (exit 2, nothing written)
    #[default]
    Error,
}

/// Token files under `inputs` (files or directories walked for .safetensors/.npy), less any under
/// the ground-mask directory.
pub fn token_jobs(inputs: &[PathBuf], masks: Option<&Path>) -> Result<Vec<Job>> {
    if let Some(m) = masks {
        if !m.is_dir() {
            bail!("--ground-masks {}: not a directory", m.display());
        }
    }
    let (mut jobs, problems) =
        inputs::collect_with(inputs, Path::new(""), inputs::TOKEN_EXTENSIONS)?;
    if let Some(p) = problems.first() {
        bail!("{p}");
    }
    if let Some(m) = masks.and_then(|m| m.canonicalize().ok()) {
        jobs.retain(|j| !j.input.canonicalize().is_ok_and(|p| p.starts_with(&m)));
    }
    if jobs.is_empty() {
        bail!("no token files found in the inputs");
    }
    Ok(jobs)
}

/// Token files and their ground flags, all or nothing: every file opens, has width `c` (or the
/// first file's), and has its mask (or `missing` says what a missing one means).
pub struct TokenSet {
    pub files: Vec<TokenFile>,
    /// per file: ground flags per token (`None`: every token counts)
    pub ground: Vec<Option<Vec<bool>>>,
}

impl TokenSet {
    pub fn open(
        jobs: &[Job],
        masks: Option<&Path>,
        missing: MissingMask,
        c: Option<(usize, &str)>,
    ) -> Result<TokenSet> {
        let mut files = Vec::new();
        for j in jobs {
            files.push(TokenFile::open(&j.input)?);
        }
        let (c, of) = match c {
            Some((c, of)) => (c, of.to_string()),
            None => (
                files[0].channels(),
                format!("the first token file ({})", files[0].path.display()),
            ),
        };
        for f in &files {
            check_channels(f, c, &of)?;
        }
        let mut ground = Vec::new();
        for (j, f) in jobs.iter().zip(&files) {
            ground.push(match masks {
                Some(d) => {
                    let p = mask_path(d, j, Path::new(""));
                    if !p.exists() && missing == MissingMask::Ground {
                        None
                    } else if !p.exists() {
                        bail!(
                            "{}: no ground mask {} (--missing-mask ground counts every token of \
                             such files as ground)",
                            j.input.display(),
                            p.display()
                        );
                    } else {
                        Some(read_mask(&p)?.for_grid(f.grid_shape(), &p.display().to_string())?)
                    }
                }
                None => None,
            });
        }
        Ok(TokenSet { files, ground })
    }

    pub fn channels(&self) -> usize {
        self.files[0].channels()
    }
}

/// The ground tokens of a [`TokenSet`], standardised and ℓ2-normalised, in file order.
pub struct FileTokens<'a> {
    pub set: &'a TokenSet,
    pub mean: &'a [f32],
    pub std: &'a [f32],
}

impl TokenStream for FileTokens<'_> {
    fn channels(&self) -> usize {
        self.mean.len()
    }

    fn pass(&mut self, chunk: usize, f: &mut dyn FnMut(&[f32]) -> Result<()>) -> Result<()> {
        let c = self.mean.len();
        let chunk = chunk.max(1);
        let (mut raw, mut kept, mut out) = (Vec::new(), Vec::new(), Vec::with_capacity(chunk * c));
        for (file, ground) in self.set.files.iter().zip(&self.set.ground) {
            let n = file.n_tokens();
            let mut start = 0;
            while start < n {
                let count = (chunk - out.len() / c).min(n - start);
                file.read_tokens(start, count, &mut raw)?;
                let rows: &[f32] = match ground {
                    Some(g) => {
                        kept.clear();
                        for (i, row) in raw.chunks_exact(c).enumerate() {
                            if g[start + i] {
                                kept.extend_from_slice(row);
                            }
                        }
                        &kept
                    }
                    None => &raw,
                };
                normalize_tokens(rows, self.mean, self.std, &mut out);
                if out.len() == chunk * c {
                    f(&out)?;
                    out.clear();
                }
                start += count;
            }
        }
        if !out.is_empty() {
            f(&out)?;
        }
        Ok(())
    }
}

/// token_mean and token_std from a statistics file (`teacher-norm`'s output, or a bank).
pub fn read_stats(path: &Path) -> Result<(Vec<f32>, Vec<f32>)> {
    let f = TensorFile::read(path)?;
    let what = path.display();
    let get = |name: &str| {
        f.tensors.get(name).ok_or_else(|| {
            anyhow!("{what}: no tensor {name} (statistics come from `travpro teacher-norm`)")
        })
    };
    let (m, s) = (get("token_mean")?, get("token_std")?);
    if m.shape.len() != 1 || m.shape != s.shape {
        bail!(
            "{what}: token_mean {:?} and token_std {:?} must both be [C]",
            m.shape,
            s.shape
        );
    }
    if let Some(i) = m.data.iter().chain(&s.data).position(|v| !v.is_finite()) {
        bail!("{what}: statistics element {i} is not finite");
    }
    if let Some(i) = s.data.iter().position(|&v| v <= 0.0) {
        bail!(
            "{what}: token_std element {i} is {} (must be > 0)",
            s.data[i]
        );
    }
    Ok((m.data.clone(), s.data.clone()))
}

/// `--init FILE`: the tensor `bank` [K, C].
pub fn read_init(path: &Path) -> Result<(usize, usize, Vec<f32>)> {
    let f = TensorFile::read(path)?;
    let b = f
        .tensors
        .get("bank")
        .ok_or_else(|| anyhow!("{}: no tensor bank [K, C]", path.display()))?;
    if b.shape.len() != 2 || b.shape.contains(&0) {
        bail!(
            "{}: tensor bank: shape {:?}, expected [K, C]",
            path.display(),
            b.shape
        );
    }
    Ok((b.shape[0], b.shape[1], b.data.clone()))
}

/// Everything `travpro bank` was asked.
#[derive(Clone, Debug)]
pub struct BankRequest {
    pub stats: PathBuf,
    pub output: PathBuf,
    /// `None`: 256, or the K of `--init FILE`
    pub k: Option<usize>,
    pub iters: usize,
    pub tol: f64,
    /// `None`: k-means++
    pub init_file: Option<PathBuf>,
    pub seed: u64,
    pub sample: usize,
    pub ground_masks: Option<PathBuf>,
    pub missing_mask: MissingMask,
    pub chunk_tokens: usize,
    pub inputs: Vec<PathBuf>,
}

/// What a `bank` run did.
pub struct BankOutcome {
    pub bank: Bank,
    pub result: KMeansResult,
    pub files: usize,
    pub seconds: f64,
}

impl BankOutcome {
    /// Tokens per second of one assignment pass (the median iteration).
    pub fn tokens_per_second(&self) -> f64 {
        let mut s = self.result.seconds_per_iteration.clone();
        if s.is_empty() {
            return 0.0;
        }
        s.sort_by(f64::total_cmp);
        self.result.tokens as f64 / s[s.len() / 2].max(1e-12)
    }

    pub fn json(&self, output: &Path) -> serde_json::Value {
        let r = &self.result;
        let tps = self.tokens_per_second();
        serde_json::json!({
            "output": output.display().to_string(),
            "k": self.bank.k,
            "c": self.bank.c,
            "files": self.files,
            "tokens": r.tokens,
            "iterations": r.iterations,
            "inertia": r.inertia,
            "final_inertia": r.final_inertia,
            "counts": r.counts,
            "reseeded": r.reseeded.iter().map(|(i, k)| serde_json::json!({"iteration": i, "k": k})).collect::<Vec<_>>(),
            "seed": self.bank.metadata.get("seed"),
            "init": self.bank.metadata.get("init"),
            "stats_hash": self.bank.metadata.get("stats_hash"),
            "seconds": self.seconds,
            "tokens_per_second": tps,
            "gflops": 2.0 * (self.bank.k * self.bank.c) as f64 * tps / 1e9,
        })
    }
}

/// Runs `bank`: reads everything first (any failure: an error, nothing written), clusters, writes
/// the partial bank (`bank`, `token_mean`, `token_std`, `scores` = 0, `log_tau` = ln 0.1,
/// `counts`) with its metadata.
pub fn run_bank(
    gpu: Arc<Gpu>,
    req: &BankRequest,
    progress: &mut dyn FnMut(usize, f64),
) -> Result<BankOutcome> {
    let t0 = std::time::Instant::now();
    let (mean, std) = read_stats(&req.stats)?;
    let c = mean.len();
    let init = match &req.init_file {
        Some(p) => {
            let (k, ic, b) = read_init(p)?;
            if ic != c {
                bail!(
                    "{}: bank [{k}, {ic}] but the statistics have C = {c}",
                    p.display()
                );
            }
            if req.k.is_some_and(|rk| rk != k) {
                bail!(
                    "--k {} but {} holds K = {k} prototypes",
                    req.k.unwrap_or(0),
                    p.display()
                );
            }
            Some((k, b))
        }
        None => None,
    };
    let k = init.as_ref().map_or(req.k.unwrap_or(256), |(k, _)| *k);
    let jobs = token_jobs(&req.inputs, req.ground_masks.as_deref())?;
    let set = TokenSet::open(
        &jobs,
        req.ground_masks.as_deref(),
        req.missing_mask,
        Some((c, "the statistics")),
    )?;
    let opts = KMeansOptions {
        k,
        iters: req.iters,
        tol: req.tol,
        init: match init {
            Some((_, b)) => Init::Given(b),
            None => Init::KMeansPlusPlus { sample: req.sample },
        },
        seed: req.seed,
        chunk_tokens: req.chunk_tokens,
    };
    let mut stream = FileTokens {
        set: &set,
        mean: &mean,
        std: &std,
    };
    let (bank, result) =
        Bank::fit(gpu, &mut stream, &mean, &std, &opts, progress).context("k-means")?;
    let counts: Vec<f32> = result.counts.iter().map(|&n| n as f32).collect();
    let mut tensors: Vec<(&str, Vec<usize>, &[f32])> = bank
        .tensors()
        .into_iter()
        .filter(|(n, _, _)| *n != "map_mean" && *n != "map_std")
        .collect();
    tensors.push(("counts", vec![k], &counts));
    let mut meta = bank.metadata.clone();
    meta.insert("inputs".into(), set.files.len().to_string());
    meta.insert(
        "ground_masks".into(),
        req.ground_masks.is_some().to_string(),
    );
    debug_assert_eq!(meta.get("stats_hash"), Some(&stats_hash(&mean, &std)));
    crate::model::weights::write_f32_tensors(&req.output, &tensors, meta)?;
    Ok(BankOutcome {
        bank,
        result,
        files: set.files.len(),
        seconds: t0.elapsed().as_secs_f64(),
    })
}
