//! `travpro selftest`: is travpro right, and how fast, on this adapter? The parity fixtures are
//! embedded in the binary with PyTorch's outputs (transformers + PEFT, float64: the same files as
//! `tests/parity.rs`), so a new Jetson or GPU checks itself with nothing but the binary.
//!
//! Checks: f32 parity (max |Δ| ≤ 1e-4 of the reference's std for π, d, φ, as the CI gate); where
//! the adapter offers them, f16 and the cooperative-matrix path against the same references with
//! the order gate of `tests/f16.rs` (d's cell-pair order ≥ 99.9 %, max |Δπ| ≤ 1e-2); a path the
//! adapter lacks is SKIPPED, never PASS. Then a timed forward of a model at batch 1 and at the
//! largest batch that fits (up to 8); `--quick` times batch 1 only, within a time budget, so that
//! it takes seconds even where a forward takes seconds (SwiftShader, lavapipe under qemu).

use super::bench;
use super::preprocess;
use crate::gpu::Gpu;
use crate::model::weights::{Tensor, TensorFile};
use crate::model::{GemmPath, Maps, Precision, Student, StudentOptions, StudentWeights};
use crate::ops::frame::Frame;
use crate::ops::linear::Tile;
use anyhow::{Context, Result};
use serde::Serialize;
use std::sync::Arc;

/// The f32 parity bound (the CI gate of tests/parity.rs).
pub const F32_BOUND: f64 = 1e-4;
/// The reduced-precision gates (tests/f16.rs).
pub const ORDER_BOUND: f64 = 0.999;
pub const PI_BOUND: f32 = 1e-2;

struct Embedded {
    name: &'static str,
    files: &'static [(&'static str, &'static [u8])],
    lora: bool,
    images: &'static [&'static [u8]],
    expected: &'static [u8],
}

macro_rules! fixture_file {
    ($dir:literal, $f:literal) => {
        (
            $f,
            include_bytes!(concat!("../../tests/fixtures/", $dir, "/", $f)) as &[u8],
        )
    };
}

const FIXTURES: &[Embedded] = &[
    Embedded {
        name: "a_hd48_reg4 (LoRA q,k,v,o; 4 registers)",
        files: &[
            fixture_file!("a_hd48_reg4", "backbone/config.json"),
            fixture_file!("a_hd48_reg4", "backbone/model.safetensors"),
            fixture_file!("a_hd48_reg4", "lora/adapter_config.json"),
            fixture_file!("a_hd48_reg4", "lora/adapter_model.safetensors"),
            fixture_file!("a_hd48_reg4", "heads.safetensors"),
        ],
        lora: true,
        images: &[
            include_bytes!("../../tests/fixtures/a_hd48_reg4/img0.png"),
            include_bytes!("../../tests/fixtures/a_hd48_reg4/img1.png"),
        ],
        expected: include_bytes!("../../tests/fixtures/a_hd48_reg4/expected.safetensors"),
    },
    Embedded {
        name: "c_hd24_reg1_gated (gated SiLU MLP, patch 8)",
        files: &[
            fixture_file!("c_hd24_reg1_gated", "backbone/config.json"),
            fixture_file!("c_hd24_reg1_gated", "backbone/model.safetensors"),
            fixture_file!("c_hd24_reg1_gated", "heads.safetensors"),
        ],
        lora: false,
        images: &[
            include_bytes!("../../tests/fixtures/c_hd24_reg1_gated/img0.png"),
            include_bytes!("../../tests/fixtures/c_hd24_reg1_gated/img1.png"),
        ],
        expected: include_bytes!("../../tests/fixtures/c_hd24_reg1_gated/expected.safetensors"),
    },
];

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "UPPERCASE")]
pub enum Status {
    Pass,
    Fail,
    Skipped,
}

#[derive(Clone, Debug, Serialize)]
pub struct Check {
    pub name: String,
    pub status: Status,
    pub detail: String,
}

#[derive(Clone, Debug, Serialize)]
pub struct Timing {
    pub batch: usize,
    pub latency_ms: f64,
    pub images_per_s: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub adapter: String,
    pub checks: Vec<Check>,
    pub model: String,
    pub timings: Vec<Timing>,
    /// the batch with the most images/s
    pub best_batch: Option<usize>,
    /// every GPU buffer created in the run (weights and plans; nothing is freed)
    pub gpu_buffer_bytes: u64,
    /// set when the adapter is a CPU driver
    pub note: Option<String>,
}

impl Report {
    /// Every check that ran passed.
    pub fn passed(&self) -> bool {
        self.checks.iter().all(|c| c.status != Status::Fail)
    }

    pub fn count(&self, s: Status) -> usize {
        self.checks.iter().filter(|c| c.status == s).count()
    }
}

