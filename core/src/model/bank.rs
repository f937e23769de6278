//! Building a prototype bank: Lloyd's k-means (Euclidean) on standardised, ℓ2-normalised tokens.
//!
//! The assignment argmax_k zᵀB_k − ½‖B_k‖² runs on the GPU (`ops::kmeans`, a GEMM-shaped kernel)
//! a chunk of tokens at a time; each chunk's labels come back and the host adds its tokens into
//! per-cluster sums and counts in f64, in token order. The sums therefore do not depend on the
//! chunk size: a run streamed in small chunks is bit-identical to a run in one chunk (the GPU's
//! per-token arithmetic does not depend on the chunk either). Centroids are plain means (not
//! re-normalised). Memory: one chunk of tokens, the bank, the f64 sums [K, C], and the K
//! farthest tokens seen (for empty clusters); the token set is streamed, never held.
//!
//! Empty clusters (scikit-learn's rule, `_relocate_empty_clusters_dense`): after an assignment
//! pass, each empty cluster takes one of the tokens farthest from their assigned centroids, which
//! leaves its old cluster (sum and count). scikit-learn leaves the pairing unspecified
//! (argpartition); here the i-th empty cluster (ascending k) takes the i-th farthest token
//! (descending distance, ties to the earlier token).
//!
//! k-means++ (scikit-learn's greedy variant, `_kmeans_plusplus`): on a uniform sample of tokens
//! (reservoir sampling with the seed), the first centre uniformly at random, then per centre
//! 2 + ⌊ln K⌋ candidates drawn with probability ∝ D², keeping the one that lowers the potential
//! most. The random numbers are travpro's (xorshift64*), not numpy's.

use super::teacher::{chunk_bound, Bank};
use crate::gpu::Gpu;
use crate::ops::kmeans as op;
use crate::seed::Rng;
use anyhow::{bail, Result};
use std::collections::{BinaryHeap, HashMap};
use std::sync::Arc;

/// The largest K and token width C `bank` accepts: the bounds every bank file is read with.
pub use super::bounds::{MAX_BANK_K as MAX_K, MAX_TOKEN_C as MAX_C};

/// Standardises and ℓ2-normalises tokens [n, C] in f64, appending f32 rows to `out`:
/// z ← (x − mean) / std; z ← z / max(‖z‖₂, 1e-12) (the teacher's normalisation).
pub fn normalize_tokens(raw: &[f32], mean: &[f32], std: &[f32], out: &mut Vec<f32>) {
    let c = mean.len();
    let mut z = vec![0f64; c];
    for row in raw.chunks_exact(c) {
        for i in 0..c {
            z[i] = (row[i] as f64 - mean[i] as f64) / std[i] as f64;
        }
        let norm = z.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-12);
        out.extend(z.iter().map(|v| (v / norm) as f32));
    }
}

/// A hash of token statistics (FNV-1a 64 over the little-endian f32 bytes of token_mean, then
/// token_std), as 16 hex digits: the space a bank was clustered in.
pub fn stats_hash(mean: &[f32], std: &[f32]) -> String {
    let bytes: Vec<u8> = mean
        .iter()
        .chain(std)
        .flat_map(|v| v.to_le_bytes())
        .collect();
    format!("{:016x}", crate::seed::fnv1a64_bytes(&bytes))
}

/// Normalised tokens, streamed: every pass yields the same tokens in the same order, in chunks
/// of at most `chunk` tokens (rows of C f32, standardised and ℓ2-normalised).
pub trait TokenStream {
    fn channels(&self) -> usize;
    fn pass(&mut self, chunk: usize, f: &mut dyn FnMut(&[f32]) -> Result<()>) -> Result<()>;
}

/// Raw tokens in memory, normalised with the given statistics as they are streamed.
pub struct MemoryTokens<'a> {
    pub raw: &'a [f32],
    pub mean: &'a [f32],
    pub std: &'a [f32],
}

