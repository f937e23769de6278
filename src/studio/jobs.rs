//! The Review and Adapt views' work, on the worker's engine, through the library functions the
//! `eval` and `adapt` commands call: review is `eval --json` on the pair file (the same object,
//! plus each pair's margin); adapt writes the seeded TRAIN/VAL split beside the pair file and
//! runs `adapt` on those two files, so `travpro adapt --pairs <stem>.train.jsonl --val
//! <stem>.val.jsonl` gives the same site file.

use super::error::HttpError;
use super::roots;
use super::status::Status;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use travpro::metrics;
use travpro::model::adapt::AdaptOptions;
use travpro::model::Site;
use travpro::pipeline::adapt::{self, PairSet, Step};
use travpro::pipeline::evaluate::{self, Request};
use travpro::pipeline::pairs::{self, Pair};
use travpro::seed::Rng;
use travpro::{Engine, EngineExt, SiteId};

fn internal(e: anyhow::Error) -> HttpError {
    HttpError::internal(format!("{e:#}"))
}

/// The pair file's pairs as `eval` reads them, and how many lines it could not parse.
fn read(file: &Path) -> Result<(Vec<Pair>, Vec<pairs::LineError>), HttpError> {
    pairs::read_pairs_in(file, None).map_err(|e| HttpError::unprocessable(format!("{e:#}")))
}

fn scoring<'a>(status: &'a Status, task: &str) -> impl FnMut(usize, usize) + 'a {
    let task = task.to_string();
    move |done, total| {
        status.set(json!({"task": task, "phase": "scoring images", "done": done, "total": total}))
    }
}

/// `eval --json` on `file` with the active site, and every pair the model gets wrong (score(pos)
/// ≤ score(neg)), worst margin first.
pub fn review(
    engine: &mut Engine,
    file: &Path,
    batch: usize,
    status: &Status,
) -> Result<Value, HttpError> {
    let (list, errors) = read(file)?;
    let req = Request {
        sets: vec![&list],
        nonground: &[],
        want_phi: false,
        moments_of: None,
        batch,
    };
    let ev = engine.evaluate(&req, &mut scoring(status, "review"));
    let rep = evaluate::report(file, &list, &ev.summaries[0]);
    let summary = evaluate::report_json(&rep, rep.skipped + errors.len(), None);
    let scores = &ev.summaries[0];
    let mut wrong: Vec<(f64, &Pair)> = list
        .iter()
        .zip(scores)
        .filter_map(|(p, s)| match s {
            [Ok(a), Ok(b)] if !metrics::pair_correct(a.score, b.score) => {
                Some((a.score - b.score, p))
            }
            _ => None,
        })
        .collect();
    wrong.sort_by(|a, b| a.0.total_cmp(&b.0));
    let margins: Vec<Value> = list
        .iter()
        .zip(evaluate::pair_margins(scores))
        .map(|(p, m)| json!({"line": p.line, "margin": m}))
        .collect();
    let skipped: Vec<Value> = errors
        .iter()
        .chain(&rep.errors)
        .map(|e| json!({"line": e.line, "message": e.message}))
        .collect();
    Ok(json!({
        "eval": summary,
        "wrong": wrong.iter().map(|(m, p)| json!({"line": p.line, "margin": m, "relation": p.relation})).collect::<Vec<_>>(),
        "margins": margins,
        "skipped": skipped,
    }))
}

/// What the Adapt view asks for.
#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdaptParams {
    /// seed of the TRAIN/VAL split
    #[serde(default)]
    pub split_seed: u64,
    /// share of the pairs held out for VAL (at least one pair each side)
    #[serde(default = "default_val_share")]
    pub val_share: f64,
    /// the site file written in the pair file's folder
    #[serde(default = "default_output")]
    pub output: String,
    #[serde(default = "defaults::beta")]
    pub beta: f64,
    #[serde(default = "defaults::lr")]
    pub lr: f64,
    #[serde(default = "defaults::steps")]
    pub steps: usize,
    #[serde(default)]
    pub weight_decay: f64,
}

