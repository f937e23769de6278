//! The `travpro` binary as a user runs it: convert, score, outputs, exit codes, messages.

mod common;
use common::*;
use std::path::{Path, PathBuf};
use std::process::Command;

fn convert(name: &str, lora: bool, out: &Path, dtype: &str) {
    let dir = fixture(name);
    let (b, h, l) = (
        dir.join("backbone"),
        dir.join("heads.safetensors"),
        dir.join("lora"),
    );
    let mut args = vec![
        "convert",
        "--backbone",
        b.to_str().unwrap(),
        "--heads",
        h.to_str().unwrap(),
        "--dtype",
        dtype,
        "-o",
        out.to_str().unwrap(),
    ];
    if lora {
        args.extend(["--lora", l.to_str().unwrap()]);
    }
    let o = travpro(&args);
    assert!(o.status.success(), "convert: {}", text(&o));
}

#[test]
fn convert_then_score_a_directory_matches_pytorch() {
    let tmp = tempfile::tempdir().unwrap();
    let model = tmp.path().join("a.safetensors");
    convert("a_hd48_reg4", true, &model, "f32");
    // inputs in nested folders: outputs mirror the relative paths
    let input = tmp.path().join("in");
    std::fs::create_dir_all(input.join("day1/cam0")).unwrap();
    std::fs::copy(
        fixture("a_hd48_reg4").join("img0.png"),
        input.join("img0.png"),
    )
    .unwrap();
    std::fs::copy(
        fixture("a_hd48_reg4").join("img1.png"),
        input.join("day1/cam0/img1.png"),
    )
    .unwrap();
    let out = tmp.path().join("out");
    let o = travpro(&[
        "score",
        "--model",
        model.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--save",
        "preference,nonground,features,png",
        "--batch",
        "2",
        input.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("scored 2 images in"), "{}", text(&o));
    let expected = read_tensors(&fixture("a_hd48_reg4").join("expected.safetensors"));
    for (i, stem) in [(0, out.join("img0")), (1, out.join("day1/cam0/img1"))] {
        let s = stem.to_str().unwrap();
        let (shape, d) = npy(Path::new(&format!("{s}.preference.npy")));
        assert_eq!(shape, vec![3, 4]);
        assert!(rel_err(&d, item(&expected["preference"], i)) < 1e-4);
        let (_, pi) = npy(Path::new(&format!("{s}.nonground.npy")));
        assert!(rel_err(&pi, item(&expected["nonground"], i)) < 1e-4);
        let (shape, f) = npy(Path::new(&format!("{s}.features.npy")));
        assert_eq!(shape, vec![3, 4, 24]);
        assert!(rel_err(&f, item(&expected["features"], i)) < 1e-4);
        let png = image::open(format!("{s}.png")).unwrap();
        assert_eq!(
            (png.width(), png.height()),
            (96, 64 + travpro::pipeline::output::legend_height(96)),
            "the overlay has the image's size, plus the legend band below"
        );
    }
}

#[test]
fn score_with_a_site_adapter_writes_d_prime() {
    let tmp = tempfile::tempdir().unwrap();
    let model = tmp.path().join("b.safetensors");
    convert("b_hd64_reg0", true, &model, "f32");
    let dir = fixture("b_hd64_reg0");
    let out = tmp.path().join("out");
    let site = dir.join("site.safetensors");
    let o = travpro(&[
        "score",
        "-q",
        "--model",
        model.to_str().unwrap(),
        "--adapter",
        site.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--save",
        "preference",
        dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let expected = read_tensors(&dir.join("expected.safetensors"));
    for i in 0..3 {
        let (_, d) = npy(&out.join(format!("img{i}.preference.npy")));
        assert!(rel_err(&d, item(&expected["preference_site"], i)) < 1e-4);
        assert!(
            !out.join(format!("img{i}.nonground.npy")).exists(),
            "only what --save names is written"
        );
    }
}

#[test]
fn a_bad_image_is_reported_and_the_rest_are_scored() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("in");
    std::fs::create_dir_all(&input).unwrap();
    std::fs::copy(
        fixture("a_hd48_reg4").join("img0.png"),
        input.join("good.png"),
    )
    .unwrap();
    std::fs::write(input.join("broken.png"), b"\x89PNG\r\n\x1a\n truncated").unwrap();
    std::fs::write(input.join("empty.jpg"), b"").unwrap();
    let out = tmp.path().join("out");
    let o = travpro(&[
        "score",
        "-o",
        out.to_str().unwrap(),
        input.to_str().unwrap(),
    ]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(1), "{t}");
    assert!(t.contains("broken.png") && t.contains("empty.jpg"), "{t}");
    assert!(
        t.contains("scored 1 image in") && t.contains("2 failed"),
        "{t}"
    );
    for kind in ["preference.npy", "nonground.npy", "png"] {
        assert!(out.join(format!("good.{kind}")).exists());
    }
    assert!(!out.join("broken.preference.npy").exists());
    assert!(!t.contains("panicked"), "{t}");
}

#[test]
fn two_inputs_with_one_output_name_fail_before_any_work() {
    let tmp = tempfile::tempdir().unwrap();
    for d in ["a", "b"] {
        std::fs::create_dir_all(tmp.path().join(d)).unwrap();
        std::fs::copy(
            fixture("a_hd48_reg4").join("img0.png"),
            tmp.path().join(d).join("x.png"),
        )
        .unwrap();
    }
    let out = tmp.path().join("out");
    let (a, b) = (tmp.path().join("a/x.png"), tmp.path().join("b/x.png"));
    let o = travpro(&[
        "score",
        "-o",
        out.to_str().unwrap(),
        a.to_str().unwrap(),
        b.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("would both write"), "{}", text(&o));
    assert!(!out.exists(), "no work before the check");
}

#[test]
fn usage_and_model_errors_exit_2() {
    let tmp = tempfile::tempdir().unwrap();
    let img = fixture("a_hd48_reg4").join("img0.png");
    let out = tmp.path().join("out");
    let (i, o_) = (img.to_str().unwrap(), out.to_str().unwrap());
    let missing = tmp.path().join("nope.safetensors");
    let garbage = tmp.path().join("garbage.safetensors");
    std::fs::write(&garbage, b"not a safetensors file at all").unwrap();
    let heads = fixture("a_hd48_reg4").join("heads.safetensors");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec!["score", "--model", missing.to_str().unwrap(), "-o", o_, i],
            "nope.safetensors",
        ),
        (
            vec!["score", "--model", garbage.to_str().unwrap(), "-o", o_, i],
            "garbage.safetensors",
        ),
        (
            vec!["score", "--model", heads.to_str().unwrap(), "-o", o_, i],
            "not a packed travpro model",
        ),
        (
            vec!["score", "--save", "preference,colour", "-o", o_, i],
            "colour",
        ),
        (vec!["score", "--batch", "0", "-o", o_, i], "--batch"),
        (
            vec!["score", "-o", o_, "/no/such/input.png"],
            "/no/such/input.png",
        ),
        (vec!["score", "-o", o_], "INPUTS"),
        (
            vec![
                "convert",
                "--backbone",
                "/no/dir",
                "--heads",
                heads.to_str().unwrap(),
                "-o",
                o_,
            ],
            "/no/dir",
        ),
    ];
    for (args, needle) in cases {
        let o = travpro(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", text(&o));
        assert!(text(&o).contains(needle), "{args:?}: {}", text(&o));
        assert!(!text(&o).contains("panicked"), "{args:?}: {}", text(&o));
    }
}

#[test]
fn site_for_another_model_width_exits_2() {
    let tmp = tempfile::tempdir().unwrap();
    let model = tmp.path().join("c.safetensors");
    convert("c_hd24_reg1_gated", false, &model, "f16");
    let site = fixture("a_hd48_reg4").join("site.safetensors"); // C′ = 24, the model has 20
    let img = fixture("c_hd24_reg1_gated").join("img0.png");
    let out = tmp.path().join("out");
    let o = travpro(&[
        "score",
        "--model",
        model.to_str().unwrap(),
        "--adapter",
        site.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        img.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains("residual.weight") && text(&o).contains("[1, 20]"),
        "{}",
        text(&o)
    );
}

#[test]
fn the_embedded_demo_model_scores_the_examples() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let examples = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("examples/images");
    let o = travpro(&[
        "score",
        "-o",
        out.to_str().unwrap(),
        examples.to_str().unwrap(),
    ]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(
        t.contains("the mini pipeline's student") && t.contains("scored 6 images"),
        "{t}"
    );
    // the three photos and the three procedural scenes; their label maps (labels/*.png, marked by
    // tools/make_scenes.py like travpro's own PNGs) are skipped
    assert!(!out.join("labels").exists(), "{t}");
    let scenes = [
        "mini-heldout-0004",
        "mini-heldout-0016",
        "mini-heldout-0035",
    ];
    for stem in ["grass", "gravel", "rocket"].into_iter().chain(scenes) {
        let (shape, d) = npy(&out.join(format!("{stem}.preference.npy")));
        assert_eq!(shape, vec![8, 14]); // the demo: 128 × 224 pixels, patch 16
        assert!(d.iter().all(|v| v.is_finite()));
        let (_, pi) = npy(&out.join(format!("{stem}.nonground.npy")));
        assert!(pi.iter().all(|&p| (0.0..=1.0).contains(&p)));
    }
    // rocket.jpg is 640×427: the overlay keeps the original size (plus the legend band: 32 rows
    // at 512 to 767 pixels wide)
    let png = image::open(out.join("rocket.png")).unwrap();
    assert_eq!((png.width(), png.height()), (640, 427 + 32));
    for stem in scenes {
        let png = image::open(out.join(format!("{stem}.png"))).unwrap();
        assert_eq!((png.width(), png.height()), (224, 128 + 16));
    }
}

#[test]
fn info_lists_the_adapter() {
    let o = travpro(&["info"]);
    assert!(o.status.success(), "{}", text(&o));
    let t = text(&o);
    assert!(
        t.contains("adapter 0:") && t.contains("max_storage_buffer_binding_size"),
        "{t}"
    );
}

#[test]
fn an_unmatched_adapter_name_is_an_error_not_a_panic() {
    let tmp = tempfile::tempdir().unwrap();
    let img = fixture("a_hd48_reg4").join("img0.png");
    let o = Command::new(env!("CARGO_BIN_EXE_travpro"))
        .env("WGPU_ADAPTER_NAME", "no-such-gpu-xyz")
        .args([
            "score",
            "-o",
            tmp.path().join("out").to_str().unwrap(),
            img.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains("no-such-gpu-xyz") && text(&o).contains("available:"),
        "{}",
        text(&o)
    );
}

#[test]
fn a_site_fit_on_another_model_warns() {
    let tmp = tempfile::tempdir().unwrap();
    let model = tmp.path().join("a.safetensors");
    convert("a_hd48_reg4", true, &model, "f32");
    let mut site =
        travpro::model::Site::read(&fixture("a_hd48_reg4").join("site.safetensors"), 24).unwrap();
    site.metadata
        .insert("model".into(), "0123456789abcdef".into());
    let path = tmp.path().join("other.safetensors");
    site.write(&path).unwrap();
    let img = fixture("a_hd48_reg4").join("img0.png");
    let out = tmp.path().join("out");
    let o = travpro(&[
        "score",
        "-q",
        "--model",
        model.to_str().unwrap(),
        "--adapter",
        path.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        img.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("was fit on another model (0123456789abcdef)"),
        "{}",
        text(&o)
    );
}
