//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use travpro::gpu::Gpu;
use travpro::model::weights::{Tensor, TensorFile};

/// The adapter the environment selects (lavapipe in CI). A missing adapter fails the test.
pub fn gpu() -> Arc<Gpu> {
    static G: OnceLock<Arc<Gpu>> = OnceLock::new();
    G.get_or_init(|| {
        Gpu::new().expect("a GPU adapter is required for the tests (install mesa-vulkan-drivers)")
    })
    .clone()
}

pub fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests")
        .join("fixtures")
        .join(name)
}

pub fn read_tensors(path: &Path) -> std::collections::BTreeMap<String, Tensor> {
    TensorFile::read(path)
        .unwrap_or_else(|e| panic!("{}: {e:#}", path.display()))
        .tensors
}

/// The one error metric of every GPU-vs-reference test: max |got − want| / std(want) (ddof 0,
/// in f64), the error on the reference's own scale. Where the reference is constant (a single
/// output, say) it has no spread, and its magnitude |want| is the scale instead. Panics on a
/// length mismatch or a non-finite output.
pub fn rel_err(got: &[f32], want: &[f32]) -> f64 {
    assert_eq!(got.len(), want.len(), "length mismatch");
    assert!(got.iter().all(|v| v.is_finite()), "non-finite output");
    let n = want.len() as f64;
    let mean = want.iter().map(|&v| v as f64).sum::<f64>() / n;
    let std = (want.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n).sqrt();
    let constant = want.iter().all(|&v| v == want[0]);
    let scale = if constant { mean.abs() } else { std };
    let max = got
        .iter()
        .zip(want)
        .map(|(&a, &b)| (a as f64 - b as f64).abs())
        .fold(0.0, f64::max);
    max / scale.max(1e-12)
}

/// A tolerance on [`rel_err`] and the reason for its size.
#[derive(Clone, Copy, Debug)]
pub struct Tol {
    pub bound: f64,
    pub why: &'static str,
}

/// f32 kernels against an f64-accumulating reference: f32 rounding of sums over ≲ 10³ terms.
pub const F32_SUM: Tol = Tol {
    bound: 1e-5,
    why: "f32 accumulation against an f64 reference",
};

/// One case of an op's case table: checks `got` against `want` within `tol` and returns the
/// error (for the worst-case summaries the tests print).
pub fn check(case: &str, got: &[f32], want: &[f32], tol: Tol) -> f64 {
    let e = rel_err(got, want);
    assert!(
        e < tol.bound,
        "{case}: error {e:.3e} (max |Δ| / std of the reference) is not below {:e} ({})",
        tol.bound,
        tol.why
    );
    e
}

/// Rows `i` of a tensor whose first dimension is the batch.
pub fn item(t: &Tensor, i: usize) -> &[f32] {
    let per = t.data.len() / t.shape[0];
    &t.data[i * per..(i + 1) * per]
}

/// Runs the `travpro` binary.
pub fn travpro(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_travpro"))
        .args(args)
        .output()
        .expect("running travpro")
}

/// stdout then stderr, as text.
pub fn text(o: &std::process::Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// An f32 `.npy` file's shape and values.
pub fn npy(path: &Path) -> (Vec<u64>, Vec<f32>) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let f = npyz::NpyFile::new(&bytes[..]).unwrap();
    (f.shape().to_vec(), f.into_vec::<f32>().unwrap())
}

/// Fixture A (LoRA merged) as host weights, and packed into `dir/a.safetensors`.
pub fn packed_a(dir: &Path) -> (PathBuf, travpro::model::StudentWeights) {
    let f = fixture("a_hd48_reg4");
    let w = travpro::model::StudentWeights::from_parts(
        &f.join("backbone"),
        Some(&f.join("lora")),
        &f.join("heads.safetensors"),
    )
    .unwrap();
    let p = dir.join("a.safetensors");
    w.write_packed(&p, safetensors::Dtype::F32).unwrap();
    (p, w)
}
