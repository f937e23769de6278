//! Fitting the teacher's readout: u ∈ ℝ^K and log τ, with B, the token statistics and the tokens
//! fixed, by minimising the paper's rank loss
//!
//!   L = Σ_pairs −log σ(f̄(R⁺) − f̄(R⁻)),   f(z) = Σ_k softmax_k(l_k/τ)·u_k,   l_k = zᵀB_k,
//!
//! with f̄(R) = Σ_t w_t f(z_t) (w the region's coverage weights, normalised to sum 1). The logits
//! l [T, K] of every token a region covers are computed once (on the GPU, `ops::kmeans` with
//! hn = 0) and kept; the steps run on the CPU in f64. Gradients are exact:
//! ∂f/∂u_k = α_k, ∂f/∂log τ = −Σ_k α_k s_k (u_k − f) with s = l/τ.
//!
//! The optimiser is AdamW with `torch.optim.AdamW`'s semantics: decoupled decay p ← p·(1 − lr·wd)
//! on both u and log τ, betas 0.9/0.999, eps 1e-8, bias correction
//! p ← p − (lr / (1 − β₁ᵗ))·m / (√v / √(1 − β₂ᵗ) + eps).

use crate::seed::Rng;
use anyhow::{bail, Result};
use rayon::prelude::*;

/// One AdamW state over a flat parameter vector (PyTorch's update, in f64).
#[derive(Clone, Debug)]
pub struct AdamW {
    pub lr: f64,
    pub weight_decay: f64,
    pub betas: (f64, f64),
    pub eps: f64,
    step: i32,
    m: Vec<f64>,
    v: Vec<f64>,
}

impl AdamW {
    pub fn new(len: usize, lr: f64, weight_decay: f64) -> AdamW {
        AdamW {
            lr,
            weight_decay,
            betas: (0.9, 0.999),
            eps: 1e-8,
            step: 0,
            m: vec![0.0; len],
            v: vec![0.0; len],
        }
    }

    /// One step of `params` along gradient `grad`.
    pub fn step(&mut self, params: &mut [f64], grad: &[f64]) {
        self.step += 1;
        let (b1, b2) = self.betas;
        let c1 = 1.0 - b1.powi(self.step);
        let c2 = (1.0 - b2.powi(self.step)).sqrt();
        for i in 0..params.len() {
            params[i] *= 1.0 - self.lr * self.weight_decay;
            self.m[i] = b1 * self.m[i] + (1.0 - b1) * grad[i];
            self.v[i] = b2 * self.v[i] + (1.0 - b2) * grad[i] * grad[i];
            let denom = self.v[i].sqrt() / c2 + self.eps;
            params[i] -= self.lr / c1 * self.m[i] / denom;
        }
    }
}

/// The fixed data of a fit: logits of the covered tokens, regions over them, and pairs.
#[derive(Clone, Debug, Default)]
pub struct Problem {
    pub k: usize,
    /// l [T, K] = zᵀB_k (not divided by τ)
    pub logits: Vec<f32>,
    /// per region: (token row, weight), weights summing to 1
    pub regions: Vec<Vec<(usize, f64)>>,
    /// (R⁺, R⁻) as region indices
    pub pairs: Vec<(usize, usize)>,
}

impl Problem {
    /// Bytes the problem holds (the logits dominate: T × K × 4).
    pub fn bytes(&self) -> usize {
        self.logits.len() * 4
            + self
                .regions
                .iter()
                .map(|r| r.len() * 16 + 24)
                .sum::<usize>()
            + self.pairs.len() * 16
    }

    fn check(&self) -> Result<()> {
        let t = self.logits.len() / self.k.max(1);
        if self.k == 0 || t * self.k != self.logits.len() {
            bail!(
                "readout: {} logits are not rows of K = {}",
                self.logits.len(),
                self.k
            );
        }
        for (i, r) in self.regions.iter().enumerate() {
            if r.is_empty()
                || r.iter()
                    .any(|&(row, w)| row >= t || !(w >= 0.0 && w.is_finite()))
            {
                bail!("readout: region {i} is empty or names a token outside the {t} rows");
            }
        }
        if self
            .pairs
            .iter()
            .any(|&(a, b)| a >= self.regions.len() || b >= self.regions.len())
        {
            bail!(
                "readout: a pair names a region outside the {}",
                self.regions.len()
            );
        }
        Ok(())
    }
}