impl TokenStream for MemoryTokens<'_> {
    fn channels(&self) -> usize {
        self.mean.len()
    }
    fn pass(&mut self, chunk: usize, f: &mut dyn FnMut(&[f32]) -> Result<()>) -> Result<()> {
        let c = self.mean.len();
        let mut buf = Vec::new();
        for rows in self.raw.chunks(chunk.max(1) * c) {
            buf.clear();
            normalize_tokens(rows, self.mean, self.std, &mut buf);
            f(&buf)?;
        }
        Ok(())
    }
}

/// The GPU side: a bank (or candidate rows) and the buffers for one chunk, allocated once.
pub struct Scorer {
    gpu: Arc<Gpu>,
    op: op::Scores,
    rows_max: usize,
    c: usize,
    chunk: usize,
    rows: usize,
    tokens: wgpu::Buffer,
    bank: wgpu::Buffer,
    hn: wgpu::Buffer,
    out: wgpu::Buffer,
    readback: wgpu::Buffer,
}

impl Scorer {
    /// Buffers for banks of up to `rows_max` rows of width `c` and chunks of up to
    /// `chunk_tokens` tokens (lowered to what the adapter binds).
    pub fn new(gpu: Arc<Gpu>, rows_max: usize, c: usize, chunk_tokens: usize) -> Result<Scorer> {
        let need = (rows_max * c * 4) as u64;
        if need > gpu.max_binding() {
            bail!(
                "bank [{rows_max}, {c}] needs {need} bytes but this adapter binds at most {} bytes \
                 in one storage buffer (max_storage_buffer_binding_size)",
                gpu.max_binding()
            );
        }
        let chunk = chunk_bound(chunk_tokens, rows_max.max(2), c, gpu.max_binding());
        let out = (chunk * rows_max.max(2) * 4) as u64;
        Ok(Scorer {
            op: op::Scores::new(&gpu)?,
            rows_max,
            c,
            chunk,
            rows: 0,
            tokens: gpu.storage("kmeans tokens", (chunk * c * 4) as u64)?,
            bank: gpu.storage("kmeans bank", need)?,
            hn: gpu.storage("kmeans half norms", (rows_max * 4) as u64)?,
            out: gpu.storage("kmeans out", out)?,
            readback: gpu.readback("kmeans readback", out),
            gpu,
        })
    }

    /// Tokens per GPU submit.
    pub fn chunk_tokens(&self) -> usize {
        self.chunk
    }

    /// Uploads `rows` [r, C] (r ≤ rows_max); with `half_norms`, hn_k = ½‖B_k‖² (k-means),
    /// otherwise hn = 0 (plain dot products: logits).
    pub fn set_bank(&mut self, rows: &[f32], half_norms: bool) -> Result<()> {
        let r = rows.len() / self.c;
        if r * self.c != rows.len() || r == 0 || r > self.rows_max {
            bail!(
                "kmeans: {} floats are not 1..={} rows of width {}",
                rows.len(),
                self.rows_max,
                self.c
            );
        }
        let hn: Vec<f32> = rows
            .chunks_exact(self.c)
            .map(|b| {
                if half_norms {
                    (0.5 * b.iter().map(|&v| v as f64 * v as f64).sum::<f64>()) as f32
                } else {
                    0.0
                }
            })
            .collect();
        self.gpu
            .queue
            .write_buffer(&self.bank, 0, bytemuck::cast_slice(rows));
        self.gpu
            .queue
            .write_buffer(&self.hn, 0, bytemuck::cast_slice(&hn));
        self.rows = r;
        Ok(())
    }