/// A fixture's weights (written to a temporary folder and loaded as `convert` loads parts), its
/// decoded images and PyTorch's outputs.
fn load(f: &Embedded) -> Result<(StudentWeights, Vec<image::RgbImage>, TensorFile)> {
    let dir = tempfile::tempdir().context("a temporary folder for the embedded fixtures")?;
    for (name, bytes) in f.files {
        let p = dir.path().join(name);
        std::fs::create_dir_all(p.parent().expect("a file in a folder"))?;
        std::fs::write(&p, bytes)?;
    }
    let lora = dir.path().join("lora");
    let w = StudentWeights::from_parts(
        &dir.path().join("backbone"),
        f.lora.then_some(lora.as_path()),
        &dir.path().join("heads.safetensors"),
    )?;
    let images = f
        .images
        .iter()
        .map(|b| preprocess::decode_bytes(b))
        .collect::<Result<Vec<_>>>()?;
    let expected = TensorFile::parse(f.expected, "embedded expected outputs")?;
    Ok((w, images, expected))
}

fn row(t: &Tensor, i: usize) -> &[f32] {
    let per = t.data.len() / t.shape[0].max(1);
    &t.data[i * per..(i + 1) * per]
}

/// max |got − want| / std(want).
fn rel_err(got: &[f32], want: &[f32]) -> f64 {
    let n = want.len().max(1) as f64;
    let mean = want.iter().map(|&v| v as f64).sum::<f64>() / n;
    let std = (want.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n).sqrt();
    let max = got
        .iter()
        .zip(want)
        .map(|(&a, &b)| (a as f64 - b as f64).abs())
        .fold(
            0.0,
            |m: f64, v| if v.is_nan() { f64::INFINITY } else { m.max(v) },
        );
    if got.len() != want.len() {
        return f64::INFINITY;
    }
    max / std.max(1e-12)
}

/// The share of cell pairs (i < j, within each image) whose order of d agrees (ties count only
/// when tied in both).
fn order_agreement(got: &[Maps], want: &Tensor) -> f64 {
    let (mut agree, mut pairs) = (0usize, 0usize);
    for (i, m) in got.iter().enumerate() {
        let (a, b) = (row(want, i), &m.preference);
        for p in 0..a.len().min(b.len()) {
            for q in p + 1..a.len().min(b.len()) {
                pairs += 1;
                agree +=
                    ((a[p] - a[q]).partial_cmp(&0.0) == (b[p] - b[q]).partial_cmp(&0.0)) as usize;
            }
        }
    }
    agree as f64 / pairs.max(1) as f64
}

fn forward(
    gpu: &Arc<Gpu>,
    f: &Embedded,
    options: StudentOptions,
) -> Result<(Vec<Maps>, TensorFile)> {
    let (w, images, expected) = load(f)?;
    let mut s = Student::with_options(gpu.clone(), &w, options)?;
    let frames: Vec<Frame> = images
        .iter()
        .map(|i| Frame::rgb(i.as_raw(), i.width(), i.height()))
        .collect();
    Ok((s.run_frames(&frames, true)?, expected))
}

fn parity_f32(gpu: &Arc<Gpu>, f: &Embedded) -> Check {
    let name = format!("parity f32 {}", f.name);
    let r = forward(gpu, f, StudentOptions::default()).map(|(maps, e)| {
        let t = &e.tensors;
        let mut worst = [0.0f64; 3];
        for (i, m) in maps.iter().enumerate() {
            worst[0] = worst[0].max(rel_err(&m.nonground, row(&t["nonground"], i)));
            worst[1] = worst[1].max(rel_err(&m.preference, row(&t["preference"], i)));
            worst[2] = worst[2].max(rel_err(
                m.features.as_deref().unwrap_or(&[]),
                row(&t["features"], i),
            ));
        }
        worst
    });
    match r {
        Ok(w) => Check {
            status: if w.iter().all(|&e| e <= F32_BOUND) {
                Status::Pass
            } else {
                Status::Fail
            },
            detail: format!(
                "max |Δ| of π {:.1e}, d {:.1e}, φ {:.1e} of PyTorch's std (bound {F32_BOUND:.0e})",
                w[0], w[1], w[2]
            ),
            name,
        },
        Err(e) => Check {
            name,
            status: Status::Fail,
            detail: format!("{e:#}"),
        },
    }
}

fn reduced(
    gpu: &Arc<Gpu>,
    f: &Embedded,
    label: &str,
    gemm: GemmPath,
    offered: Option<&str>,
) -> Check {
    let name = format!("parity {label} {}", f.name);
    if let Some(why) = offered {
        return Check {
            name,
            status: Status::Skipped,
            detail: why.to_string(),
        };
    }
    let options = StudentOptions {
        precision: Precision::F16,
        gemm,
        tile: Tile::Auto,
    };
    let r = forward(gpu, f, options).map(|(maps, e)| {
        let t = &e.tensors;
        let order = order_agreement(&maps, &t["preference"]);
        let dpi = maps
            .iter()
            .enumerate()
            .flat_map(|(i, m)| {
                m.nonground
                    .iter()
                    .zip(row(&t["nonground"], i))
                    .map(|(a, b)| (a - b).abs())
            })
            .fold(
                0.0f32,
                |m, v| if v.is_nan() { f32::INFINITY } else { m.max(v) },
            );
        (order, dpi)
    });
    match r {
        Ok((order, dpi)) => Check {
            status: if order >= ORDER_BOUND && dpi <= PI_BOUND { Status::Pass } else { Status::Fail },
            detail: format!(
                "order of d on {:.3} % of cell pairs (bound {:.1} %), max |Δπ| {dpi:.1e} (bound {PI_BOUND:.0e})",
                100.0 * order,
                100.0 * ORDER_BOUND
            ),
            name,
        },
        Err(e) => Check { name, status: Status::Fail, detail: format!("{e:#}") },
    }
}

