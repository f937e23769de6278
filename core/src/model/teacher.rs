//! The teacher: frozen VLM patch tokens read through a fixed prototype bank,
//!
//! z ← (z − token_mean) / token_std; z ← z / max(‖z‖₂, 1e-12); logit_k = zᵀB_k / exp(log_tau);
//! α = softmax_k(logit); f = Σ_k α_k·scores_k; d̂ = (f − map_mean) / map_std.
//!
//! [`Bank`] is the host form of `bank.safetensors`; [`Teacher`] uploads it once and runs the fused
//! kernel (`ops::teacher`) over chunks of at most [`Teacher::chunk_tokens`] tokens through
//! buffers allocated once: GPU memory is bounded by the chunk, whatever the number of tokens.

use super::weights::{Tensor, TensorFile};
use crate::gpu::Gpu;
use crate::ops::teacher as op;
use anyhow::{anyhow, bail, Result};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::Arc;

/// Tokens per GPU chunk unless the caller asks otherwise (also capped by the adapter's largest
/// storage binding for tokens [chunk, C] and α [chunk, K]).
pub const DEFAULT_CHUNK_TOKENS: usize = 8192;

/// The tensor names of a bank file, in the order the guide lists them (docs/src/workflows/teacher-maps.md).
pub const BANK_TENSORS: [&str; 7] = [
    "bank",
    "token_mean",
    "token_std",
    "scores",
    "log_tau",
    "map_mean",
    "map_std",
];

/// A prototype bank and the statistics of its readout (host form, f32).
#[derive(Clone, Debug, PartialEq)]
pub struct Bank {
    /// K prototypes
    pub k: usize,
    /// token width C
    pub c: usize,
    /// B [K, C] row-major
    pub bank: Vec<f32>,
    pub token_mean: Vec<f32>,
    pub token_std: Vec<f32>,
    /// \[K\]
    pub scores: Vec<f32>,
    pub log_tau: f32,
    pub map_mean: f32,
    pub map_std: f32,
    pub metadata: HashMap<String, String>,
}

fn scalar(what: &str, t: &BTreeMap<String, Tensor>, name: &str) -> Result<Option<f32>> {
    match t.get(name) {
        None => Ok(None),
        Some(x) if x.data.len() == 1 && x.shape.len() <= 1 => Ok(Some(x.data[0])),
        Some(x) => bail!("{what}: tensor {name}: shape {:?}, expected [1]", x.shape),
    }
}

fn vector(
    what: &str,
    t: &BTreeMap<String, Tensor>,
    name: &str,
    len: usize,
    of: &str,
) -> Result<Option<Vec<f32>>> {
    match t.get(name) {
        None => Ok(None),
        Some(x) if x.shape == [len] => Ok(Some(x.data.clone())),
        Some(x) => bail!(
            "{what}: tensor {name}: shape {:?}, expected [{len}] ({of})",
            x.shape
        ),
    }
}

fn finite(what: &str, name: &str, v: &[f32]) -> Result<()> {
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        bail!(
            "{what}: tensor {name}: element {i} is {} (must be finite)",
            v[i]
        );
    }
    Ok(())
}

impl Bank {
    /// Reads and validates a complete bank file (all seven tensors).
    pub fn read(path: &Path) -> Result<Bank> {
        let f = TensorFile::read(path)?;
        Bank::from_tensors(&f.tensors, f.metadata, &path.display().to_string(), true)
    }

    /// Reads a bank that may lack its statistics (`bank`, `scores`, `log_tau` required): what
    /// `teacher-norm` completes. Missing statistics read as token_mean 0, token_std 1,
    /// map_mean 0, map_std 1.
    pub fn read_partial(path: &Path) -> Result<Bank> {
        let f = TensorFile::read(path)?;
        Bank::from_tensors(&f.tensors, f.metadata, &path.display().to_string(), false)
    }

