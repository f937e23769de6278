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

pub mod cases;
pub mod op;
pub mod studio;
#[allow(unused_imports)]
pub use op::{check, rel_err, Tol, F32_SUM};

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

/// `k`'s WGSL parsed and validated by naga (errors shown against the source), then its override
/// constants applied for its entry point: the module a driver is given.
pub fn naga_module(k: &travpro::ops::KernelSource) -> (naga::Module, naga::valid::ModuleInfo) {
    let key = k.key();
    let src = k.full_wgsl().unwrap();
    let module = naga::front::wgsl::parse_str(&src)
        .unwrap_or_else(|e| panic!("{key} does not parse:\n{}", e.emit_to_string(&src)));
    let info = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    )
    .validate(&module)
    .unwrap_or_else(|e| panic!("{key} does not validate:\n{}", e.emit_to_string(&src)));
    let mut constants = naga::back::PipelineConstants::default();
    for (name, value) in k.constants() {
        constants.insert(name.to_string(), *value);
    }
    let (module, info) = naga::back::pipeline_constants::process_overrides(
        &module,
        &info,
        Some((naga::ShaderStage::Compute, k.entry_point())),
        &constants,
    )
    .unwrap_or_else(|e| panic!("{key}: override constants: {e}"));
    (module.into_owned(), info.into_owned())
}
