//! On-site adaptation: the residual head d′ = d + wᵀφ + b (w ∈ ℝ^C′, b ∈ ℝ, both starting at 0),
//! fit by AdamW on
//!
//!   L = Σ_pairs −log σ(s̄′(R⁺) − s̄′(R⁻)) + β·⟨(wᵀφ + b)²⟩
//!
//! over the TRAIN pairs, the mean running over every grid cell of the target frames, while the
//! student stays frozen. With region means s̄(R) and φ̄(R) (coverage-weighted), s̄′(R) =
//! s̄(R) + wᵀφ̄(R) + b, so a pair needs only Δs = s̄(R⁺) − s̄(R⁻) and Δφ = φ̄(R⁺) − φ̄(R⁻) (b
//! cancels), and the penalty only the cells' mean μ and second moment S:
//! ⟨(wᵀφ + b)²⟩ = wᵀSw + 2b·wᵀμ + b². VAL pairs get no gradient: they pick the step to keep.

use crate::seed::Rng;

/// A pair reduced to what the fit needs.
#[derive(Clone, Debug)]
pub struct PairDiff {
    /// s̄(R⁺) − s̄(R⁻)
    pub ds: f64,
    /// φ̄(R⁺) − φ̄(R⁻)
    pub dphi: Vec<f64>,
}

impl PairDiff {
    fn margin(&self, w: &[f64]) -> f64 {
        self.ds + self.dphi.iter().zip(w).map(|(a, b)| a * b).sum::<f64>()
    }
}

/// Mean and second moment of φ over the target frames' grid cells.
#[derive(Clone, Debug)]
pub struct Moments {
    pub count: usize,
    pub mean: Vec<f64>,
    /// S [C′, C′], row-major
    pub second: Vec<f64>,
}

impl Moments {
    pub fn new(channels: usize) -> Moments {
        Moments {
            count: 0,
            mean: vec![0.0; channels],
            second: vec![0.0; channels * channels],
        }
    }

    /// Adds the cells of one frame (`phi` [cells, C′]).
    pub fn add(&mut self, phi: &[f32]) {
        let c = self.mean.len();
        for cell in phi.chunks_exact(c) {
            self.count += 1;
            for i in 0..c {
                let fi = cell[i] as f64;
                self.mean[i] += fi;
                let row = &mut self.second[i * c..(i + 1) * c];
                for (j, r) in row.iter_mut().enumerate() {
                    *r += fi * cell[j] as f64;
                }
            }
        }
    }

    /// Turns sums into means (call once, after every frame was added).
    pub fn finish(mut self) -> Moments {
        let n = self.count.max(1) as f64;
        self.mean.iter_mut().for_each(|v| *v /= n);
        self.second.iter_mut().for_each(|v| *v /= n);
        self
    }
}

#[derive(Clone, Debug)]
pub struct AdaptOptions {
    pub beta: f64,
    pub lr: f64,
    pub steps: usize,
    pub weight_decay: f64,
    /// TRAIN pairs per step (sampled with `seed`); `None` = all pairs every step
    pub batch_pairs: Option<usize>,
    pub seed: u64,
}

impl AdaptOptions {
    /// Refuses options no fit can use: β ≥ 0 and weight decay ≥ 0 (finite), a finite positive
    /// learning rate, at least one step, at least one pair per step.
    pub fn check(&self) -> anyhow::Result<()> {
        if !(self.beta.is_finite() && self.beta >= 0.0) {
            anyhow::bail!("--beta {}: β must be a finite number ≥ 0", self.beta);
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            anyhow::bail!(
                "--lr {}: the learning rate must be a finite number > 0",
                self.lr
            );
        }
        if self.steps == 0 {
            anyhow::bail!("--steps 0: at least 1 step");
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            anyhow::bail!(
                "--weight-decay {}: must be a finite number ≥ 0",
                self.weight_decay
            );
        }
        if self.batch_pairs == Some(0) {
            anyhow::bail!("--batch-pairs 0: at least 1 pair per step");
        }
        Ok(())
    }
}

impl Default for AdaptOptions {
    fn default() -> Self {
        AdaptOptions {
            beta: 0.1,
            lr: 0.05,
            steps: 300,
            weight_decay: 0.0,
            batch_pairs: None,
            seed: 0,
        }
    }
}

/// One evaluated step of the fit.
#[derive(Clone, Debug, PartialEq)]
pub struct CurvePoint {
    pub step: usize,
    /// the TRAIN objective L at this step's parameters
    pub loss: f64,
    pub val_accuracy: f64,
}

#[derive(Clone, Debug)]
pub struct AdaptResult {
    pub weight: Vec<f64>,
    pub bias: f64,
    /// the kept step (0 = the unadapted student)
    pub step: usize,
    pub val_accuracy_step0: f64,
    pub val_accuracy: f64,
    pub curve: Vec<CurvePoint>,
    /// true when no step beat step 0 on VAL and the result is w = 0, b = 0
    pub fell_back: bool,
}

pub(crate) fn log_sigmoid(z: f64) -> f64 {
    // log σ(z) = −softplus(−z), stable both ways
    if z >= 0.0 {
        -(-z).exp().ln_1p()
    } else {
        z - z.exp().ln_1p()
    }
}

pub(crate) fn sigmoid(z: f64) -> f64 {
    if z >= 0.0 {
        1.0 / (1.0 + (-z).exp())
    } else {
        let e = z.exp();
        e / (1.0 + e)
    }
}