    fn run(&mut self, tokens: &[f32], all: bool, out: &mut Vec<f32>) -> Result<()> {
        let (k, c) = (self.rows, self.c);
        if !tokens.len().is_multiple_of(c) {
            bail!(
                "kmeans: {} floats are not whole tokens of width C = {c}",
                tokens.len()
            );
        }
        for chunk in tokens.chunks(self.chunk * c) {
            let n = chunk.len() / c;
            let g = &self.gpu;
            let oom = g.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
            let invalid = g.device.push_error_scope(wgpu::ErrorFilter::Validation);
            g.queue
                .write_buffer(&self.tokens, 0, bytemuck::cast_slice(chunk));
            let d = if all {
                self.op
                    .record_all(g, &self.tokens, &self.bank, &self.hn, &self.out, (n, k, c))
            } else {
                self.op
                    .record_assign(g, &self.tokens, &self.bank, &self.hn, &self.out, (n, k, c))
            };
            let len = if all { n * k } else { 2 * n };
            let mut enc = g.device.create_command_encoder(&Default::default());
            {
                let mut pass = enc.begin_compute_pass(&Default::default());
                d.encode(&mut pass);
            }
            enc.copy_buffer_to_buffer(&self.out, 0, &self.readback, 0, Some(len as u64 * 4));
            g.queue.submit([enc.finish()]);
            if let Some(e) = crate::gpu::settled(invalid.pop()) {
                bail!("GPU validation error in the k-means kernel over {n} tokens: {e}");
            }
            if let Some(e) = crate::gpu::settled(oom.pop()) {
                bail!("GPU out of memory in the k-means kernel over {n} tokens: {e}; try a smaller chunk");
            }
            out.extend(g.read_mapped(&self.readback, len)?);
        }
        Ok(())
    }

    /// (best score zᵀB_k − hn_k, k) per token, ties to the smallest k.
    pub fn assign(&mut self, tokens: &[f32]) -> Result<Vec<(f32, usize)>> {
        let mut raw = Vec::new();
        self.run(tokens, false, &mut raw)?;
        Ok(raw.chunks_exact(2).map(|p| (p[0], p[1] as usize)).collect())
    }

    /// Every score [n, rows], appended to `out`.
    pub fn scores(&mut self, tokens: &[f32], out: &mut Vec<f32>) -> Result<()> {
        self.run(tokens, true, out)
    }
}

/// How the centroids start.
#[derive(Clone, Debug, PartialEq)]
pub enum Init {
    /// k-means++ on a uniform sample of this many tokens
    KMeansPlusPlus { sample: usize },
    /// these centroids [K, C], used as given
    Given(Vec<f32>),
}

#[derive(Clone, Debug)]
pub struct KMeansOptions {
    pub k: usize,
    pub iters: usize,
    /// stop when inertia's relative decrease falls below this (0: run every iteration)
    pub tol: f64,
    pub init: Init,
    pub seed: u64,
    pub chunk_tokens: usize,
}

impl Default for KMeansOptions {
    fn default() -> Self {
        KMeansOptions {
            k: 256,
            iters: 100,
            tol: 1e-4,
            init: Init::KMeansPlusPlus { sample: 262_144 },
            seed: 0,
            chunk_tokens: super::teacher::DEFAULT_CHUNK_TOKENS,
        }
    }
}

#[derive(Clone, Debug)]
pub struct KMeansResult {
    /// [K, C]
    pub centroids: Vec<f32>,
    /// tokens nearest each final centroid
    pub counts: Vec<u64>,
    /// per iteration: Σ‖z − B_label‖² against the centroids that iteration started from
    pub inertia: Vec<f64>,
    /// against the final centroids
    pub final_inertia: f64,
    pub iterations: usize,
    pub tokens: u64,
    /// (iteration, k) of every re-seeded empty cluster
    pub reseeded: Vec<(usize, usize)>,
    pub seconds_per_iteration: Vec<f64>,
}

/// A token far from its centroid, kept for empty clusters. `Ord`: the better candidate (larger
/// distance, then the earlier token) is the smaller, so a `BinaryHeap` keeps the worst on top.
struct Far {
    d: f64,
    index: u64,
    label: usize,
    z: Vec<f32>,
}