#[derive(Clone, Debug)]
pub struct ReadoutOptions {
    pub steps: usize,
    /// pairs per step (sampled without replacement within an epoch); `None` = every pair
    pub batch_pairs: Option<usize>,
    pub lr: f64,
    pub weight_decay: f64,
    pub seed: u64,
    /// evaluate the report pairs' accuracy every this many steps (and at the last)
    pub report_every: usize,
}

impl Default for ReadoutOptions {
    fn default() -> Self {
        ReadoutOptions {
            steps: 2000,
            batch_pairs: Some(48),
            lr: 3e-2,
            weight_decay: 0.01,
            seed: 0,
            report_every: 100,
        }
    }
}

/// The readout's parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct Readout {
    pub scores: Vec<f64>,
    pub log_tau: f64,
}

#[derive(Clone, Debug)]
pub struct FitResult {
    pub readout: Readout,
    /// the loss over every pair at the final parameters
    pub final_loss: f64,
    /// the loss of each step's batch, before its update
    pub step_loss: Vec<f64>,
    pub train_accuracy: f64,
    /// (step, accuracy) of the report pairs
    pub report_curve: Vec<(usize, f64)>,
    /// prototypes whose Σ_steps |∂L/∂u_k| exceeds 1e-6 of the largest
    pub prototypes_with_gradient: usize,
}

/// f̄, ∂f̄/∂u (= ᾱ) and ∂f̄/∂log τ of one region.
struct RegionEval {
    f: f64,
    alpha: Vec<f64>,
    dtau: f64,
}

fn eval_region(p: &Problem, r: &[(usize, f64)], u: &[f64], inv_tau: f64, grad: bool) -> RegionEval {
    let k = p.k;
    let mut out = RegionEval {
        f: 0.0,
        alpha: if grad { vec![0.0; k] } else { Vec::new() },
        dtau: 0.0,
    };
    let total: f64 = r.iter().map(|x| x.1).sum();
    let mut a = vec![0f64; k];
    for &(row, w) in r {
        let w = w / total;
        let l = &p.logits[row * k..(row + 1) * k];
        let mx = l
            .iter()
            .map(|&v| v as f64 * inv_tau)
            .fold(f64::NEG_INFINITY, f64::max);
        let mut sum = 0.0;
        for (aj, &lj) in a.iter_mut().zip(l) {
            *aj = (lj as f64 * inv_tau - mx).exp();
            sum += *aj;
        }
        let mut f = 0.0;
        for (aj, uj) in a.iter_mut().zip(u) {
            *aj /= sum;
            f += *aj * uj;
        }
        out.f += w * f;
        if grad {
            let mut dt = 0.0;
            for j in 0..k {
                out.alpha[j] += w * a[j];
                dt += a[j] * (l[j] as f64 * inv_tau) * (u[j] - f);
            }
            out.dtau -= w * dt;
        }
    }
    out
}

use super::adapt::{log_sigmoid, sigmoid};

impl Readout {
    /// f̄ of every region.
    pub fn region_scores(&self, p: &Problem) -> Vec<f64> {
        let inv_tau = (-self.log_tau).exp();
        p.regions
            .par_iter()
            .map(|r| eval_region(p, r, &self.scores, inv_tau, false).f)
            .collect()
    }

    /// (loss summed over the pairs, pairwise accuracy: f̄(R⁺) > f̄(R⁻), ties wrong).
    pub fn evaluate(&self, p: &Problem) -> (f64, f64) {
        let s = self.region_scores(p);
        let loss = p
            .pairs
            .iter()
            .map(|&(a, b)| -log_sigmoid(s[a] - s[b]))
            .sum();
        let ok = p.pairs.iter().filter(|&&(a, b)| s[a] > s[b]).count();
        (loss, ok as f64 / p.pairs.len().max(1) as f64)
    }