mod defaults {
    pub fn beta() -> f64 {
        travpro::model::adapt::AdaptOptions::default().beta
    }
    pub fn lr() -> f64 {
        travpro::model::adapt::AdaptOptions::default().lr
    }
    pub fn steps() -> usize {
        travpro::model::adapt::AdaptOptions::default().steps
    }
}

fn default_val_share() -> f64 {
    1.0 / 3.0
}

fn default_output() -> String {
    "site.safetensors".into()
}

impl AdaptParams {
    pub fn options(&self) -> AdaptOptions {
        AdaptOptions {
            beta: self.beta,
            lr: self.lr,
            steps: self.steps,
            weight_decay: self.weight_decay,
            ..AdaptOptions::default()
        }
    }

    pub fn check(&self) -> Result<(), HttpError> {
        roots::plain_name(&self.output, ".safetensors")?;
        if !(self.val_share > 0.0 && self.val_share < 1.0) {
            return Err(HttpError::bad(
                "val_share must lie strictly between 0 and 1",
            ));
        }
        if self.steps > 100_000 {
            return Err(HttpError::bad("steps: at most 100000"));
        }
        self.options()
            .check()
            .map_err(|e| HttpError::bad(format!("{e:#}")))
    }
}

/// Indices of `n` pairs split into (TRAIN, VAL), each in file order: a seeded shuffle, the first
/// round(n · share) (at least 1, at most n − 1) to VAL.
pub fn split(n: usize, seed: u64, share: f64) -> Result<(Vec<usize>, Vec<usize>), HttpError> {
    if n < 2 {
        return Err(HttpError::conflict(format!(
            "adapt needs at least 2 pairs (one TRAIN, one VAL); the pair file has {n}"
        )));
    }
    let mut order: Vec<usize> = (0..n).collect();
    let mut rng = Rng::new(seed);
    for i in (1..n).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        order.swap(i, j);
    }
    let k = ((n as f64 * share).round() as usize).clamp(1, n - 1);
    let mut val = order[..k].to_vec();
    let mut train = order[k..].to_vec();
    val.sort_unstable();
    train.sort_unstable();
    Ok((train, val))
}

/// The TRAIN and VAL files of an adapt run, as read back.
pub struct Sets {
    pub train: (PathBuf, Vec<Pair>),
    pub val: (PathBuf, Vec<Pair>),
}

pub struct Adapted {
    pub site: Site,
    pub sets: Sets,
    pub report: Value,
}

/// `<stem>.<kind>.jsonl` beside the pair file.
fn beside(file: &Path, kind: &str) -> PathBuf {
    let stem = file.file_stem().map(|s| s.to_string_lossy().into_owned());
    file.with_file_name(format!("{}.{kind}.jsonl", stem.unwrap_or_default()))
}

