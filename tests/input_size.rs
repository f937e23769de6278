//! `--input-size`: the student at another resolution, same grid. The truth is PyTorch on fixture A
//! at 48 × 80 (tools/make_input_size_fixtures.py: DINOv3's RoPE on a 3 × 5 patch grid, PEFT LoRA
//! unmerged, pooled to the 3 × 4 output grid, float64), on images already at that size.

mod common;
use common::*;
use travpro::model::{InputSize, Student, StudentWeights};
use travpro::ops::frame::Frame;
use travpro::pipeline::engine::{Engine, EngineOptions};
use travpro::pipeline::preprocess;

fn fixture_a() -> StudentWeights {
    let d = fixture("a_hd48_reg4");
    let lora = d.join("lora");
    StudentWeights::from_parts(
        &d.join("backbone"),
        Some(lora.as_path()),
        &d.join("heads.safetensors"),
    )
    .unwrap()
}

fn images(dir: &str) -> Vec<image::RgbImage> {
    (0..2)
        .map(|i| preprocess::decode_rgb(&fixture(dir).join(format!("img{i}.png"))).unwrap())
        .collect()
}

fn run(w: &StudentWeights, imgs: &[image::RgbImage]) -> Vec<travpro::model::Maps> {
    let frames: Vec<Frame> = imgs
        .iter()
        .map(|i| Frame::rgb(i.as_raw(), i.width(), i.height()))
        .collect();
    Student::new(gpu(), w)
        .unwrap()
        .run_frames(&frames, true)
        .unwrap()
}

#[test]
fn another_input_size_matches_pytorch_at_that_size() {
    let mut w = fixture_a();
    "48x80".parse::<InputSize>().unwrap().apply(&mut w).unwrap();
    let maps = run(&w, &images("input_size"));
    let e = read_tensors(&fixture("input_size").join("expected.safetensors"));
    for (i, m) in maps.iter().enumerate() {
        assert_eq!((m.grid_h, m.grid_w), (3, 4), "the grid stays");
        let errs = [
            rel_err(&m.nonground, item(&e["nonground"], i)),
            rel_err(&m.preference, item(&e["preference"], i)),
            rel_err(m.features.as_ref().unwrap(), item(&e["features"], i)),
        ];
        println!(
            "image {i} at 48x80: rel err π {:.2e}, d {:.2e}, φ {:.2e}",
            errs[0], errs[1], errs[2]
        );
        assert!(errs.iter().all(|&x| x <= 1e-4), "{errs:?}");
    }
}

#[test]
fn order_of_d_at_other_sizes_agrees_with_the_native_size_measured() {
    // random weights: the agreement is measured and printed, it means little (README says so)
    let native = fixture_a();
    let imgs = images("a_hd48_reg4");
    let base = run(&native, &imgs);
    for size in ["48x80", "32x48", "96x144"] {
        let mut w = native.clone();
        size.parse::<InputSize>().unwrap().apply(&mut w).unwrap();
        let got = run(&w, &imgs);
        let (mut agree, mut pairs) = (0, 0);
        for (a, b) in base.iter().zip(&got) {
            assert_eq!(b.preference.len(), a.preference.len());
            let (da, db) = (&a.preference, &b.preference);
            for i in 0..da.len() {
                for j in i + 1..da.len() {
                    pairs += 1;
                    agree += ((da[i] - da[j]).partial_cmp(&0.0)
                        == (db[i] - db[j]).partial_cmp(&0.0)) as usize;
                }
            }
        }
        println!("input {size} vs native 64x96: d's cell-pair order agrees on {agree}/{pairs} pairs (random weights)");
        assert!(pairs > 0);
    }
}

#[test]
fn bad_sizes_are_refused_and_the_engine_and_cli_take_it() {
    let mut w = fixture_a();
    for bad in ["50x80", "0x16", "16x16000", "abc", "48"] {
        let r = bad.parse::<InputSize>().and_then(|s| s.apply(&mut w));
        assert!(r.is_err(), "{bad}");
    }
    let e = "50x80"
        .parse::<InputSize>()
        .unwrap()
        .apply(&mut w)
        .unwrap_err()
        .to_string();
    assert!(e.contains("multiples of the patch size 16"), "{e}");
    let opts = EngineOptions {
        input_size: Some(InputSize { h: 48, w: 80 }),
        ..Default::default()
    };
    let engine = Engine::with_gpu(gpu(), &fixture_a(), opts).unwrap();
    assert_eq!(engine.input_size(), (80, 48));
    // the CLI: a packed model scored at 48x80 equals PyTorch at 48x80
    let tmp = tempfile::tempdir().unwrap();
    let (model, _) = packed_a(tmp.path());
    let out = tmp.path().join("out");
    let img = fixture("input_size").join("img0.png");
    let o = travpro(&[
        "score",
        "-q",
        "--model",
        model.to_str().unwrap(),
        "--input-size",
        "48x80",
        "-o",
        out.to_str().unwrap(),
        img.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let (shape, d) = npy(&out.join("img0.preference.npy"));
    assert_eq!(shape, [3, 4]);
    let exp = read_tensors(&fixture("input_size").join("expected.safetensors"));
    assert!(rel_err(&d, item(&exp["preference"], 0)) <= 1e-4);
    let o = travpro(&[
        "score",
        "-q",
        "--model",
        model.to_str().unwrap(),
        "--input-size",
        "50x80",
        "-o",
        out.to_str().unwrap(),
        img.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
}