    /// The loss summed over `batch` (pair indices) and its exact gradient [∂/∂u (K), ∂/∂log τ];
    /// `used` is scratch of one flag per region.
    pub fn gradient(&self, p: &Problem, batch: &[usize], used: &mut Vec<bool>) -> (f64, Vec<f64>) {
        let k = p.k;
        let inv_tau = (-self.log_tau).exp();
        used.clear();
        used.resize(p.regions.len(), false);
        for &i in batch {
            let (a, b) = p.pairs[i];
            used[a] = true;
            used[b] = true;
        }
        let ids: Vec<usize> = (0..p.regions.len()).filter(|&r| used[r]).collect();
        let evals: Vec<(usize, RegionEval)> = ids
            .par_iter()
            .map(|&r| {
                (
                    r,
                    eval_region(p, &p.regions[r], &self.scores, inv_tau, true),
                )
            })
            .collect();
        let mut fbar = vec![0f64; p.regions.len()];
        for (r, e) in &evals {
            fbar[*r] = e.f;
        }
        let mut coef = vec![0f64; p.regions.len()];
        let mut loss = 0.0;
        for &i in batch {
            let (a, b) = p.pairs[i];
            let d = fbar[a] - fbar[b];
            loss -= log_sigmoid(d);
            let g = -sigmoid(-d);
            coef[a] += g;
            coef[b] -= g;
        }
        let mut grad = vec![0f64; k + 1];
        for (r, e) in &evals {
            let c = coef[*r];
            for (g, a) in grad[..k].iter_mut().zip(&e.alpha) {
                *g += c * a;
            }
            grad[k] += c * e.dtau;
        }
        (loss, grad)
    }

    /// Fits u and log τ on `train` from `start`; `report` (if any) only gets its accuracy
    /// recorded every `report_every` steps. `progress(step, batch loss)` after each step.
    pub fn fit(
        start: &Readout,
        train: &Problem,
        report: Option<&Problem>,
        opts: &ReadoutOptions,
        progress: &mut dyn FnMut(usize, f64),
    ) -> Result<FitResult> {
        train.check()?;
        if let Some(r) = report {
            r.check()?;
        }
        let k = train.k;
        if start.scores.len() != k {
            bail!("readout: {} scores for K = {k}", start.scores.len());
        }
        if train.pairs.is_empty() {
            bail!("no training pairs");
        }
        if !(opts.lr > 0.0
            && opts.lr.is_finite()
            && opts.weight_decay >= 0.0
            && opts.weight_decay.is_finite())
        {
            bail!("lr must be > 0 and weight decay ≥ 0");
        }
        let mut params: Vec<f64> = start
            .scores
            .iter()
            .copied()
            .chain([start.log_tau])
            .collect();
        let mut adam = AdamW::new(k + 1, opts.lr, opts.weight_decay);
        let mut rng = Rng::new(opts.seed);
        let np = train.pairs.len();
        let mut order: Vec<usize> = (0..np).collect();
        let mut cursor = np; // forces a shuffle at the first mini-batch
        let mut gsum = vec![0f64; k];
        let mut step_loss = Vec::with_capacity(opts.steps);
        let mut report_curve = Vec::new();
        let every = opts.report_every.max(1);
        let record = |params: &[f64], step: usize, curve: &mut Vec<(usize, f64)>| {
            if let Some(r) = report {
                let ro = Readout {
                    scores: params[..k].to_vec(),
                    log_tau: params[k],
                };
                curve.push((step, ro.evaluate(r).1));
            }
        };
        record(&params, 0, &mut report_curve);
        let mut used = vec![false; train.regions.len()];
        for step in 1..=opts.steps {
            let batch: Vec<usize> = match opts.batch_pairs {
                Some(b) if b < np => {
                    // without replacement within an epoch; a new shuffle when fewer than b remain
                    if cursor + b > np {
                        for i in (1..np).rev() {
                            let j = (rng.next_u64() % (i as u64 + 1)) as usize;
                            order.swap(i, j);
                        }
                        cursor = 0;
                    }
                    cursor += b;
                    order[cursor - b..cursor].to_vec()
                }
                _ => (0..np).collect(),
            };
            let cur = Readout {
                scores: params[..k].to_vec(),
                log_tau: params[k],
            };
            let (loss, grad) = cur.gradient(train, &batch, &mut used);
            for (s, g) in gsum.iter_mut().zip(&grad[..k]) {
                *s += g.abs();
            }
            adam.step(&mut params, &grad);
            step_loss.push(loss);
            progress(step, loss);
            if step % every == 0 || step == opts.steps {
                record(&params, step, &mut report_curve);
            }
        }
        let readout = Readout {
            scores: params[..k].to_vec(),
            log_tau: params[k],
        };
        let (final_loss, train_accuracy) = readout.evaluate(train);
        let gmax = gsum.iter().cloned().fold(0.0, f64::max);
        let prototypes_with_gradient = gsum
            .iter()
            .filter(|&&g| gmax > 0.0 && g > 1e-6 * gmax)
            .count();
        Ok(FitResult {
            readout,
            final_loss,
            step_loss,
            train_accuracy,
            report_curve,
            prototypes_with_gradient,
        })
    }
}