    /// Builds a bank from named tensors, checking every name, shape and value; `what` names the
    /// source in errors. With `complete`, all seven tensors must be present.
    pub fn from_tensors(
        t: &BTreeMap<String, Tensor>,
        metadata: HashMap<String, String>,
        what: &str,
        complete: bool,
    ) -> Result<Bank> {
        let missing = |name: &str| {
            anyhow!(
                "{what}: tensor {name} is missing (a bank holds {})",
                BANK_TENSORS.join(", ")
            )
        };
        let b = t.get("bank").ok_or_else(|| missing("bank"))?;
        if b.shape.len() != 2 || b.shape[0] == 0 || b.shape[1] == 0 {
            bail!(
                "{what}: tensor bank: shape {:?}, expected [K, C] with K, C ≥ 1",
                b.shape
            );
        }
        let (k, c) = (b.shape[0], b.shape[1]);
        use super::bounds::{check_range, MAX_BANK_K, MAX_TOKEN_C};
        check_range(&format!("{what}: tensor bank: K"), k, 1, MAX_BANK_K)?;
        check_range(&format!("{what}: tensor bank: C"), c, 1, MAX_TOKEN_C)?;
        let need =
            |name: &str, v: Option<Vec<f32>>, default: f32, len: usize| -> Result<Vec<f32>> {
                match v {
                    Some(v) => Ok(v),
                    None if !complete => Ok(vec![default; len]),
                    None => Err(missing(name)),
                }
            };
        let token_mean = need(
            "token_mean",
            vector(what, t, "token_mean", c, "the bank's C")?,
            0.0,
            c,
        )?;
        let token_std = need(
            "token_std",
            vector(what, t, "token_std", c, "the bank's C")?,
            1.0,
            c,
        )?;
        let scores =
            vector(what, t, "scores", k, "the bank's K")?.ok_or_else(|| missing("scores"))?;
        let log_tau = scalar(what, t, "log_tau")?.ok_or_else(|| missing("log_tau"))?;
        let one = |name: &str, default: f32| -> Result<f32> {
            match scalar(what, t, name)? {
                Some(v) => Ok(v),
                None if !complete => Ok(default),
                None => Err(missing(name)),
            }
        };
        let map_mean = one("map_mean", 0.0)?;
        let map_std = one("map_std", 1.0)?;
        let bank = Bank {
            k,
            c,
            bank: b.data.clone(),
            token_mean,
            token_std,
            scores,
            log_tau,
            map_mean,
            map_std,
            metadata,
        };
        bank.validate(what)?;
        Ok(bank)
    }

    /// Every value finite, token_std and map_std positive, 1/τ representable.
    pub fn validate(&self, what: &str) -> Result<()> {
        if self.bank.len() != self.k * self.c
            || self.token_mean.len() != self.c
            || self.token_std.len() != self.c
            || self.scores.len() != self.k
        {
            bail!(
                "{what}: bank tensors disagree on K = {}, C = {}",
                self.k,
                self.c
            );
        }
        finite(what, "bank", &self.bank)?;
        finite(what, "token_mean", &self.token_mean)?;
        finite(what, "token_std", &self.token_std)?;
        finite(what, "scores", &self.scores)?;
        finite(
            what,
            "log_tau, map_mean or map_std",
            &[self.log_tau, self.map_mean, self.map_std],
        )?;
        if let Some(i) = self.token_std.iter().position(|&s| s <= 0.0) {
            bail!(
                "{what}: tensor token_std: element {i} is {} (must be > 0)",
                self.token_std[i]
            );
        }
        if self.map_std <= 0.0 {
            bail!("{what}: tensor map_std: {} (must be > 0)", self.map_std);
        }
        let inv_tau = (-(self.log_tau as f64)).exp();
        if !(inv_tau.is_finite() && inv_tau < 1e30 && inv_tau > 1e-30) {
            bail!(
                "{what}: tensor log_tau: {} gives 1/τ = {inv_tau:e}, out of f32 range",
                self.log_tau
            );
        }
        Ok(())
    }