impl PartialEq for Far {
    fn eq(&self, o: &Far) -> bool {
        self.cmp(o) == std::cmp::Ordering::Equal
    }
}
impl Eq for Far {}
impl PartialOrd for Far {
    fn partial_cmp(&self, o: &Far) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Far {
    fn cmp(&self, o: &Far) -> std::cmp::Ordering {
        o.d.total_cmp(&self.d).then(self.index.cmp(&o.index))
    }
}

/// One assignment pass: sums, counts, inertia and the farthest tokens.
struct Pass {
    sums: Vec<f64>,
    counts: Vec<u64>,
    inertia: f64,
    far: BinaryHeap<Far>,
    tokens: u64,
}

fn assign_pass(
    scorer: &mut Scorer,
    stream: &mut dyn TokenStream,
    centroids: &[f32],
    k: usize,
    chunk: usize,
    keep_far: bool,
) -> Result<Pass> {
    let c = stream.channels();
    scorer.set_bank(centroids, true)?;
    let mut p = Pass {
        sums: vec![0f64; k * c],
        counts: vec![0; k],
        inertia: 0.0,
        far: BinaryHeap::new(),
        tokens: 0,
    };
    stream.pass(chunk, &mut |z: &[f32]| {
        let best = scorer.assign(z)?;
        for (row, &(s, label)) in z.chunks_exact(c).zip(&best) {
            if label >= k {
                bail!("k-means kernel returned prototype {label} of {k}");
            }
            p.counts[label] += 1;
            let sum = &mut p.sums[label * c..(label + 1) * c];
            let mut sq = 0f64;
            for (a, &v) in sum.iter_mut().zip(row) {
                *a += v as f64;
                sq += v as f64 * v as f64;
            }
            let d = (sq - 2.0 * s as f64).max(0.0);
            p.inertia += d;
            if keep_far {
                let cand = Far {
                    d,
                    index: p.tokens,
                    label,
                    z: Vec::new(),
                };
                let take = p.far.len() < k || p.far.peek().is_some_and(|top| cand < *top);
                if take {
                    if p.far.len() == k {
                        p.far.pop();
                    }
                    p.far.push(Far {
                        z: row.to_vec(),
                        ..cand
                    });
                }
            }
            p.tokens += 1;
        }
        Ok(())
    })?;
    Ok(p)
}

fn next_f64(rng: &mut Rng) -> f64 {
    (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64
}

/// A uniform sample of at most `size` tokens (reservoir sampling, algorithm R), in memory.
fn sample_tokens(
    stream: &mut dyn TokenStream,
    size: usize,
    chunk: usize,
    rng: &mut Rng,
) -> Result<Vec<f32>> {
    let c = stream.channels();
    let mut out: Vec<f32> = Vec::new();
    let mut seen = 0u64;
    stream.pass(chunk, &mut |z: &[f32]| {
        for row in z.chunks_exact(c) {
            if (seen as usize) < size {
                out.extend_from_slice(row);
            } else {
                let j = (rng.next_u64() % (seen + 1)) as usize;
                if j < size {
                    out[j * c..(j + 1) * c].copy_from_slice(row);
                }
            }
            seen += 1;
        }
        Ok(())
    })?;
    Ok(out)
}

/// scikit-learn's greedy k-means++ on `x` [n, C] (distances on the GPU).
fn kmeans_plusplus(
    scorer: &mut Scorer,
    x: &[f32],
    c: usize,
    k: usize,
    rng: &mut Rng,
) -> Result<Vec<f32>> {
    let n = x.len() / c;
    let trials = 2 + (k as f64).ln().floor() as usize;
    let sq: Vec<f64> = x
        .chunks_exact(c)
        .map(|r| r.iter().map(|&v| v as f64 * v as f64).sum())
        .collect();
    // squared distances from every x to the rows `cand` (index into x)
    let dist = |scorer: &mut Scorer, cand: &[usize]| -> Result<Vec<f64>> {
        let rows: Vec<f32> = cand
            .iter()
            .flat_map(|&i| x[i * c..(i + 1) * c].iter().copied())
            .collect();
        scorer.set_bank(&rows, true)?;
        let mut s = Vec::with_capacity(n * cand.len());
        scorer.scores(x, &mut s)?;
        Ok(s.iter()
            .enumerate()
            .map(|(idx, &v)| (sq[idx / cand.len()] - 2.0 * v as f64).max(0.0))
            .collect())
    };
    let mut centers = Vec::with_capacity(k * c);
    let first = (rng.next_u64() % n as u64) as usize;
    centers.extend_from_slice(&x[first * c..(first + 1) * c]);
    let mut closest = dist(scorer, &[first])?;
    let mut pot: f64 = closest.iter().sum();
    for _ in 1..k {
        let mut cum = Vec::with_capacity(n);
        let mut acc = 0f64;
        for &d in &closest {
            acc += d;
            cum.push(acc);
        }
        let cand: Vec<usize> = (0..trials)
            .map(|_| {
                let r = next_f64(rng) * pot;
                // numpy searchsorted (side left): the first i with cum[i] >= r, clipped
                cum.partition_point(|&v| v < r).min(n - 1)
            })
            .collect();
        let d = dist(scorer, &cand)?;
        let mut best = (f64::INFINITY, 0usize);
        for j in 0..trials {
            let p: f64 = (0..n).map(|i| closest[i].min(d[i * trials + j])).sum();
            if p < best.0 {
                best = (p, j);
            }
        }
        let j = best.1;
        for i in 0..n {
            closest[i] = closest[i].min(d[i * trials + j]);
        }
        pot = best.0;
        let id = cand[j];
        centers.extend_from_slice(&x[id * c..(id + 1) * c]);
    }
    Ok(centers)
}

/// Lloyd's k-means over a token stream. `progress(iteration, inertia)` after each iteration.
pub fn kmeans(
    gpu: Arc<Gpu>,
    stream: &mut dyn TokenStream,
    opts: &KMeansOptions,
    progress: &mut dyn FnMut(usize, f64),
) -> Result<KMeansResult> {
    let (k, c) = (opts.k, stream.channels());
    if k == 0 || k > MAX_K {
        bail!("k = {k}: must be 1..={MAX_K}");
    }
    if c == 0 || c > MAX_C {
        bail!("token width C = {c}: must be 1..={MAX_C}");
    }
    if opts.chunk_tokens == 0 {
        bail!("chunk of 0 tokens");
    }
    if !(opts.tol >= 0.0 && opts.tol.is_finite()) {
        bail!("tol = {}: must be ≥ 0", opts.tol);
    }
    let trials = 2 + (k as f64).ln().floor() as usize;
    let mut scorer = Scorer::new(gpu, k.max(trials), c, opts.chunk_tokens)?;
    let chunk = opts.chunk_tokens.min(scorer.chunk_tokens());
    let mut rng = Rng::new(opts.seed);
    let mut centroids = match &opts.init {
        Init::Given(b) => {
            if b.len() != k * c {
                bail!(
                    "initial bank has {} floats, expected [K = {k}, C = {c}]",
                    b.len()
                );
            }
            if let Some(i) = b.iter().position(|v| !v.is_finite()) {
                bail!("initial bank: element {i} is {} (must be finite)", b[i]);
            }
            b.clone()
        }
        Init::KMeansPlusPlus { sample } => {
            if *sample < k {
                bail!("--sample {sample} is smaller than k = {k}");
            }
            let x = sample_tokens(stream, *sample, chunk, &mut rng)?;
            let n = x.len() / c;
            if n < k {
                bail!("{n} tokens are fewer than k = {k} clusters");
            }
            kmeans_plusplus(&mut scorer, &x, c, k, &mut rng)?
        }
    };
    let mut inertia = Vec::new();
    let mut reseeded = Vec::new();
    let mut seconds = Vec::new();
    let mut tokens = 0;
    for it in 0..opts.iters {
        let t0 = web_time::Instant::now();
        let mut p = assign_pass(&mut scorer, stream, &centroids, k, chunk, true)?;
        tokens = p.tokens;
        if (p.tokens as usize) < k {
            bail!("{} tokens are fewer than k = {k} clusters", p.tokens);
        }
        let empty: Vec<usize> = (0..k).filter(|&j| p.counts[j] == 0).collect();
        if !empty.is_empty() {
            // ascending in `Ord`: the farthest token first
            let mut far = p.far.into_sorted_vec();
            far.truncate(empty.len());
            for (&e, f) in empty.iter().zip(&far) {
                let old = f.label;
                for (i, &v) in f.z.iter().enumerate() {
                    p.sums[old * c + i] -= v as f64;
                    p.sums[e * c + i] = v as f64;
                }
                p.counts[old] -= 1;
                p.counts[e] = 1;
                reseeded.push((it + 1, e));
            }
        }
        for j in 0..k {
            let n = p.counts[j];
            for i in 0..c {
                let s = p.sums[j * c + i];
                centroids[j * c + i] = if n > 0 {
                    (s / n as f64) as f32
                } else {
                    s as f32
                };
            }
        }
        seconds.push(t0.elapsed().as_secs_f64());
        progress(it + 1, p.inertia);
        let prev = inertia.last().copied();
        inertia.push(p.inertia);
        if let Some(prev) = prev {
            if opts.tol > 0.0 && prev > 0.0 && (prev - p.inertia) / prev < opts.tol {
                break;
            }
        }
    }
    let last = assign_pass(&mut scorer, stream, &centroids, k, chunk, false)?;
    if opts.iters == 0 {
        tokens = last.tokens;
    }
    Ok(KMeansResult {
        iterations: inertia.len(),
        centroids,
        counts: last.counts,
        inertia,
        final_inertia: last.inertia,
        tokens,
        reseeded,
        seconds_per_iteration: seconds,
    })
}

impl Bank {
    /// Clusters `stream` (tokens normalised with `token_mean`, `token_std`) into a partial bank:
    /// B = the centroids, the statistics copied, scores 0, log_tau ln 0.1, map_mean 0,
    /// map_std 1, metadata (k, iterations, inertia, tokens, seed, stats_hash).
    pub fn fit(
        gpu: Arc<Gpu>,
        stream: &mut dyn TokenStream,
        token_mean: &[f32],
        token_std: &[f32],
        opts: &KMeansOptions,
        progress: &mut dyn FnMut(usize, f64),
    ) -> Result<(Bank, KMeansResult)> {
        let c = stream.channels();
        if token_mean.len() != c || token_std.len() != c {
            bail!(
                "statistics of width {} / {} for tokens of width C = {c}",
                token_mean.len(),
                token_std.len()
            );
        }
        let r = kmeans(gpu, stream, opts, progress)?;
        let mut metadata = HashMap::new();
        metadata.insert("k".into(), opts.k.to_string());
        metadata.insert("iterations".into(), r.iterations.to_string());
        metadata.insert(
            "inertia".into(),
            serde_json::to_string(&r.inertia).unwrap_or_default(),
        );
        metadata.insert("final_inertia".into(), r.final_inertia.to_string());
        metadata.insert("tokens".into(), r.tokens.to_string());
        metadata.insert("seed".into(), opts.seed.to_string());
        metadata.insert(
            "init".into(),
            match opts.init {
                Init::Given(_) => "file".into(),
                Init::KMeansPlusPlus { sample } => format!("kmeans++ (sample {sample})"),
            },
        );
        metadata.insert("stats_hash".into(), stats_hash(token_mean, token_std));
        let bank = Bank {
            k: opts.k,
            c,
            bank: r.centroids.clone(),
            token_mean: token_mean.to_vec(),
            token_std: token_std.to_vec(),
            scores: vec![0.0; opts.k],
            log_tau: 0.1f32.ln(),
            map_mean: 0.0,
            map_std: 1.0,
            metadata,
        };
        bank.validate("the fitted bank")?;
        Ok((bank, r))
    }
}