/// Fraction of pairs whose adapted margin is strictly positive (ties are wrong).
pub fn accuracy(pairs: &[PairDiff], w: &[f64]) -> f64 {
    if pairs.is_empty() {
        return 0.0;
    }
    pairs.iter().filter(|p| p.margin(w) > 0.0).count() as f64 / pairs.len() as f64
}

fn objective(train: &[PairDiff], m: &Moments, beta: f64, w: &[f64], b: f64) -> f64 {
    let pair: f64 = train.iter().map(|p| -log_sigmoid(p.margin(w))).sum();
    beta * penalty(m, w, b) + pair
}

fn penalty(m: &Moments, w: &[f64], b: f64) -> f64 {
    let c = w.len();
    let mut q = 0.0;
    for i in 0..c {
        q += w[i]
            * m.second[i * c..(i + 1) * c]
                .iter()
                .zip(w)
                .map(|(s, x)| s * x)
                .sum::<f64>();
    }
    let wm: f64 = w.iter().zip(&m.mean).map(|(a, b)| a * b).sum();
    q + 2.0 * b * wm + b * b
}

/// Fits (w, b) on `train`, keeping the step with the highest accuracy on `val` (the earliest on
/// ties); falls back to w = 0, b = 0 when no step beats step 0.
pub fn fit(
    train: &[PairDiff],
    val: &[PairDiff],
    moments: &Moments,
    opts: &AdaptOptions,
) -> AdaptResult {
    fit_with(train, val, moments, opts, &mut |_| {})
}

/// [`fit`], calling `on_step(step)` after each AdamW step (a progress display).
#[allow(clippy::needless_range_loop)] // the AdamW update reads like its equations
pub fn fit_with(
    train: &[PairDiff],
    val: &[PairDiff],
    moments: &Moments,
    opts: &AdaptOptions,
    on_step: &mut dyn FnMut(usize),
) -> AdaptResult {
    let c = moments.mean.len();
    let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8f64);
    let mut w = vec![0f64; c];
    let mut b = 0f64;
    let (mut mw, mut vw) = (vec![0f64; c], vec![0f64; c]);
    let (mut mb, mut vb) = (0f64, 0f64);
    let mut rng = Rng::new(opts.seed);
    let acc0 = accuracy(val, &w);
    let mut curve = vec![CurvePoint {
        step: 0,
        loss: objective(train, moments, opts.beta, &w, b),
        val_accuracy: acc0,
    }];
    let (mut best_acc, mut best_step, mut best_w, mut best_b) = (acc0, 0usize, w.clone(), b);
    let mut batch: Vec<usize> = (0..train.len()).collect();
    for step in 1..=opts.steps {
        if let Some(k) = opts.batch_pairs.filter(|&k| k < train.len()) {
            batch = (0..k)
                .map(|_| (rng.next_u64() % train.len() as u64) as usize)
                .collect();
        }
        // gradient of L (pair term over the batch, rescaled to the full sum)
        let scale = train.len() as f64 / batch.len().max(1) as f64;
        let mut gw = vec![0f64; c];
        let mut gb = 0f64;
        for &i in &batch {
            let p = &train[i];
            let g = -sigmoid(-p.margin(&w)) * scale;
            for (gk, dk) in gw.iter_mut().zip(&p.dphi) {
                *gk += g * dk;
            }
        }
        let wm: f64 = w.iter().zip(&moments.mean).map(|(a, m)| a * m).sum();
        for i in 0..c {
            let sw: f64 = moments.second[i * c..(i + 1) * c]
                .iter()
                .zip(&w)
                .map(|(s, x)| s * x)
                .sum();
            gw[i] += opts.beta * (2.0 * sw + 2.0 * b * moments.mean[i]);
        }
        gb += opts.beta * (2.0 * wm + 2.0 * b);
        // AdamW (decoupled weight decay, as torch.optim.AdamW)
        let t = step as i32;
        let (c1, c2) = (1.0 - b1.powi(t), 1.0 - b2.powi(t));
        for i in 0..c {
            w[i] *= 1.0 - opts.lr * opts.weight_decay;
            mw[i] = b1 * mw[i] + (1.0 - b1) * gw[i];
            vw[i] = b2 * vw[i] + (1.0 - b2) * gw[i] * gw[i];
            w[i] -= opts.lr * (mw[i] / c1) / ((vw[i] / c2).sqrt() + eps);
        }
        b *= 1.0 - opts.lr * opts.weight_decay;
        mb = b1 * mb + (1.0 - b1) * gb;
        vb = b2 * vb + (1.0 - b2) * gb * gb;
        b -= opts.lr * (mb / c1) / ((vb / c2).sqrt() + eps);

        let acc = accuracy(val, &w);
        curve.push(CurvePoint {
            step,
            loss: objective(train, moments, opts.beta, &w, b),
            val_accuracy: acc,
        });
        if acc > best_acc {
            (best_acc, best_step, best_w, best_b) = (acc, step, w.clone(), b);
        }
        on_step(step);
    }
    let fell_back = best_step == 0;
    AdaptResult {
        weight: best_w,
        bias: best_b,
        step: best_step,
        val_accuracy_step0: acc0,
        val_accuracy: best_acc,
        curve,
        fell_back,
    }
}
