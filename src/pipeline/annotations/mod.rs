//! `travpro pairs`: the paper's P_sem, P_cond and non-ground labels built from existing
//! annotations ("Pairwise Preference Supervision": "All pairs are constructed automatically from
//! existing annotations").
//!
//! A spec ([`spec`]) names sources: semantic ones (one label map per image: a region is (image,
//! class) covering at least `min_region` of the image) and image-label ones (one label per image,
//! its folder's name: a region is the whole image), each with class relations ([`relations`]).
//! [`plan`] does everything that needs no file read (spec, listing, relations, output checks) and
//! fails before any work; [`Plan::run`] reads every label map once, in parallel, writing each
//! non-ground mask as its map is decoded and keeping only per-image class pixel counts
//! ([`scan`]), samples every class pair from its own stream ([`sample`]) and writes the lists
//! and the summary ([`files`]).

pub mod files;
pub mod relations;
pub mod sample;
pub mod scan;
pub mod spec;

use anyhow::{bail, Context, Result};
use relations::ClassPair;
use scan::{Counts, Listed, Lookup};
use serde::Serialize;
use serde_json::{json, Value};
use spec::{Kind, Source, Spec, Values};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The most pairs one spec may ask for, over every class pair of every source (about 2 GB of
/// JSONL; the paper's teacher is fit on 22,800).
pub const MAX_PAIRS: u64 = 10_000_000;

/// A source with its images and class pairs.
pub struct Planned {
    pub listed: Vec<Listed>,
    pub pairs: Vec<ClassPair>,
    /// image labels: every label among the images, sorted (its classes)
    pub labels: Vec<String>,
}

/// Everything decided before any image or label map is read.
pub struct Plan {
    pub spec: Spec,
    pub name: String,
    pub sources: Vec<Planned>,
}

/// An input that could not be used: the image (relative to the root) and why.
#[derive(Clone, Debug)]
pub struct Failure {
    pub image: String,
    pub message: String,
}

/// What a run wrote.
pub struct Built {
    pub summary: Value,
    pub failures: Vec<Failure>,
    /// class pairs skipped for want of regions, one line each
    pub warnings: Vec<String>,
}

pub fn expand(src: &Source, labels: &[String], per_class_pair: u64) -> Result<Vec<ClassPair>> {
    let ctx = || format!("{} {:?}", src.kind_name(), src.name);
    match &src.kind {
        Kind::Semantic(sem) => {
            let is_class = |c: &str| sem.class_index(c).is_some();
            let is_ng = |c: &str| sem.class_index(c).is_some_and(|i| sem.nonground[i]);
            relations::class_pairs(&src.relations, per_class_pair, &|r| {
                relations::expand_classes(r, &is_class, &is_ng)
            })
        }
        Kind::ImageLabels => relations::class_pairs(&src.relations, per_class_pair, &|r| {
            relations::expand_patterns(r, labels)
        }),
    }
    .with_context(ctx)
}

/// Reads the spec, lists every source, expands and checks the relations and refuses outputs
/// that would overwrite files travpro did not write: every error here exits 2 before any work.
pub fn plan(spec_path: &Path, name: &str) -> Result<Plan> {
    files::check_name(name)?;
    let spec = spec::read(spec_path)?;
    if !spec.root.is_dir() {
        bail!(
            "{}: the root {} is not a folder",
            spec_path.display(),
            spec.root.display()
        );
    }
    let out_dir = spec.root.join(name);
    let mut sources = Vec::new();
    for src in &spec.sources {
        let listed = scan::list(&spec, src, &out_dir).with_context(|| {
            format!(
                "{}: {} {:?}",
                spec_path.display(),
                src.kind_name(),
                src.name
            )
        })?;
        let labels: Vec<String> = match src.kind {
            Kind::ImageLabels => {
                let set: BTreeSet<&str> = listed.iter().map(|l| l.label.as_str()).collect();
                set.into_iter().map(String::from).collect()
            }
            Kind::Semantic(_) => Vec::new(),
        };
        let pairs = expand(src, &labels, spec.per_class_pair)
            .with_context(|| spec_path.display().to_string())?;
        sources.push(Planned {
            listed,
            pairs,
            labels,
        });
    }
    let plan = Plan {
        spec,
        name: name.to_string(),
        sources,
    };
    let total: u64 = plan
        .sources
        .iter()
        .flat_map(|p| &p.pairs)
        .map(|c| c.count)
        .sum();
    if total > MAX_PAIRS {
        bail!(
            "{}: the relations ask for {total} pairs, over travpro's bound {MAX_PAIRS}",
            spec_path.display()
        );
    }
    plan.check_paths()?;
    files::check_outputs(&plan.spec.root, name, &plan.masks())?;
    Ok(plan)
}

impl Plan {
    fn semantic(&self) -> impl Iterator<Item = (&Source, &Planned)> {
        self.spec
            .sources
            .iter()
            .zip(&self.sources)
            .filter(|(s, _)| matches!(s.kind, Kind::Semantic(_)))
    }

    /// Every mask path, relative to the root.
    fn masks(&self) -> Vec<String> {
        self.semantic()
            .flat_map(|(_, p)| {
                p.listed
                    .iter()
                    .map(|l| scan::mask_path(&self.name, &l.image))
            })
            .collect()
    }

    /// Two images with one mask path, or a label map inside the output folder, are errors.
    fn check_paths(&self) -> Result<()> {
        let mut by_mask: BTreeMap<String, &str> = BTreeMap::new();
        let inside = format!("{}/", self.name);
        for (src, p) in self.semantic() {
            for l in &p.listed {
                if l.label.starts_with(&inside) {
                    bail!(
                        "semantic {:?}: the label map {} of {} is inside the output folder {}",
                        src.name,
                        l.label,
                        l.image,
                        self.name
                    );
                }
                if let Some(prev) = by_mask.insert(scan::mask_path(&self.name, &l.image), &l.image)
                {
                    bail!(
                        "the images {prev} and {} would share the mask {}: rename one",
                        l.image,
                        scan::mask_path(&self.name, &l.image)
                    );
                }
            }
        }
        Ok(())
    }

    /// Label maps (semantic images) to read: the progress bar's length.
    pub fn label_maps(&self) -> u64 {
        self.semantic().map(|(_, p)| p.listed.len() as u64).sum()
    }

    /// Reads every image, samples, writes the lists and the summary. `tick` is called once a
    /// label map.
    pub fn run(&self, tick: &(dyn Fn() + Sync)) -> Result<Built> {
        use rayon::prelude::*;
        let root = &self.spec.root;
        let mut failures = Vec::new();
        let mut warnings = Vec::new();
        let mut lines: [Vec<String>; 2] = [Vec::new(), Vec::new()];
        let mut nonground = Vec::new();
        let mut reports = Vec::new();
        for (src, p) in self.spec.sources.iter().zip(&self.sources) {
            let failed_before = failures.len();
            let (regions, classes, report) = match &src.kind {
                Kind::Semantic(sem) => {
                    let lookup = Lookup::new(sem, self.spec.unlabelled);
                    let counts: Vec<Result<Counts>> = p
                        .listed
                        .par_iter()
                        .map(|l| {
                            let mask = root.join(scan::mask_path(&self.name, &l.image));
                            let r = scan::scan_semantic(root, l, &lookup, &mask);
                            tick();
                            r
                        })
                        .collect();
                    let names: Vec<String> = sem.classes.iter().map(|c| c.name.clone()).collect();
                    let mut ok = Vec::new();
                    for (l, c) in p.listed.iter().zip(counts) {
                        match c {
                            Ok(c) => {
                                nonground.push(json_line(&NongroundLine {
                                    image: &l.image,
                                    mask: &scan::mask_path(&self.name, &l.image),
                                }));
                                ok.push(Some(c));
                            }
                            Err(e) => {
                                failures.push(Failure {
                                    image: l.image.clone(),
                                    message: format!("{e:#}"),
                                });
                                ok.push(None);
                            }
                        }
                    }
                    let (regions, totals) =
                        semantic_regions(&ok, names.len(), self.spec.min_region);
                    let report = semantic_report(&names, &ok, &regions, &totals);
                    (regions, names, report)
                }
                Kind::ImageLabels => {
                    let read: Vec<Result<(usize, usize)>> = p
                        .listed
                        .par_iter()
                        .map(|l| scan::image_size(&root.join(&l.image)))
                        .collect();
                    let mut regions = vec![Vec::new(); p.labels.len()];
                    let mut good = 0usize;
                    for (i, (l, r)) in p.listed.iter().zip(read).enumerate() {
                        match r {
                            Ok(_) => {
                                let c = p.labels.binary_search(&l.label).expect("a listed label");
                                regions[c].push(i);
                                good += 1;
                            }
                            Err(e) => failures.push(Failure {
                                image: l.image.clone(),
                                message: format!("{e:#}"),
                            }),
                        }
                    }
                    let classes = p.labels.clone();
                    let per: BTreeMap<&str, Value> = classes
                        .iter()
                        .zip(&regions)
                        .map(|(c, r)| (c.as_str(), json!({ "regions": r.len() })))
                        .collect();
                    let report = json!({ "images_read": good, "classes": per });
                    (regions, classes, report)
                }
            };
            let (drawn, pair_reports) =
                self.sample_source(src, p, &classes, &regions, &mut warnings);
            let which = usize::from(matches!(src.kind, Kind::ImageLabels));
            lines[which].extend(drawn);
            let mut r = report;
            r["name"] = json!(src.name);
            r["kind"] = json!(src.kind_name());
            r["images"] = json!(p.listed.len());
            r["failed"] = json!(failures.len() - failed_before);
            r["class_pairs"] = Value::Array(pair_reports);
            reports.push(r);
        }
        self.write(lines, nonground, reports, &failures, warnings, root)
    }

    /// Draws every class pair of a source; the JSONL lines and one report per class pair.
    fn sample_source(
        &self,
        src: &Source,
        p: &Planned,
        classes: &[String],
        regions: &[Vec<usize>],
        warnings: &mut Vec<String>,
    ) -> (Vec<String>, Vec<Value>) {
        let index = |c: &str| {
            classes
                .iter()
                .position(|x| x == c)
                .expect("a class of the source")
        };
        let same_image = matches!(&src.kind, Kind::Semantic(s) if !s.cross_image);
        let mut out = Vec::new();
        let mut reports = Vec::new();
        for cp in &p.pairs {
            let (a, b) = (index(&cp.pos), index(&cp.neg));
            let cands = sample::Candidates::new(&regions[a], &regions[b], same_image);
            let mut report = json!({
                "relation": cp.relation, "pos": cp.pos, "neg": cp.neg, "requested": cp.count,
                "candidates": cands.len(), "pairs": 0, "repeats": 0, "skipped": Value::Null,
            });
            if cands.is_empty() {
                let why = if regions[a].is_empty() {
                    format!("no eligible region of {}", cp.pos)
                } else if regions[b].is_empty() {
                    format!("no eligible region of {}", cp.neg)
                } else {
                    format!(
                        "no image holds eligible regions of both {} and {}",
                        cp.pos, cp.neg
                    )
                };
                warnings.push(format!(
                    "{}: {}>{}: {why}: skipped",
                    src.name, cp.pos, cp.neg
                ));
                report["skipped"] = json!(why);
                reports.push(report);
                continue;
            }
            let key = sample::stream_key(self.spec.seed, &src.name, &cp.pos, &cp.neg);
            let mut rng = crate::seed::SplitMix64::new(key);
            let (picks, repeats) = sample::draw(&mut rng, cands.len(), cp.count);
            for k in picks {
                let (i, j) = cands.get(k);
                out.push(self.pair_line(src, p, (a, i), (b, j), &cp.relation));
            }
            report["pairs"] = json!(cp.count);
            report["repeats"] = json!(repeats);
            reports.push(report);
        }
        (out, reports)
    }

    fn pair_line(
        &self,
        src: &Source,
        p: &Planned,
        pos: (usize, usize),
        neg: (usize, usize),
        relation: &str,
    ) -> String {
        let region = |(class, image): (usize, usize)| -> Value {
            let l = &p.listed[image];
            let mut r = RegionOut {
                image: &l.image,
                mask: None,
                label: None,
                color: None,
            };
            if let Kind::Semantic(sem) = &src.kind {
                r.mask = Some(&l.label);
                match &sem.classes[class].values {
                    Values::Ids(v) if v.len() == 1 => r.label = Some(json!(v[0])),
                    Values::Ids(v) => r.label = Some(json!(v)),
                    Values::Colors(v) if v.len() == 1 => r.color = Some(json!(v[0])),
                    Values::Colors(v) => r.color = Some(json!(v)),
                }
            }
            serde_json::to_value(&r).expect("plain JSON")
        };
        json_line(&PairLine {
            pos: region(pos),
            neg: region(neg),
            relation,
        })
    }

    fn write(
        &self,
        lines: [Vec<String>; 2],
        nonground: Vec<String>,
        reports: Vec<Value>,
        failures: &[Failure],
        warnings: Vec<String>,
        root: &Path,
    ) -> Result<Built> {
        let [sem, cond] = lines;
        let text = |v: &[String]| v.iter().map(|l| format!("{l}\n")).collect::<String>();
        let [all_f, sem_f, cond_f, ng_f] = files::jsonl_files(&self.name);
        let contents = [
            (all_f, text(&[sem.clone(), cond.clone()].concat())),
            (sem_f, text(&sem)),
            (cond_f, text(&cond)),
            (ng_f, text(&nonground)),
        ];
        let mut hashes = BTreeMap::new();
        for (rel, body) in &contents {
            crate::util::write_atomic(&root.join(rel), body.as_bytes())?;
            hashes.insert(rel.clone(), files::hash_hex(body.as_bytes()));
        }
        let sum = |k: &str| -> u64 {
            reports
                .iter()
                .flat_map(|r| r["class_pairs"].as_array().cloned().unwrap_or_default())
                .map(|c| c[k].as_u64().unwrap_or(0))
                .sum()
        };
        let skipped = reports
            .iter()
            .flat_map(|r| r["class_pairs"].as_array().cloned().unwrap_or_default())
            .filter(|c| !c["skipped"].is_null())
            .count();
        let class_pairs: usize = self.sources.iter().map(|p| p.pairs.len()).sum();
        let images: usize = self.sources.iter().map(|p| p.listed.len()).sum();
        let summary = json!({
            "written_by": files::WRITER,
            "spec": self.spec.path.file_name().map(|n| n.to_string_lossy().into_owned()),
            "spec_hash": format!("{:016x}", self.spec.hash),
            "name": self.name,
            "seed": self.spec.seed,
            "per_class_pair": self.spec.per_class_pair,
            "min_region": self.spec.min_region,
            "unlabelled": match self.spec.unlabelled { spec::Unlabelled::Nonground => "nonground", spec::Unlabelled::Ground => "ground" },
            "sources": reports,
            "totals": {
                "images": images,
                "label_maps_read": nonground.len(),
                "masks": nonground.len(),
                "failed": failures.len(),
                "class_pairs": class_pairs,
                "skipped_class_pairs": skipped,
                "pairs": sem.len() + cond.len(),
                "sem_pairs": sem.len(),
                "cond_pairs": cond.len(),
                "repeats": sum("repeats"),
            },
            "failed": failures.iter().map(|f| json!({ "image": f.image, "error": f.message })).collect::<Vec<_>>(),
            "files": hashes,
        });
        let dir = root.join(&self.name);
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("cannot create {}", dir.display()))?;
        let mut body = serde_json::to_string_pretty(&summary)?;
        body.push('\n');
        crate::util::write_atomic(&root.join(files::summary_file(&self.name)), body.as_bytes())?;
        Ok(Built {
            summary,
            failures: failures.to_vec(),
            warnings,
        })
    }

    /// Where the outputs are (the root).
    pub fn root(&self) -> PathBuf {
        self.spec.root.clone()
    }
}

