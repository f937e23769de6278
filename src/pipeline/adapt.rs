//! The adaptation driver behind `travpro adapt` and the studio's Adapt view, on one loaded
//! [`Engine`]: one forward per image of the TRAIN and VAL pairs with φ read back
//! ([`score_sets`]), then the pair differences, the AdamW fit ([`crate::model::adapt::fit_with`])
//! and the site with its metadata ([`fit_site`]). The student runs without a site: the fit is of
//! d′ = d + wᵀφ + b on the student's own d.

use super::engine::{Engine, EngineExt};
use super::evaluate::{self, Evaluation, Request};
use super::pairs::{LineError, Pair};
use crate::model::adapt::{self, AdaptOptions, AdaptResult, Moments, PairDiff};
use crate::model::Site;
use anyhow::Result;
use std::collections::HashMap;
use std::path::Path;

/// One set of pairs and the file it came from (line errors name it).
#[derive(Clone, Copy)]
pub struct PairSet<'a> {
    pub file: &'a Path,
    pub pairs: &'a [Pair],
}

/// Where a run is, for a progress display.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Step {
    /// images of the pairs scored so far, of all
    Scoring { done: usize, total: usize },
    /// AdamW steps taken, of all
    Fitting { step: usize, steps: usize },
}

/// The TRAIN and VAL pairs scored: what the fit needs, and what went wrong by line.
pub struct Scored {
    pub evaluation: Evaluation,
    /// pairs skipped (a region that failed or was empty), by file and line
    pub errors: Vec<LineError>,
    pub train: Vec<PairDiff>,
    pub val: Vec<PairDiff>,
    /// φ moments over the TRAIN pairs' frames (the penalty's cells)
    pub moments: Moments,
}

/// Scores every image of `train` and `val` once (φ read back; `batch` images per GPU batch) on
/// `engine`'s student without a site (the active one is restored afterwards).
pub fn score_sets(
    engine: &mut Engine,
    train: PairSet<'_>,
    val: PairSet<'_>,
    batch: usize,
    progress: &mut dyn FnMut(Step),
) -> Result<Scored> {
    let active = engine.site();
    engine.set_site(None)?;
    let req = Request {
        sets: vec![train.pairs, val.pairs],
        nonground: &[],
        want_phi: true,
        moments_of: Some(0),
        batch,
    };
    let ev = engine.evaluate(&req, &mut |done, total| {
        progress(Step::Scoring { done, total })
    });
    engine.set_site(active)?;
    let mut errors = Vec::new();
    for (set, sums) in [(train, &ev.summaries[0]), (val, &ev.summaries[1])] {
        errors.extend(evaluate::report(set.file, set.pairs, sums).errors);
    }
    let train_d = evaluate::pair_diffs(&ev.summaries[0]);
    let val_d = evaluate::pair_diffs(&ev.summaries[1]);
    let mut ev = ev;
    let moments = ev.moments.take().expect("moments were requested");
    Ok(Scored {
        evaluation: ev,
        errors,
        train: train_d,
        val: val_d,
        moments,
    })
}

/// A fit site and what it came from.
pub struct SiteFit {
    pub fit: AdaptResult,
    /// w, b and the metadata (`model`, the pair counts, the result, the options)
    pub site: Site,
    pub train_pairs: usize,
    pub val_pairs: usize,
}

/// Fits the site on scored pairs (`model`: the fingerprint of the model they were scored on,
/// kept in the site's metadata). Fails when either set has no usable pair.
pub fn fit_site(
    scored: &Scored,
    opts: &AdaptOptions,
    model: String,
    progress: &mut dyn FnMut(Step),
) -> Result<SiteFit> {
    opts.check()?;
    let (train, val) = (&scored.train, &scored.val);
    if train.is_empty() || val.is_empty() {
        anyhow::bail!(
            "adapt needs usable TRAIN and VAL pairs: {} TRAIN, {} VAL",
            train.len(),
            val.len()
        );
    }
    let fit = adapt::fit_with(train, val, &scored.moments, opts, &mut |step| {
        progress(Step::Fitting {
            step,
            steps: opts.steps,
        })
    });
    let site = Site {
        weight: fit.weight.iter().map(|&v| v as f32).collect(),
        bias: fit.bias as f32,
        metadata: site_metadata(model, train.len(), val.len(), &fit, opts),
    };
    Ok(SiteFit {
        fit,
        site,
        train_pairs: train.len(),
        val_pairs: val.len(),
    })
}

/// The site file's metadata: the model it was fit on, the pair counts, the fit's result and
/// its options.
fn site_metadata(
    model: String,
    train_pairs: usize,
    val_pairs: usize,
    fit: &AdaptResult,
    opts: &AdaptOptions,
) -> HashMap<String, String> {
    let mut meta = HashMap::new();
    for (k, v) in [
        ("model", model),
        ("train_pairs", train_pairs.to_string()),
        ("val_pairs", val_pairs.to_string()),
        ("val_accuracy_step0", format!("{}", fit.val_accuracy_step0)),
        ("val_accuracy", format!("{}", fit.val_accuracy)),
        ("step", fit.step.to_string()),
        ("fell_back", fit.fell_back.to_string()),
        ("beta", opts.beta.to_string()),
        ("lr", opts.lr.to_string()),
        ("steps", opts.steps.to_string()),
        ("weight_decay", opts.weight_decay.to_string()),
        ("seed", opts.seed.to_string()),
    ] {
        meta.insert(k.to_string(), v);
    }
    meta
}