    /// The seven tensors under their file names (for writing a bank file).
    pub fn tensors(&self) -> Vec<(&'static str, Vec<usize>, &[f32])> {
        vec![
            ("bank", vec![self.k, self.c], &self.bank[..]),
            ("token_mean", vec![self.c], &self.token_mean[..]),
            ("token_std", vec![self.c], &self.token_std[..]),
            ("scores", vec![self.k], &self.scores[..]),
            ("log_tau", vec![1], std::slice::from_ref(&self.log_tau)),
            ("map_mean", vec![1], std::slice::from_ref(&self.map_mean)),
            ("map_std", vec![1], std::slice::from_ref(&self.map_std)),
        ]
    }

    fn scalars(&self) -> op::Scalars {
        op::Scalars {
            log_tau: self.log_tau,
            map_mean: self.map_mean,
            map_std: self.map_std,
        }
    }
}

/// The largest chunk (a multiple of the kernel's 64-token block when above it) whose tokens
/// [chunk, C] and α [chunk, K] each fit one storage binding, capped at `requested`.
pub fn chunk_bound(requested: usize, k: usize, c: usize, max_binding: u64) -> usize {
    let per = (max_binding / 4) as usize;
    let cap = (per / c.max(1)).min(per / k.max(1)).min(requested.max(1));
    let block = op::TOKENS_PER_GROUP;
    if cap >= block {
        cap / block * block
    } else {
        cap.max(1)
    }
}

/// The bank on the GPU and the buffers for one chunk of tokens, allocated once.
pub struct Teacher {
    gpu: Arc<Gpu>,
    op: op::Teacher,
    k: usize,
    c: usize,
    chunk: usize,
    scalars: op::Scalars,
    tokens: wgpu::Buffer,
    mean: wgpu::Buffer,
    std: wgpu::Buffer,
    bank: wgpu::Buffer,
    scores: wgpu::Buffer,
    dhat: wgpu::Buffer,
    readback: wgpu::Buffer,
    /// α [chunk, K] and its readback, allocated the first time α is asked for
    alpha: Option<(wgpu::Buffer, wgpu::Buffer)>,
}

impl Teacher {
    /// Uploads `bank` and allocates the buffers for chunks of at most `chunk_tokens` tokens
    /// (lowered to what the adapter binds; see [`chunk_bound`]).
    pub fn new(gpu: Arc<Gpu>, bank: &Bank, chunk_tokens: usize) -> Result<Teacher> {
        bank.validate("bank")?;
        let (k, c) = (bank.k, bank.c);
        let need = (k * c * 4) as u64;
        if need > gpu.max_binding() {
            bail!(
                "bank [{k}, {c}] needs {need} bytes but this adapter binds at most {} bytes in one \
                 storage buffer (max_storage_buffer_binding_size)",
                gpu.max_binding()
            );
        }
        let chunk = chunk_bound(chunk_tokens, k, c, gpu.max_binding());
        let op = op::Teacher::new(&gpu)?;
        let t = Teacher {
            op,
            k,
            c,
            chunk,
            scalars: bank.scalars(),
            tokens: gpu.storage("teacher tokens", (chunk * c * 4) as u64)?,
            mean: gpu.upload("teacher token_mean", &bank.token_mean)?,
            std: gpu.upload("teacher token_std", &bank.token_std)?,
            bank: gpu.upload("teacher bank", &bank.bank)?,
            scores: gpu.upload("teacher scores", &bank.scores)?,
            dhat: gpu.storage("teacher dhat", (chunk * 4) as u64)?,
            readback: gpu.readback("teacher dhat readback", (chunk * 4) as u64),
            alpha: None,
            gpu,
        };
        Ok(t)
    }

    /// K, the number of prototypes.
    pub fn k(&self) -> usize {
        self.k
    }

    /// C, the token width.
    pub fn c(&self) -> usize {
        self.c
    }

    /// Tokens per GPU submit.
    pub fn chunk_tokens(&self) -> usize {
        self.chunk
    }

