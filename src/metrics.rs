//! The paper's metrics, as plain functions over numbers (no GPU, no files but the AUROC's own
//! spill files): region coverage and score, pairwise accuracy, and the exact pixel AUROC.

use crate::ops::pool::window;
use anyhow::{bail, Context, Result};
use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::io::{BufReader, BufWriter, Read, Write};

/// Coverage `c` [gh, gw]: the pixel mask (`h`×`w`, true inside) pooled to the grid by adaptive
/// average pooling, with the same windows as the student's feature pooling.
pub fn coverage(mask: &[bool], h: usize, w: usize, gh: usize, gw: usize) -> Vec<f64> {
    debug_assert_eq!(mask.len(), h * w);
    // column sums per window first (separable), then rows
    let cols: Vec<(usize, usize)> = (0..gw).map(|j| window(j, w, gw)).collect();
    let mut out = vec![0f64; gh * gw];
    for i in 0..gh {
        let (r0, r1) = window(i, h, gh);
        for (j, &(c0, c1)) in cols.iter().enumerate() {
            let mut n = 0usize;
            for r in r0..r1 {
                n += mask[r * w + c0..r * w + c1].iter().filter(|&&m| m).count();
            }
            out[i * gw + j] = n as f64 / ((r1 - r0) * (c1 - c0)) as f64;
        }
    }
    out
}

/// Region score `Σ c·d / Σ c`, or `None` for an empty region (Σ c = 0).
pub fn region_score(c: &[f64], d: &[f32]) -> Option<f64> {
    let total: f64 = c.iter().sum();
    if total <= 0.0 {
        return None;
    }
    Some(
        c.iter()
            .zip(d)
            .map(|(&ci, &di)| ci * di as f64)
            .sum::<f64>()
            / total,
    )
}

/// A pair is correct when the preferred region scores strictly higher (ties are wrong).
pub fn pair_correct(pos: f64, neg: f64) -> bool {
    pos > neg
}

/// Maps an f32 to a u32 whose unsigned order is the float order (NaN excluded by the caller).
fn order_key(v: f32) -> u32 {
    // -0.0 + 0.0 = +0.0: the two zeros are one value (a tie), as `==` says
    let b = (v + 0.0).to_bits();
    if b & 0x8000_0000 != 0 {
        !b
    } else {
        b | 0x8000_0000
    }
}

/// One sorted, de-duplicated run: (key, positives, negatives).
type Entry = (u32, u64, u64);

/// Exact pixel AUROC (Mann–Whitney U with ties counted half) over any number of images, in
/// bounded memory: each image's pixels are sorted into a run of distinct values and spilled to a
/// temporary file; runs are merged `MAX_RUNS` at a time, and the final merge computes
/// AUROC = (Σ over positives of [#negatives below + ½ #negatives equal]) / (P·N).
pub struct Auroc {
    runs: Vec<tempfile::NamedTempFile>,
    positives: u64,
    negatives: u64,
}

const MAX_RUNS: usize = 16;

/// The result of [`Auroc::finish`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AurocResult {
    pub auroc: f64,
    pub positives: u64,
    pub negatives: u64,
}

fn write_run(entries: impl Iterator<Item = Entry>) -> Result<tempfile::NamedTempFile> {
    let f = tempfile::NamedTempFile::new().context("creating an AUROC spill file")?;
    let mut w = BufWriter::new(f.reopen()?);
    for (k, p, n) in entries {
        w.write_all(&k.to_le_bytes())?;
        w.write_all(&p.to_le_bytes())?;
        w.write_all(&n.to_le_bytes())?;
    }
    w.flush()?;
    Ok(f)
}

struct RunReader(BufReader<std::fs::File>);

impl RunReader {
    fn next(&mut self) -> Result<Option<Entry>> {
        let mut b = [0u8; 20];
        match self.0.read_exact(&mut b) {
            Ok(()) => Ok(Some((
                u32::from_le_bytes(b[0..4].try_into().unwrap()),
                u64::from_le_bytes(b[4..12].try_into().unwrap()),
                u64::from_le_bytes(b[12..20].try_into().unwrap()),
            ))),
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => Ok(None),
            Err(e) => Err(e.into()),
        }
    }
}