/// Splits the pair file's pairs, writes the two files, fits and writes the site.
pub fn adapt(
    engine: &mut Engine,
    file: &Path,
    params: &AdaptParams,
    batch: usize,
    fingerprint: &str,
    status: &Status,
) -> Result<Adapted, HttpError> {
    params.check()?;
    let (list, _) = read(file)?;
    let (train_idx, val_idx) = split(list.len(), params.split_seed, params.val_share)?;
    let text = std::fs::read_to_string(file).map_err(|e| internal(e.into()))?;
    let lines: Vec<&str> = text.lines().collect();
    let write = |kind: &str, idx: &[usize]| -> Result<(PathBuf, Vec<Pair>), HttpError> {
        let path = beside(file, kind);
        let mut body: String = idx
            .iter()
            .map(|&i| lines[list[i].line - 1].trim())
            .collect::<Vec<_>>()
            .join("\n");
        body.push('\n');
        travpro::util::write_atomic(&path, body.as_bytes()).map_err(internal)?;
        let (set, _) = read(&path)?;
        Ok((path, set))
    };
    let sets = Sets {
        train: write("train", &train_idx)?,
        val: write("val", &val_idx)?,
    };
    let output = file.with_file_name(&params.output);
    let mut read_paths: Vec<&Path> = vec![file, &sets.train.0, &sets.val.0];
    for p in sets.train.1.iter().chain(&sets.val.1) {
        read_paths.extend([p.pos.image.as_path(), p.neg.image.as_path()]);
    }
    travpro::pipeline::inputs::refuse_output_is_input(&output, &read_paths)
        .map_err(|e| HttpError::bad(format!("{e:#}")))?;
    let opts = params.options();
    let mut progress = |s: Step| {
        status.set(match s {
            Step::Scoring { done, total } => {
                json!({"task": "adapt", "phase": "scoring images", "done": done, "total": total})
            }
            Step::Fitting { step, steps } => {
                json!({"task": "adapt", "phase": "fitting", "done": step, "total": steps})
            }
        })
    };
    let set = |s: &(PathBuf, Vec<Pair>)| (s.0.clone(), s.1.clone());
    let (train, val) = (set(&sets.train), set(&sets.val));
    let scored = adapt::score_sets(
        engine,
        PairSet {
            file: &train.0,
            pairs: &train.1,
        },
        PairSet {
            file: &val.0,
            pairs: &val.1,
        },
        batch,
        &mut progress,
    )
    .map_err(internal)?;
    let fitted = adapt::fit_site(&scored, &opts, fingerprint.to_string(), &mut progress)
        .map_err(|e| HttpError::conflict(format!("{e:#}")))?;
    status.set(json!({"task": "adapt", "phase": "writing the site file"}));
    fitted.site.write(&output).map_err(internal)?;
    let lines_of = |idx: &[usize]| idx.iter().map(|&i| list[i].line).collect::<Vec<_>>();
    let name = |p: &Path| p.file_name().map(|n| n.to_string_lossy().into_owned());
    let fit = &fitted.fit;
    let report = json!({
        "split": {"seed": params.split_seed, "val_share": params.val_share,
                  "train": lines_of(&train_idx), "val": lines_of(&val_idx)},
        "files": {"train": name(&sets.train.0), "val": name(&sets.val.0), "site": params.output},
        "train_pairs": fitted.train_pairs, "val_pairs": fitted.val_pairs,
        "step": fit.step, "fell_back": fit.fell_back,
        "val_accuracy_step0": fit.val_accuracy_step0, "val_accuracy": fit.val_accuracy,
        "curve": fit.curve.iter().map(|c| json!({"step": c.step, "loss": c.loss, "val_accuracy": c.val_accuracy})).collect::<Vec<_>>(),
        "command": format!(
            "travpro adapt --pairs {} --val {} -o {} --beta {} --lr {} --steps {} --weight-decay {} --batch {batch}",
            name(&sets.train.0).unwrap_or_default(), name(&sets.val.0).unwrap_or_default(),
            params.output, opts.beta, opts.lr, opts.steps, opts.weight_decay
        ),
    });
    Ok(Adapted {
        site: fitted.site,
        sets,
        report,
    })
}

/// `eval --json` of the TRAIN and VAL files without the site and with site `id`.
pub fn before_after(
    engine: &mut Engine,
    sets: &Sets,
    id: Option<SiteId>,
    batch: usize,
    status: &Status,
) -> Result<Value, HttpError> {
    let mut out = serde_json::Map::new();
    for (name, site) in [("before", None), ("after", id)] {
        engine.set_site(site).map_err(internal)?;
        let req = Request {
            sets: vec![&sets.train.1, &sets.val.1],
            nonground: &[],
            want_phi: false,
            moments_of: None,
            batch,
        };
        let ev = engine.evaluate(&req, &mut scoring(status, "adapt"));
        let mut per = serde_json::Map::new();
        for (k, (file, list), sums) in [
            ("train", &sets.train, &ev.summaries[0]),
            ("val", &sets.val, &ev.summaries[1]),
        ] {
            let rep = evaluate::report(file, list, sums);
            per.insert(k.into(), evaluate::report_json(&rep, rep.skipped, None));
        }
        out.insert(name.into(), Value::Object(per));
    }
    engine.set_site(None).map_err(internal)?;
    Ok(Value::Object(out))
}