/// `--quick`'s timing budget: past it no further run is added once each figure has one
/// ([`bench::Budget`]), so a slow driver costs three forwards at batch 1.
pub const QUICK_BUDGET_S: f64 = 5.0;

/// Runs every check on `gpu`, then times `model` (`model_name` for the report): at batch 1 and
/// the largest batch that fits, or with `quick` at batch 1 within [`QUICK_BUDGET_S`].
pub fn run(gpu: &Arc<Gpu>, model: &StudentWeights, model_name: &str, quick: bool) -> Report {
    let mut checks: Vec<Check> = FIXTURES.iter().map(|f| parity_f32(gpu, f)).collect();
    let f16 = (!Precision::F16.supported(gpu)).then_some("the adapter has no SHADER_F16");
    checks.extend(
        FIXTURES
            .iter()
            .map(|f| reduced(gpu, f, "f16", GemmPath::Portable, f16)),
    );

    let (mut timings, mut best_batch) = (vec![], None);
    let timed = Student::new(gpu.clone(), model).and_then(|mut s| {
        let top = s.max_batch().min(8);
        let batches = if top > 1 && !quick {
            vec![1, top]
        } else {
            vec![1]
        };
        let opts = bench::BenchOptions {
            batches,
            iters: if quick { 2 } else { 5 },
            warmup: 1,
            profile_reps: 1,
            budget_s: quick.then_some(QUICK_BUDGET_S),
        };
        bench::run(&mut s, &opts)
    });
    match timed {
        Ok(runs) => {
            for r in &runs {
                timings.push(Timing {
                    batch: r.batch,
                    latency_ms: r.p50_ms,
                    images_per_s: r.images_per_s,
                });
            }
            best_batch = runs
                .iter()
                .max_by(|a, b| a.images_per_s.total_cmp(&b.images_per_s))
                .map(|r| r.batch);
            checks.push(Check {
                name: format!("forward {model_name}"),
                status: Status::Pass,
                detail: format!(
                    "ran at batch {}",
                    runs.iter()
                        .map(|r| r.batch.to_string())
                        .collect::<Vec<_>>()
                        .join(" and ")
                ),
            });
        }
        Err(e) => checks.push(Check {
            name: format!("forward {model_name}"),
            status: Status::Fail,
            detail: format!("{e:#}"),
        }),
    }
    // last: a driver that cannot build a cooperative-matrix pipeline may lose the device
    let coop = (!gpu.coop_matrix()).then_some(
        "the adapter offers no 16×16×16 f16→f32 cooperative matrix (or TRAVPRO_COOP_MATRIX=0)",
    );
    let coop = coop.or(f16);
    checks.extend(
        FIXTURES
            .iter()
            .map(|f| reduced(gpu, f, "coop", GemmPath::Coop, coop)),
    );
    Report {
        adapter: gpu.describe(),
        checks,
        model: model_name.to_string(),
        timings,
        best_batch,
        gpu_buffer_bytes: gpu.buffer_bytes(),
        note: bench::cpu_adapter_note(gpu),
    }
}

/// The report as text: one PASS/FAIL/SKIPPED line per check, the timings, a closing verdict.
pub fn format(r: &Report) -> String {
    let mut s = format!("travpro selftest on {}\n", r.adapter);
    for c in &r.checks {
        let tag = match c.status {
            Status::Pass => "PASS",
            Status::Fail => "FAIL",
            Status::Skipped => "SKIPPED",
        };
        s += &format!("{tag:<8} {}: {}\n", c.name, c.detail);
    }
    for t in &r.timings {
        s += &format!(
            "speed    {} batch {}: {:.1} ms a batch, {:.2} images/s{}\n",
            r.model,
            t.batch,
            t.latency_ms,
            t.images_per_s,
            if Some(t.batch) == r.best_batch {
                " (best)"
            } else {
                ""
            }
        );
    }
    s += &format!(
        "memory   {:.1} MB of GPU buffers\n",
        r.gpu_buffer_bytes as f64 / 1e6
    );
    if let Some(n) = &r.note {
        s += &format!("note     {n}\n");
    }
    s += &format!(
        "selftest {}: {} checks passed, {} failed, {} skipped\n",
        if r.passed() { "PASSED" } else { "FAILED" },
        r.count(Status::Pass),
        r.count(Status::Fail),
        r.count(Status::Skipped)
    );
    s
}