    /// Bytes of GPU memory this teacher holds (bank, statistics, chunk buffers, readbacks).
    pub fn gpu_bytes(&self) -> u64 {
        let (k, c, n) = (self.k as u64, self.c as u64, self.chunk as u64);
        let alpha = if self.alpha.is_some() { 2 * n * k } else { 0 };
        4 * (k * c + 2 * c + k + n * c + 2 * n + alpha)
    }

    /// d̂ (and α when `want_alpha`) for `n_tokens` tokens of width C, row-major in `tokens`.
    /// Any number of tokens: they go through the GPU a chunk at a time.
    pub fn run(
        &mut self,
        tokens: &[f32],
        n_tokens: usize,
        want_alpha: bool,
    ) -> Result<(Vec<f32>, Option<Vec<f32>>)> {
        if tokens.len() != n_tokens * self.c {
            bail!(
                "teacher: {} floats are not {n_tokens} tokens of width C = {} (the bank's C)",
                tokens.len(),
                self.c
            );
        }
        let mut dhat = Vec::with_capacity(n_tokens);
        let mut alpha = Vec::new();
        for chunk in tokens.chunks(self.chunk * self.c) {
            self.run_chunk(chunk, want_alpha, &mut dhat, &mut alpha)?;
        }
        Ok((dhat, want_alpha.then_some(alpha)))
    }

    /// One chunk (at most [`Teacher::chunk_tokens`] tokens): appends its d̂ to `dhat` and, when
    /// `want_alpha`, its α rows to `alpha`. One submit; blocks until the results are read back.
    pub fn run_chunk(
        &mut self,
        tokens: &[f32],
        want_alpha: bool,
        dhat: &mut Vec<f32>,
        alpha: &mut Vec<f32>,
    ) -> Result<()> {
        let (k, c) = (self.k, self.c);
        if !tokens.len().is_multiple_of(c) {
            bail!(
                "teacher: {} floats are not whole tokens of width C = {c}",
                tokens.len()
            );
        }
        let n = tokens.len() / c;
        if n > self.chunk {
            bail!("teacher: {n} tokens exceed the chunk of {}", self.chunk);
        }
        if n == 0 {
            return Ok(());
        }
        if want_alpha && self.alpha.is_none() {
            let bytes = (self.chunk * k * 4) as u64;
            self.alpha = Some((
                self.gpu.storage("teacher alpha", bytes)?,
                self.gpu.readback("teacher alpha readback", bytes),
            ));
        }
        let g = &self.gpu;
        let oom = g.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let invalid = g.device.push_error_scope(wgpu::ErrorFilter::Validation);
        g.queue
            .write_buffer(&self.tokens, 0, bytemuck::cast_slice(tokens));
        let alpha_bufs = if want_alpha {
            self.alpha.as_ref()
        } else {
            None
        };
        let dispatch = self.op.record(
            g,
            &crate::ops::teacher::Launch {
                tokens: &self.tokens,
                mean: &self.mean,
                std: &self.std,
                bank: &self.bank,
                scores: &self.scores,
                dhat: &self.dhat,
                alpha: alpha_bufs.map(|(a, _)| a),
                nkc: (n, k, c),
                scalars: self.scalars,
            },
        );
        let mut enc = g.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            dispatch.encode(&mut pass);
        }
        enc.copy_buffer_to_buffer(&self.dhat, 0, &self.readback, 0, Some(n as u64 * 4));
        if let Some((a, rb)) = alpha_bufs {
            enc.copy_buffer_to_buffer(a, 0, rb, 0, Some((n * k) as u64 * 4));
        }
        g.queue.submit([enc.finish()]);
        if let Some(e) = crate::gpu::settled(invalid.pop()) {
            bail!("GPU validation error in the teacher readout of {n} tokens: {e}");
        }
        if let Some(e) = crate::gpu::settled(oom.pop()) {
            bail!(
                "GPU out of memory in the teacher readout of {n} tokens: {e}; try a smaller chunk"
            );
        }
        dhat.extend(g.read_mapped(&self.readback, n)?);
        if let Some((_, rb)) = alpha_bufs {
            alpha.extend(g.read_mapped(rb, n * k)?);
        }
        Ok(())
    }
}