#[derive(Serialize)]
struct PairLine<'a> {
    pos: Value,
    neg: Value,
    relation: &'a str,
}

/// A region as the pair files hold it (keys in this order).
#[derive(Serialize)]
struct RegionOut<'a> {
    image: &'a str,
    #[serde(skip_serializing_if = "Option::is_none")]
    mask: Option<&'a str>,
    #[serde(skip_serializing_if = "Option::is_none")]
    label: Option<Value>,
    #[serde(skip_serializing_if = "Option::is_none")]
    color: Option<Value>,
}

#[derive(Serialize)]
struct NongroundLine<'a> {
    image: &'a str,
    mask: &'a str,
}

fn json_line<T: Serialize>(v: &T) -> String {
    serde_json::to_string(v).expect("plain JSON")
}

/// Per class: the images whose share of it is at least `min_region` (and not zero); and the
/// class pixel totals (unlabelled last) with the pixel total.
fn semantic_regions(
    counts: &[Option<Counts>],
    n: usize,
    min_region: f64,
) -> (Vec<Vec<usize>>, (Vec<u64>, u64)) {
    let mut regions = vec![Vec::new(); n];
    let mut totals = vec![0u64; n + 1];
    let mut pixels = 0u64;
    for (i, c) in counts.iter().enumerate() {
        let Some(c) = c else { continue };
        pixels += c.pixels;
        for (k, &px) in c.per_class.iter().enumerate() {
            totals[k] += px;
            if k < n && px > 0 && px as f64 >= min_region * c.pixels as f64 {
                regions[k].push(i);
            }
        }
    }
    (regions, (totals, pixels))
}

fn semantic_report(
    names: &[String],
    counts: &[Option<Counts>],
    regions: &[Vec<usize>],
    (totals, pixels): &(Vec<u64>, u64),
) -> Value {
    let share = |px: u64| {
        if *pixels > 0 {
            px as f64 / *pixels as f64
        } else {
            0.0
        }
    };
    let classes: BTreeMap<&str, Value> = names
        .iter()
        .enumerate()
        .map(|(k, n)| {
            (
                n.as_str(),
                json!({ "regions": regions[k].len(), "pixel_share": share(totals[k]) }),
            )
        })
        .collect();
    json!({
        "label_maps_read": counts.iter().filter(|c| c.is_some()).count(),
        "pixels": pixels,
        "unlabelled_share": share(totals[names.len()]),
        "classes": classes,
    })
}
