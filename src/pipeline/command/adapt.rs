//! `travpro adapt`: fits a site adapter d′ = d + wᵀφ + b from a few target pairs (the student
//! stays frozen): evaluation of φ over the TRAIN and VAL pairs, the pair differences, the AdamW
//! fit ([`crate::model::adapt::fit`]), the site file with its metadata, the report.

use super::{print_errors, ModelSource, Outcome};
use crate::gpu::Gpu;
use crate::model::adapt::{self, AdaptOptions, AdaptResult};
use crate::model::Site;
use crate::pipeline::evaluate::{self, Request};
use crate::pipeline::{inputs, pairs};
use anyhow::Result;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// `adapt`'s inputs and flags.
#[derive(Clone, Debug)]
pub struct AdaptRun {
    pub model: ModelSource,
    /// TRAIN pairs (JSONL), the only ones with a gradient
    pub pairs: PathBuf,
    /// VAL pairs (JSONL): pick the step to keep
    pub val: PathBuf,
    /// output site file
    pub output: PathBuf,
    pub fit: AdaptOptions,
    /// the result and the VAL curve as JSON
    pub json: bool,
    /// images per GPU batch
    pub batch: usize,
    /// refuse image and mask paths outside this directory
    pub root: Option<PathBuf>,
}

/// Runs `adapt`. Skipped pair lines: [`Outcome::SomeFailed`] (the site is still written).
pub fn run(o: &AdaptRun) -> Result<Outcome> {
    let opts = &o.fit;
    opts.check()?;
    if o.batch == 0 {
        anyhow::bail!("--batch must be at least 1");
    }
    let (train_file, val) = (&o.pairs, &o.val);
    let (train, mut errors) = pairs::read_pairs_in(train_file, o.root.as_deref())?;
    let (valp, val_errors) = pairs::read_pairs_in(val, o.root.as_deref())?;
    errors.extend(val_errors);
    {
        let mut read: Vec<&Path> = vec![train_file, val];
        read.extend(o.model.model.as_deref());
        for p in train.iter().chain(&valp) {
            read.push(&p.pos.image);
            read.push(&p.neg.image);
        }
        inputs::refuse_output_is_input(&o.output, &read)?;
    }
    if train_file
        .canonicalize()
        .ok()
        .is_some_and(|t| val.canonicalize().ok() == Some(t))
    {
        eprintln!(
            "travpro: warning: --pairs and --val are the same file ({}): the VAL accuracy then measures fit, not generalisation",
            val.display()
        );
    }
    let weights = o.model.load()?;
    let mut student = o.model.student(Gpu::new()?, &weights)?;
    let req = Request {
        sets: vec![&train, &valp],
        nonground: &[],
        want_phi: true,
        moments_of: Some(0),
        batch: o.batch,
    };
    let ev = evaluate::evaluate(&mut student, &req);
    for (file, set, sums) in [
        (train_file, &train, &ev.summaries[0]),
        (val, &valp, &ev.summaries[1]),
    ] {
        errors.extend(evaluate::report(file, set, sums).errors);
    }
    print_errors(&errors);
    let train_d = evaluate::pair_diffs(&ev.summaries[0]);
    let val_d = evaluate::pair_diffs(&ev.summaries[1]);
    if train_d.is_empty() || val_d.is_empty() {
        anyhow::bail!(
            "adapt needs usable TRAIN and VAL pairs: {} TRAIN, {} VAL",
            train_d.len(),
            val_d.len()
        );
    }
    let moments = ev.moments.expect("moments were requested");
    let fit = adapt::fit(&train_d, &val_d, &moments, opts);
    let site = Site {
        weight: fit.weight.iter().map(|&v| v as f32).collect(),
        bias: fit.bias as f32,
        metadata: site_metadata(
            weights.fingerprint(),
            train_d.len(),
            val_d.len(),
            &fit,
            opts,
        ),
    };
    site.write(&o.output)?;
    if o.json {
        print_json(&fit, train_d.len(), val_d.len(), &o.output);
    } else {
        println!(
            "TRAIN: {}, VAL: {}, {}",
            inputs::count(train_d.len(), "pair"),
            inputs::count(val_d.len(), "pair"),
            inputs::count(ev.frames, "frame")
        );
        print_curve(&fit, opts.steps, &o.output);
    }
    Ok(Outcome::of(errors.is_empty()))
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

fn print_json(fit: &AdaptResult, train_pairs: usize, val_pairs: usize, output: &Path) {
    let curve: Vec<_> = fit
        .curve
        .iter()
        .map(
            |c| serde_json::json!({"step": c.step, "loss": c.loss, "val_accuracy": c.val_accuracy}),
        )
        .collect();
    println!(
        "{}",
        serde_json::json!({
            "train_pairs": train_pairs, "val_pairs": val_pairs,
            "val_accuracy_step0": fit.val_accuracy_step0, "val_accuracy": fit.val_accuracy,
            "step": fit.step, "fell_back": fit.fell_back, "output": output.display().to_string(),
            "curve": curve,
        })
    );
}

/// The VAL curve at every tenth of the steps and the kept step, then what was written.
fn print_curve(fit: &AdaptResult, steps: usize, output: &Path) {
    let every = (steps / 10).max(1);
    println!("  step      loss   VAL acc");
    for c in fit
        .curve
        .iter()
        .filter(|c| c.step % every == 0 || c.step == fit.step)
    {
        let mark = if c.step == fit.step { "  <- kept" } else { "" };
        println!(
            "  {:4}  {:8.4}   {:.4}{mark}",
            c.step, c.loss, c.val_accuracy
        );
    }
    if fit.fell_back {
        println!(
            "no step beat step 0 on VAL ({:.4}): wrote w = 0, b = 0 to {}",
            fit.val_accuracy_step0,
            output.display()
        );
    } else {
        println!(
            "kept step {}: VAL accuracy {:.4} -> {:.4}; wrote {}",
            fit.step,
            fit.val_accuracy_step0,
            fit.val_accuracy,
            output.display()
        );
    }
}
