//! End-to-end parity with PyTorch (transformers DINOv3ViTModel + peft LoRA + the heads) on the
//! fixtures written by tools/make_fixtures.py: π, d and φ within 1e-4 of the reference's std.

mod common;
use common::*;
use std::path::Path;
use travpro::model::{Site, Student, StudentWeights};
use travpro::pipeline::preprocess;

const TOL: f64 = 1e-4;

struct Fixture {
    name: &'static str,
    lora: bool,
    site: bool,
}

const FIXTURES: &[Fixture] = &[
    Fixture {
        name: "a_hd48_reg4",
        lora: true,
        site: true,
    },
    Fixture {
        name: "b_hd64_reg0",
        lora: true,
        site: true,
    },
    Fixture {
        name: "c_hd24_reg1_gated",
        lora: false,
        site: false,
    },
];

fn parts(f: &Fixture) -> StudentWeights {
    let dir = fixture(f.name);
    let lora = dir.join("lora");
    StudentWeights::from_parts(
        &dir.join("backbone"),
        f.lora.then_some(lora.as_path()),
        &dir.join("heads.safetensors"),
    )
    .unwrap_or_else(|e| panic!("{}: {e:#}", f.name))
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

fn check(
    name: &str,
    maps: &[travpro::model::Maps],
    expected: &std::collections::BTreeMap<String, travpro::model::weights::Tensor>,
    pref_key: &str,
) {
    assert_eq!(
        maps.len(),
        expected["nonground"].shape[0],
        "{name}: image count"
    );
    for (i, m) in maps.iter().enumerate() {
        let e_pi = rel_err(&m.nonground, item(&expected["nonground"], i));
        let e_d = rel_err(&m.preference, item(&expected[pref_key], i));
        let e_f = rel_err(m.features.as_ref().unwrap(), item(&expected["features"], i));
        println!("{name} image {i}: rel err π {e_pi:.2e}, d {e_d:.2e}, φ {e_f:.2e}");
        assert!(
            e_pi < TOL && e_d < TOL && e_f < TOL,
            "{name} image {i}: π {e_pi:e} d {e_d:e} φ {e_f:e}"
        );
    }
}

#[test]
fn parts_match_pytorch() {
    for f in FIXTURES {
        let w = parts(f);
        let dir = fixture(f.name);
        let expected = read_tensors(&dir.join("expected.safetensors"));
        let mut s = Student::new(gpu(), &w).unwrap();
        let maps = s.run(&images(&dir, &w), true).unwrap();
        check(f.name, &maps, &expected, "preference");
    }
}

#[test]
fn packed_file_equals_parts_and_f16_stays_close() {
    let tmp = tempfile::tempdir().unwrap();
    for f in FIXTURES {
        let w = parts(f);
        let dir = fixture(f.name);
        let x = images(&dir, &w);
        let want = Student::new(gpu(), &w).unwrap().run(&x, true).unwrap();
        let path = tmp.path().join(format!("{}.safetensors", f.name));
        w.write_packed(&path, safetensors::Dtype::F32).unwrap();
        let packed = StudentWeights::read_packed(&path).unwrap();
        assert_eq!(packed.config, w.config);
        let got = Student::new(gpu(), &packed).unwrap().run(&x, true).unwrap();
        assert_eq!(
            got, want,
            "{}: packed f32 must score bit-identically to the parts",
            f.name
        );

        w.write_packed(&path, safetensors::Dtype::F16).unwrap();
        let half = StudentWeights::read_packed(&path).unwrap();
        let got = Student::new(gpu(), &half).unwrap().run(&x, false).unwrap();
        for (g, e) in got.iter().zip(&want) {
            let dpi = g
                .nonground
                .iter()
                .zip(&e.nonground)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(dpi < 2e-2, "{}: f16 storage moved π by {dpi}", f.name);
        }
    }
}

#[test]
fn batch_equals_one_by_one() {
    let f = &FIXTURES[1];
    let w = parts(f);
    let x = images(&fixture(f.name), &w);
    let mut s = Student::new(gpu(), &w).unwrap();
    let all = s.run(&x, true).unwrap();
    let per = s.input_len();
    for (i, chunk) in x.chunks(per).enumerate() {
        let one = s.run(chunk, true).unwrap();
        assert!(rel_err(&one[0].preference, &all[i].preference) < 1e-6);
        assert!(
            rel_err(
                one[0].features.as_ref().unwrap(),
                all[i].features.as_ref().unwrap()
            ) < 1e-6
        );
    }
}

#[test]
fn site_adapters_switch_on_one_loaded_model() {
    for f in FIXTURES.iter().filter(|f| f.site) {
        let w = parts(f);
        let dir = fixture(f.name);
        let expected = read_tensors(&dir.join("expected.safetensors"));
        let x = images(&dir, &w);
        let mut s = Student::new(gpu(), &w).unwrap();
        let site = Site::read(&dir.join("site.safetensors"), w.config.heads.channels).unwrap();
        s.set_site(Some(&site)).unwrap();
        check(
            f.name,
            &s.run(&x, true).unwrap(),
            &expected,
            "preference_site",
        );
        // a second site on the same model: zero residual but b = 1.5 shifts every d by 1.5
        let shift = Site {
            weight: vec![0.0; w.config.heads.channels],
            bias: 1.5,
            metadata: Default::default(),
        };
        s.set_site(Some(&shift)).unwrap();
        let shifted = s.run(&x, false).unwrap();
        s.set_site(None).unwrap();
        let plain = s.run(&x, false).unwrap();
        check(f.name, &s.run(&x, true).unwrap(), &expected, "preference");
        for (a, b) in shifted.iter().zip(&plain) {
            for (u, v) in a.preference.iter().zip(&b.preference) {
                assert!((u - v - 1.5).abs() < 1e-5);
            }
            assert_eq!(a.nonground, b.nonground);
        }
    }
}

#[test]
fn site_file_for_another_width_is_refused() {
    let dir = fixture("a_hd48_reg4");
    let e = Site::read(&dir.join("site.safetensors"), 25)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("residual.weight") && e.contains("[1, 24]") && e.contains("[1, 25]"),
        "{e}"
    );
}
