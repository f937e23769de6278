//! Model-level fidelity of the f16 GEMMs (`Student::with_precision(.., Precision::F16)`) against
//! the f32 student on the committed fixtures (PyTorch parity of f32 is tests/parity.rs).
//!
//! Gates, per fixture:
//! - order agreement of d ≥ 99.9 %: over every pair of cells (i < j) of each image, the pair
//!   agrees when sign(d_i − d_j) is the same at f16 as at f32, where sign ∈ {−1, 0, +1}: a pair
//!   tied at f32 (d_i == d_j exactly) agrees only if it is tied at f16 too, and a pair tied at f16
//!   only does not agree;
//! - max |Δπ| ≤ 1e-2 over every cell of every image.

mod common;
use common::*;
use std::path::Path;
use travpro::gpu::Gpu;
use travpro::model::{Maps, Precision, Student, StudentWeights};
use travpro::pipeline::preprocess;

const FIXTURES: &[(&str, bool)] = &[
    ("a_hd48_reg4", true),
    ("b_hd64_reg0", true),
    ("c_hd24_reg1_gated", false),
];

fn parts(name: &str, lora: bool) -> StudentWeights {
    let dir = fixture(name);
    let l = dir.join("lora");
    StudentWeights::from_parts(
        &dir.join("backbone"),
        lora.then_some(l.as_path()),
        &dir.join("heads.safetensors"),
    )
    .unwrap_or_else(|e| panic!("{name}: {e:#}"))
}

fn images(dir: &Path, w: &StudentWeights) -> Vec<f32> {
    let h = &w.config.heads;
    let mut x = Vec::new();
    for i in 0.. {
        let p = dir.join(format!("img{i}.png"));
        if !p.exists() {
            break;
        }
        x.extend(
            preprocess::load(&p, h.image_w as u32, h.image_h as u32)
                .unwrap()
                .1,
        );
    }
    x
}

/// (agreeing pairs, pairs) of d's order within each image.
fn order_agreement(want: &[Maps], got: &[Maps]) -> (usize, usize) {
    let (mut agree, mut pairs) = (0, 0);
    for (a, b) in want.iter().zip(got) {
        let (da, db) = (&a.preference, &b.preference);
        for i in 0..da.len() {
            for j in i + 1..da.len() {
                let sa = (da[i] - da[j]).partial_cmp(&0.0).expect("finite d");
                let sb = (db[i] - db[j]).partial_cmp(&0.0).expect("finite d");
                pairs += 1;
                agree += (sa == sb) as usize;
            }
        }
    }
    (agree, pairs)
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn f16_gemms_keep_the_order_of_d_and_pi() {
    let g = gpu();
    if !Precision::F16.supported(&g) {
        println!("{}: no SHADER_F16, nothing to compare", g.describe());
        return;
    }
    for &(name, lora) in FIXTURES {
        let w = parts(name, lora);
        let x = images(&fixture(name), &w);
        let full = Student::new(g.clone(), &w).unwrap().run(&x, false).unwrap();
        let mut s = Student::with_precision(g.clone(), &w, Precision::F16).unwrap();
        assert_eq!(s.precision(), Precision::F16);
        let half = s.run(&x, false).unwrap();
        assert_eq!(half.len(), full.len());
        let (agree, pairs) = order_agreement(&full, &half);
        let pct = 100.0 * agree as f64 / pairs as f64;
        let dpi = full
            .iter()
            .zip(&half)
            .map(|(a, b)| max_abs_diff(&a.nonground, &b.nonground))
            .fold(0.0, f32::max);
        let dd = full
            .iter()
            .zip(&half)
            .map(|(a, b)| max_abs_diff(&a.preference, &b.preference))
            .fold(0.0, f32::max);
        let d_err = full
            .iter()
            .zip(&half)
            .map(|(a, b)| rel_err(&b.preference, &a.preference))
            .fold(0.0, f64::max);
        println!(
            "{name}: order agreement of d {agree}/{pairs} = {pct:.3} %, max |Δπ| {dpi:.2e}, \
             max |Δd| {dd:.2e} ({d_err:.2e} of d's std)"
        );
        assert!(pct >= 99.9, "{name}: order agreement {pct:.3} % < 99.9 %");
        assert!(dpi <= 1e-2, "{name}: max |Δπ| {dpi} > 1e-2");
    }
}

#[test]
fn default_precision_is_f32_and_f16_needs_shader_f16() {
    let g = gpu();
    let (name, lora) = FIXTURES[0];
    let w = parts(name, lora);
    assert_eq!(
        Student::new(g.clone(), &w).unwrap().precision(),
        Precision::F32
    );
    // the same adapter opened without SHADER_F16
    let (device, queue) = pollster::block_on(g.adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("no-f16"),
        required_features: wgpu::Features::empty(),
        required_limits: g.limits.clone(),
        ..Default::default()
    }))
    .unwrap();
    let plain = Gpu::from_device(g.adapter.clone(), device, queue);
    let e = Student::with_precision(plain.clone(), &w, Precision::F16)
        .err()
        .expect("f16 on a device without SHADER_F16")
        .to_string();
    assert!(e.contains("SHADER_F16"), "{e}");
    let s = Student::with_precision(plain.clone(), &w, Precision::auto(&plain)).unwrap();
    assert_eq!(s.precision(), Precision::F32);
}