/// Merges runs in key order, summing counts of equal keys, into `sink`.
fn merge(
    runs: &[tempfile::NamedTempFile],
    mut sink: impl FnMut(Entry) -> Result<()>,
) -> Result<()> {
    let mut readers: Vec<RunReader> = runs
        .iter()
        .map(|r| Ok(RunReader(BufReader::new(r.reopen()?))))
        .collect::<Result<_>>()?;
    let mut heap = BinaryHeap::new();
    let mut heads: Vec<Option<Entry>> = Vec::with_capacity(readers.len());
    for (i, r) in readers.iter_mut().enumerate() {
        let e = r.next()?;
        if let Some((k, _, _)) = e {
            heap.push(Reverse((k, i)));
        }
        heads.push(e);
    }
    let mut cur: Option<Entry> = None;
    while let Some(Reverse((_, i))) = heap.pop() {
        let e = heads[i].take().expect("heap entries have heads");
        cur = match cur {
            Some((k, p, n)) if k == e.0 => Some((k, p + e.1, n + e.2)),
            Some(c) => {
                sink(c)?;
                Some(e)
            }
            None => Some(e),
        };
        heads[i] = readers[i].next()?;
        if let Some((k, _, _)) = heads[i] {
            heap.push(Reverse((k, i)));
        }
    }
    if let Some(c) = cur {
        sink(c)?;
    }
    Ok(())
}

impl Default for Auroc {
    fn default() -> Self {
        Self::new()
    }
}

impl Auroc {
    pub fn new() -> Auroc {
        Auroc {
            runs: Vec::new(),
            positives: 0,
            negatives: 0,
        }
    }

    /// Adds one image's pixels: `scores[i]` with label `positive[i]`.
    pub fn add(&mut self, scores: &[f32], positive: &[bool]) -> Result<()> {
        if scores.len() != positive.len() {
            bail!(
                "AUROC: {} scores but {} labels",
                scores.len(),
                positive.len()
            );
        }
        if let Some(v) = scores.iter().find(|v| v.is_nan()) {
            bail!("AUROC: score {v} is not a number");
        }
        let mut keyed: Vec<(u32, bool)> = scores
            .iter()
            .zip(positive)
            .map(|(&s, &p)| (order_key(s), p))
            .collect();
        keyed.sort_unstable_by_key(|e| e.0);
        let mut entries: Vec<Entry> = Vec::new();
        for (k, p) in keyed {
            match entries.last_mut() {
                Some(e) if e.0 == k => {
                    if p {
                        e.1 += 1
                    } else {
                        e.2 += 1
                    }
                }
                _ => entries.push((k, p as u64, (!p) as u64)),
            }
            if p {
                self.positives += 1
            } else {
                self.negatives += 1
            }
        }
        self.runs.push(write_run(entries.into_iter())?);
        if self.runs.len() > MAX_RUNS {
            // stream the merge into a single new run file
            let f = tempfile::NamedTempFile::new()?;
            {
                let mut w = BufWriter::new(f.reopen()?);
                merge(&self.runs, |(k, p, n)| {
                    w.write_all(&k.to_le_bytes())?;
                    w.write_all(&p.to_le_bytes())?;
                    w.write_all(&n.to_le_bytes())?;
                    Ok(())
                })?;
                w.flush()?;
            }
            self.runs = vec![f];
        }
        Ok(())
    }

    /// The AUROC over everything added; an error when either class is empty.
    pub fn finish(self) -> Result<AurocResult> {
        if self.positives == 0 || self.negatives == 0 {
            bail!(
                "AUROC needs both classes: {} non-ground and {} ground pixels",
                self.positives,
                self.negatives
            );
        }
        let mut neg_below = 0u64;
        let mut u = 0f64;
        merge(&self.runs, |(_, p, n)| {
            u += p as f64 * (neg_below as f64 + 0.5 * n as f64);
            neg_below += n;
            Ok(())
        })?;
        Ok(AurocResult {
            auroc: u / (self.positives as f64 * self.negatives as f64),
            positives: self.positives,
            negatives: self.negatives,
        })
    }
}

/// Exact AUROC of one in-memory set (tests and small uses).
pub fn auroc(scores: &[f32], positive: &[bool]) -> Result<f64> {
    let mut a = Auroc::new();
    a.add(scores, positive)?;
    Ok(a.finish()?.auroc)
}
