//! `travpro eval`: pairwise ranking accuracy on ordered region pairs, and the pixel AUROC of π.

use super::{load_site, print_errors, ModelSource, Outcome};
use crate::gpu::Gpu;
use crate::pipeline::engine::EngineExt;
use crate::pipeline::evaluate::{self, Request};
use crate::pipeline::{inputs, pairs};
use anyhow::Result;
use std::path::{Path, PathBuf};

/// `eval`'s inputs and flags.
#[derive(Clone, Debug)]
pub struct EvalRun {
    pub model: ModelSource,
    /// site adapter whose d′ is evaluated
    pub adapter: Option<PathBuf>,
    /// pair file (JSONL)
    pub pairs: Option<PathBuf>,
    /// non-ground file (JSONL)
    pub nonground: Option<PathBuf>,
    /// one JSON object instead of the table
    pub json: bool,
    /// images per GPU batch
    pub batch: usize,
    /// refuse image and mask paths outside this directory
    pub root: Option<PathBuf>,
    /// score these precomputed maps instead of a model (`model`, `adapter` unused)
    pub maps: Option<evaluate::MapSource>,
}

/// Runs `eval`: reads the pair and non-ground files, scores every image they name, prints the
/// accuracy (overall and per relation) and the AUROC. Some lines skipped: [`Outcome::SomeFailed`].
pub fn run(o: &EvalRun) -> Result<Outcome> {
    let (pair_list, mut errors) = match &o.pairs {
        Some(p) => pairs::read_pairs_in(p, o.root.as_deref())?,
        None => (vec![], vec![]),
    };
    let unparsed = errors.len();
    let (ng, ng_errors) = match &o.nonground {
        Some(p) => pairs::read_nonground_in(p, o.root.as_deref())?,
        None => (vec![], vec![]),
    };
    errors.extend(ng_errors);
    let req = Request {
        sets: vec![&pair_list],
        nonground: &ng,
        want_phi: false,
        moments_of: None,
        batch: o.batch,
    };
    let ev = match &o.maps {
        Some(src) => {
            // map paths are relative to the JSONL file naming the image
            let base = |f: &Option<PathBuf>| {
                f.as_deref()
                    .and_then(Path::parent)
                    .map(Path::to_path_buf)
                    .unwrap_or_default()
            };
            evaluate::evaluate_maps(src, &req, &base(&o.pairs), &base(&o.nonground))
        }
        None => {
            let weights = o.model.load()?;
            let site = o
                .adapter
                .as_deref()
                .map(|p| load_site(p, &weights))
                .transpose()?;
            let mut engine = o.model.engine(Gpu::new()?, &weights)?;
            if let Some(site) = site {
                let id = engine.add_site(site);
                engine.set_site(Some(id))?;
            }
            engine.evaluate(&req, &mut |_, _| {})
        }
    };
    let pairs_path = o.pairs.clone().unwrap_or_default();
    let rep = evaluate::report(&pairs_path, &pair_list, &ev.summaries[0]);
    errors.extend(rep.errors.iter().cloned());
    errors.extend(evaluate::with_file(
        ev.nonground_errors,
        o.nonground.as_deref().unwrap_or(Path::new("")),
    ));
    print_errors(&errors);
    let auroc = match &ev.auroc {
        Some(Ok(a)) => Some(*a),
        Some(Err(e)) => {
            eprintln!("travpro: non-ground AUROC: {e}");
            errors.push(pairs::LineError {
                file: o.nonground.clone().unwrap_or_default(),
                line: 0,
                message: e.clone(),
            });
            None
        }
        None => None,
    };
    let skipped = rep.skipped + unparsed;
    if o.json {
        print_json(&rep, skipped, auroc.as_ref());
    } else {
        if o.pairs.is_some() {
            print_table(&rep, skipped, ev.frames);
        }
        if let Some(a) = auroc {
            println!(
                "non-ground AUROC: {:.4} over {} pixels ({:.1}% non-ground)",
                a.auroc,
                a.positives + a.negatives,
                100.0 * a.positives as f64 / (a.positives + a.negatives) as f64
            );
        }
    }
    Ok(Outcome::of(errors.is_empty()))
}

fn print_json(
    rep: &evaluate::PairReport,
    skipped: usize,
    auroc: Option<&crate::metrics::AurocResult>,
) {
    println!("{}", evaluate::report_json(rep, skipped, auroc));
}

fn print_table(rep: &evaluate::PairReport, skipped: usize, frames: usize) {
    println!(
        "pairs: {} scored, {skipped} skipped, {}",
        rep.pairs,
        inputs::count(frames, "image")
    );
    match rep.accuracy() {
        Some(a) => {
            println!("accuracy: {a:.4} ({}/{})", rep.correct, rep.pairs)
        }
        None => println!("accuracy: n/a (no pair was scored)"),
    }
    let width = rep.relations.keys().map(|k| k.len()).max().unwrap_or(0);
    for (k, &(n, c)) in &rep.relations {
        println!("  {k:width$}  {n:6} pairs  {:.4}", c as f64 / n as f64);
    }
}
