//! The bad-input corpus: every case exits with the documented code, names the culprit (file,
//! tensor, line or key) and what was expected, never panics, and the good inputs beside it are
//! written completely. Cases are generated here (plus `tests/bad-inputs/cmyk.jpg`, made by PIL).

mod common;
use common::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use travpro::model::weights::{Tensor, TensorFile};
use travpro::model::StudentWeights;

fn no_panic(o: &Output) {
    let t = text(o);
    assert!(
        !t.contains("panicked") && !t.contains("RUST_BACKTRACE"),
        "a panic: {t}"
    );
    assert!(o.status.code().is_some(), "killed by a signal: {t}");
}

/// Every output of `stem` is complete: the .npy files parse with the grid's shape, the PNG decodes.
fn complete(stem: &Path, grid: [u64; 2]) {
    let s = stem.to_str().unwrap();
    for kind in ["preference", "nonground"] {
        let bytes = std::fs::read(format!("{s}.{kind}.npy"))
            .unwrap_or_else(|e| panic!("{s}.{kind}.npy: {e}"));
        let f = npyz::NpyFile::new(&bytes[..]).unwrap();
        assert_eq!(f.shape(), &grid[..]);
        assert_eq!(f.into_vec::<f32>().unwrap().len() as u64, grid[0] * grid[1]);
    }
    image::open(format!("{s}.png")).unwrap_or_else(|e| panic!("{s}.png: {e}"));
}

fn good_image(dir: &Path, name: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::copy(fixture("a_hd48_reg4").join("img0.png"), &p).unwrap();
    p
}

/// Raw safetensors bytes from (name, dtype, shape, data) with a metadata map.
fn raw_st(
    tensors: &[(&str, &str, Vec<usize>, Vec<u8>)],
    meta: &BTreeMap<String, String>,
) -> Vec<u8> {
    let mut header = serde_json::Map::new();
    header.insert("__metadata__".into(), serde_json::to_value(meta).unwrap());
    let mut data = Vec::new();
    for (name, dtype, shape, bytes) in tensors {
        let start = data.len();
        data.extend_from_slice(bytes);
        header.insert(name.to_string(), serde_json::json!({"dtype": dtype, "shape": shape, "data_offsets": [start, data.len()]}));
    }
    let h = serde_json::to_vec(&serde_json::Value::Object(header)).unwrap();
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend(h);
    out.extend(data);
    out
}

fn packed_meta(w: &StudentWeights) -> BTreeMap<String, String> {
    BTreeMap::from([(
        "travpro".to_string(),
        serde_json::to_string(&w.config).unwrap(),
    )])
}

fn f32_bytes(t: &Tensor) -> Vec<u8> {
    t.data.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// The packed model's tensors as raw entries, after `edit`.
fn packed_with(
    w: &StudentWeights,
    edit: impl Fn(&mut Vec<(String, String, Vec<usize>, Vec<u8>)>),
) -> Vec<u8> {
    let mut t: Vec<(String, String, Vec<usize>, Vec<u8>)> = w
        .tensors
        .iter()
        .map(|(k, v)| (k.clone(), "F32".to_string(), v.shape.clone(), f32_bytes(v)))
        .collect();
    edit(&mut t);
    let refs: Vec<(&str, &str, Vec<usize>, Vec<u8>)> = t
        .iter()
        .map(|(a, b, c, d)| (a.as_str(), b.as_str(), c.clone(), d.clone()))
        .collect();
    raw_st(&refs, &packed_meta(w))
}

/// Scores one good image with a broken model: exit 2 before any work, message contains `needles`.
fn model_case(name: &str, bytes: &[u8], needles: &[&str]) {
    let tmp = tempfile::tempdir().unwrap();
    let model = tmp.path().join(format!("{name}.safetensors"));
    std::fs::write(&model, bytes).unwrap();
    let img = good_image(tmp.path(), "x.png");
    let out = tmp.path().join("out");
    let o = travpro(&[
        "score",
        "-q",
        "--model",
        model.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        img.to_str().unwrap(),
    ]);
    no_panic(&o);
    assert_eq!(o.status.code(), Some(2), "{name}: {}", text(&o));
    let t = text(&o);
    assert!(
        t.contains(&format!("{name}.safetensors")),
        "{name}: the file is not named: {t}"
    );
    for n in needles {
        assert!(t.contains(n), "{name}: {n:?} not in: {t}");
    }
    assert!(
        !out.exists(),
        "{name}: work was done before the model error"
    );
}

#[test]
fn broken_weight_files() {
    let tmp = tempfile::tempdir().unwrap();
    let (good, w) = packed_a(tmp.path());
    let bytes = std::fs::read(&good).unwrap();
    model_case("zero_byte", b"", &["not a valid safetensors file"]);
    model_case(
        "truncated",
        &bytes[..bytes.len() / 2],
        &["not a valid safetensors file"],
    );
    model_case(
        "garbage_header",
        b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all",
        &["not a valid safetensors file"],
    );
    let mut past = bytes.clone();
    past[..8].copy_from_slice(&(1u64 << 40).to_le_bytes());
    model_case("header_past_end", &past, &["not a valid safetensors file"]);
    // hand-made headers: offsets past the data, and two tensors over the same bytes
    let with_header = |header: serde_json::Value, data: &[u8]| {
        let h = serde_json::to_vec(&header).unwrap();
        let mut out = (h.len() as u64).to_le_bytes().to_vec();
        out.extend(h);
        out.extend_from_slice(data);
        out
    };
    let data = vec![0u8; 384];
    model_case(
        "offsets_out_of_range",
        &with_header(
            serde_json::json!({"norm.bias": {"dtype": "F32", "shape": [96], "data_offsets": [0, 99999]}}),
            &data,
        ),
        &["not a valid safetensors file"],
    );
    model_case(
        "overlapping_offsets",
        &with_header(
            serde_json::json!({
                "a": {"dtype": "F32", "shape": [96], "data_offsets": [0, 384]},
                "b": {"dtype": "F32", "shape": [96], "data_offsets": [0, 384]}
            }),
            &data,
        ),
        &["not a valid safetensors file"],
    );

    model_case(
        "missing_tensor",
        &packed_with(&w, |t| t.retain(|e| e.0 != "layer.1.norm2.weight")),
        &["tensor layer.1.norm2.weight (shape [96]) is missing"],
    );
    model_case(
        "extra_tensor",
        &packed_with(&w, |t| {
            t.push((
                "layer.0.attention.extra".into(),
                "F32".into(),
                vec![1],
                vec![0; 4],
            ))
        }),
        &["layer.0.attention.extra is not part of this configuration"],
    );
    model_case(
        "wrong_shape",
        &packed_with(&w, |t| {
            let e = t.iter_mut().find(|e| e.0 == "proj.weight").unwrap();
            e.2 = vec![12, 192];
        }),
        &["tensor proj.weight: shape [12, 192], expected [24, 96]"],
    );
    model_case(
        "dtype_i64",
        &packed_with(&w, |t| {
            let e = t.iter_mut().find(|e| e.0 == "norm.bias").unwrap();
            e.1 = "I64".into();
            e.2 = vec![48];
        }),
        &["tensor norm.bias: dtype I64 is not supported"],
    );
    model_case(
        "dtype_u8",
        &packed_with(&w, |t| {
            let e = t.iter_mut().find(|e| e.0 == "norm.bias").unwrap();
            e.1 = "U8".into();
            e.2 = vec![384];
        }),
        &["tensor norm.bias: dtype U8 is not supported"],
    );
    let poison = |v: f32| {
        packed_with(&w, move |t| {
            let e = t
                .iter_mut()
                .find(|e| e.0 == "layer.0.mlp.up_proj.weight")
                .unwrap();
            e.3[40..44].copy_from_slice(&v.to_le_bytes());
        })
    };
    model_case(
        "nan_value",
        &poison(f32::NAN),
        &["tensor layer.0.mlp.up_proj.weight: element 10 is NaN"],
    );
    model_case(
        "inf_value",
        &poison(f32::INFINITY),
        &["tensor layer.0.mlp.up_proj.weight: element 10 is inf"],
    );
    // config that disagrees with the tensors: one more layer than stored
    let mut cfg = w.config.clone();
    cfg.backbone.num_hidden_layers = 3;
    let mut wrong = w.clone();
    wrong.config = cfg;
    let p = tmp.path().join("x.safetensors");
    // write_packed does not validate: it writes what it is given
    wrong.write_packed(&p, safetensors::Dtype::F32).unwrap();
    model_case(
        "config_disagrees",
        &std::fs::read(&p).unwrap(),
        &["tensor layer.2.norm1.weight (shape [96]) is missing"],
    );
    let mut unsupported = w.clone();
    unsupported.config.backbone.hidden_act = "gelu_pytorch_tanh".into();
    unsupported
        .write_packed(&p, safetensors::Dtype::F32)
        .unwrap();
    model_case(
        "unsupported_config",
        &std::fs::read(&p).unwrap(),
        &["hidden_act \"gelu_pytorch_tanh\" is not supported"],
    );
    model_case(
        "not_a_model",
        &std::fs::read(fixture("a_hd48_reg4").join("heads.safetensors")).unwrap(),
        &["not a packed travpro model"],
    );
}

#[test]
fn nan_weights_load_with_no_check_finite() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, w) = packed_a(tmp.path());
    let mut bad = w.clone();
    bad.tensors.get_mut("preference.bias").unwrap().data[0] = f32::NAN;
    let p = tmp.path().join("nan.safetensors");
    bad.write_packed(&p, safetensors::Dtype::F32).unwrap();
    let img = good_image(tmp.path(), "x.png");
    let out = tmp.path().join("out");
    let o = travpro(&[
        "score",
        "-q",
        "--no-check-finite",
        "--model",
        p.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        img.to_str().unwrap(),
    ]);
    no_panic(&o);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    complete(&out.join("x"), [3, 4]);
}

#[test]
fn broken_checkpoint_parts_in_convert() {
    let tmp = tempfile::tempdir().unwrap();
    let f = fixture("a_hd48_reg4");
    // a PEFT adapter for a different hidden size
    let lora = tmp.path().join("lora128");
    std::fs::create_dir_all(&lora).unwrap();
    std::fs::copy(
        f.join("lora/adapter_config.json"),
        lora.join("adapter_config.json"),
    )
    .unwrap();
    let q = "base_model.model.model.layer.0.attention.q_proj";
    let a = vec![0u8; 4 * 128 * 4];
    let b = vec![0u8; 128 * 4 * 4];
    std::fs::write(
        lora.join("adapter_model.safetensors"),
        raw_st(
            &[
                (&format!("{q}.lora_A.weight"), "F32", vec![4, 128], a),
                (&format!("{q}.lora_B.weight"), "F32", vec![128, 4], b),
            ],
            &BTreeMap::new(),
        ),
    )
    .unwrap();
    let out = tmp.path().join("m.safetensors");
    let (bb, hh) = (f.join("backbone"), f.join("heads.safetensors"));
    let o = travpro(&[
        "convert",
        "--backbone",
        bb.to_str().unwrap(),
        "--lora",
        lora.to_str().unwrap(),
        "--heads",
        hh.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]);
    no_panic(&o);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        text(&o).contains("lora_A.weight: shape [4, 128], expected [4, 96]"),
        "{}",
        text(&o)
    );
    // a config.json that is not JSON
    let bad = tmp.path().join("badcfg");
    std::fs::create_dir_all(&bad).unwrap();
    std::fs::copy(bb.join("model.safetensors"), bad.join("model.safetensors")).unwrap();
    std::fs::write(bad.join("config.json"), "{ hidden_size: 96").unwrap();
    let o = travpro(&[
        "convert",
        "--backbone",
        bad.to_str().unwrap(),
        "--heads",
        hh.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]);
    no_panic(&o);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        text(&o).contains("config.json") && text(&o).contains("not valid JSON"),
        "{}",
        text(&o)
    );
    assert!(!out.exists());
}

#[test]
fn bad_images_beside_good_ones() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("in");
    std::fs::create_dir_all(&input).unwrap();
    good_image(&input, "good.png");
    let png = std::fs::read(fixture("a_hd48_reg4").join("img0.png")).unwrap();
    let mut jpeg = Vec::new();
    image::RgbImage::from_pixel(64, 48, image::Rgb([90, 120, 30]))
        .write_to(
            &mut std::io::Cursor::new(&mut jpeg),
            image::ImageFormat::Jpeg,
        )
        .unwrap();
    std::fs::write(input.join("zero.png"), b"").unwrap();
    std::fs::write(input.join("trunc.png"), &png[..png.len() / 3]).unwrap();
    std::fs::write(input.join("trunc_jpeg.jpg"), &jpeg[..jpeg.len() / 2]).unwrap();
    std::fs::write(input.join("text.png"), "this is not a picture\n").unwrap();
    // 20 000 × 20 000: refused by the decode limit, not decoded (1.2 GB of pixels)
    {
        let f = std::fs::File::create(input.join("huge.png")).unwrap();
        let mut enc = png::Encoder::new(std::io::BufWriter::new(f), 20000, 20000);
        enc.set_color(png::ColorType::Grayscale);
        let mut w = enc.write_header().unwrap().into_stream_writer().unwrap();
        let row = vec![0u8; 20000];
        for _ in 0..20000 {
            std::io::Write::write_all(&mut w, &row).unwrap();
        }
        w.finish().unwrap();
    }
    // odd but valid: all scored
    std::fs::copy(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/bad-inputs/cmyk.jpg"),
        input.join("cmyk.jpg"),
    )
    .unwrap();
    image::ImageBuffer::<image::Rgb<u16>, Vec<u16>>::from_pixel(
        30,
        20,
        image::Rgb([65535, 0, 30000]),
    )
    .save(input.join("deep16.png"))
    .unwrap();
    image::GrayAlphaImage::from_pixel(30, 20, image::LumaA([128, 10]))
        .save(input.join("gray_alpha.png"))
        .unwrap();
    image::RgbImage::from_pixel(1, 1, image::Rgb([1, 2, 3]))
        .save(input.join("one_pixel.png"))
        .unwrap();
    image::RgbImage::from_pixel(8, 8, image::Rgb([200, 2, 3]))
        .save(input.join("below_one_patch.png"))
        .unwrap();

    let out = tmp.path().join("out");
    let o = travpro(&[
        "score",
        "-q",
        "-o",
        out.to_str().unwrap(),
        input.to_str().unwrap(),
    ]);
    no_panic(&o);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(1), "{t}");
    for (name, why) in [
        ("zero.png", "empty file (0 bytes)"),
        ("trunc.png", "cannot decode"),
        ("trunc_jpeg.jpg", "cannot decode"),
        ("text.png", "not a PNG or JPEG"),
        ("huge.png", "too large to decode"),
    ] {
        let line = t
            .lines()
            .find(|l| l.contains("skipped") && l.contains(name))
            .unwrap_or_else(|| panic!("{name} not reported: {t}"));
        assert!(line.contains(why), "{name}: {line}");
        let stem = name.split('.').next().unwrap();
        assert!(!out.join(format!("{stem}.preference.npy")).exists());
    }
    assert!(
        t.contains("scored 6 images") && t.contains("5 failed"),
        "{t}"
    );
    assert!(
        t.contains("5 failed:"),
        "a closing summary lists the failures: {t}"
    );
    for stem in [
        "good",
        "cmyk",
        "deep16",
        "gray_alpha",
        "one_pixel",
        "below_one_patch",
    ] {
        complete(&out.join(stem), [8, 14]);
    }
    // CMYK is converted, not garbled: C=10 M=200 Y=30 K=5 is about RGB (240, 53, 220)
    let c = travpro::pipeline::preprocess::decode(&input.join("cmyk.jpg")).unwrap();
    let px = c.get_pixel(20, 15).0;
    for (got, want) in px.iter().zip([240u8, 53, 220]) {
        assert!((*got as i32 - want as i32).abs() <= 12, "CMYK pixel {px:?}");
    }
}

#[test]
fn fail_fast_stops_at_the_first_failure() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("in");
    std::fs::create_dir_all(&input).unwrap();
    std::fs::write(input.join("a_bad.png"), b"").unwrap();
    for i in 0..6 {
        good_image(&input, &format!("b{i}.png"));
    }
    let out = tmp.path().join("out");
    let o = travpro(&[
        "score",
        "-q",
        "--fail-fast",
        "--batch",
        "1",
        "-o",
        out.to_str().unwrap(),
        input.to_str().unwrap(),
    ]);
    no_panic(&o);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        text(&o).contains("a_bad.png") && text(&o).contains("--fail-fast"),
        "{}",
        text(&o)
    );
    assert!(
        !out.join("b5.preference.npy").exists(),
        "nothing after the failure is scored"
    );
}

#[test]
fn fail_fast_writes_nothing_after_a_failed_write() {
    // the failure is found when batch 0's outputs are written: batch 1 must not be written
    // (score would otherwise already have it on the GPU, one batch ahead)
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("in");
    std::fs::create_dir_all(&input).unwrap();
    for i in 0..4 {
        good_image(&input, &format!("b{i}.png"));
    }
    let out = tmp.path().join("out");
    std::fs::create_dir_all(out.join("b0.preference.npy")).unwrap();
    let o = travpro(&[
        "score",
        "-q",
        "--fail-fast",
        "--batch",
        "1",
        "-o",
        out.to_str().unwrap(),
        input.to_str().unwrap(),
    ]);
    no_panic(&o);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    for i in 1..4 {
        assert!(
            !out.join(format!("b{i}.preference.npy")).exists(),
            "b{i} was written after the failure: {}",
            text(&o)
        );
    }
}

#[test]
fn output_problems() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("in");
    std::fs::create_dir_all(input.join("sub")).unwrap();
    good_image(&input, "top.png");
    good_image(&input.join("sub"), "inner.png");

    // the output "directory" is a file: a usage error before any work
    let file_out = tmp.path().join("a_file");
    std::fs::write(&file_out, "x").unwrap();
    let o = travpro(&[
        "score",
        "-q",
        "-o",
        file_out.to_str().unwrap(),
        input.to_str().unwrap(),
    ]);
    no_panic(&o);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains("a_file") && text(&o).contains("cannot create the output directory"),
        "{}",
        text(&o)
    );

    // one output subdirectory cannot be created (a file is in its way): that image fails, the other is written
    let out = tmp.path().join("out");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("sub"), "in the way").unwrap();
    let o = travpro(&[
        "score",
        "-q",
        "-o",
        out.to_str().unwrap(),
        input.to_str().unwrap(),
    ]);
    no_panic(&o);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        text(&o).contains("inner.png") && text(&o).contains("cannot create directory"),
        "{}",
        text(&o)
    );
    complete(&out.join("top"), [8, 14]);

    // two inputs, one output name
    let (a, b) = (tmp.path().join("x1"), tmp.path().join("x2"));
    for d in [&a, &b] {
        std::fs::create_dir_all(d).unwrap();
        good_image(d, "same.png");
    }
    let o = travpro(&[
        "score",
        "-q",
        "-o",
        tmp.path().join("o2").to_str().unwrap(),
        a.join("same.png").to_str().unwrap(),
        b.join("same.png").to_str().unwrap(),
    ]);
    no_panic(&o);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).contains("would both write"));
}

#[test]
fn a_symlink_loop_is_reported_and_the_rest_scored() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("in");
    std::fs::create_dir_all(input.join("d")).unwrap();
    good_image(&input, "x.png");
    std::os::unix::fs::symlink(&input, input.join("d/loop")).unwrap();
    let out = tmp.path().join("out");
    let o = travpro(&[
        "score",
        "-q",
        "-o",
        out.to_str().unwrap(),
        input.to_str().unwrap(),
    ]);
    no_panic(&o);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(text(&o).contains("loop"), "{}", text(&o));
    complete(&out.join("x"), [8, 14]);
}

#[test]
fn a_full_disk_leaves_no_truncated_file() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("in");
    std::fs::create_dir_all(&input).unwrap();
    for i in 0..12 {
        good_image(&input, &format!("img{i:02}.png"));
    }
    let mnt = tmp.path().join("tiny");
    std::fs::create_dir_all(&mnt).unwrap();
    // a 48 KiB tmpfs holds a few images' outputs (each ~6 KiB of PNG + 2 npy), not all twelve
    let st = Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=48k", "tmpfs"])
        .arg(&mnt)
        .status()
        .expect("mount");
    assert!(
        st.success(),
        "this test needs to mount a tmpfs (run as root, as CI does)"
    );
    struct Unmount<'a>(&'a Path);
    impl Drop for Unmount<'_> {
        fn drop(&mut self) {
            let _ = Command::new("umount").arg(self.0).status();
        }
    }
    let _guard = Unmount(&mnt);
    let o = travpro(&[
        "score",
        "-q",
        "--batch",
        "2",
        "-o",
        mnt.to_str().unwrap(),
        input.to_str().unwrap(),
    ]);
    no_panic(&o);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(1), "{t}");
    assert!(t.contains("No space left on device"), "{t}");
    // whatever was written is whole
    let mut whole = 0;
    for e in std::fs::read_dir(&mnt).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        assert!(!name.contains(".tmp"), "a temporary file was left: {name}");
        if name.ends_with(".npy") {
            let bytes = std::fs::read(&p).unwrap();
            assert_eq!(
                npyz::NpyFile::new(&bytes[..])
                    .unwrap()
                    .into_vec::<f32>()
                    .unwrap()
                    .len(),
                8 * 14, // the demo model's grid: 128 × 224 pixels / 16
                "{name}"
            );
            whole += 1;
        } else if name.ends_with(".png") {
            image::open(&p).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
    }
    assert!(whole > 0, "some outputs fit");
}

#[test]
fn jsonl_paths_outside_the_root_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("data");
    std::fs::create_dir_all(&root).unwrap();
    good_image(&root, "in.png");
    let outside = good_image(tmp.path(), "out.png");
    let pairs = root.join("pairs.jsonl");
    std::fs::write(
        &pairs,
        [
            serde_json::json!({"pos": {"image": "in.png"}, "neg": {"image": "in.png", "point": [1, 1]}}).to_string(),
            serde_json::json!({"pos": {"image": "../out.png"}, "neg": {"image": "in.png"}}).to_string(),
            serde_json::json!({"pos": {"image": outside.to_str().unwrap()}, "neg": {"image": "in.png"}}).to_string(),
            serde_json::json!({"pos": {"image": "in.png", "mask": "../../etc/passwd"}, "neg": {"image": "in.png"}}).to_string(),
            serde_json::json!({"pos": {"image": 7}, "neg": {"image": "in.png"}}).to_string(),
            serde_json::json!({"pos": {"image": "in.png", "label": 3}, "neg": {"image": "in.png"}}).to_string(),
        ]
        .join("\n"),
    )
    .unwrap();
    let (model, _) = packed_a(tmp.path());
    let o = travpro(&[
        "eval",
        "--json",
        "--model",
        model.to_str().unwrap(),
        "--root",
        root.to_str().unwrap(),
        "--pairs",
        pairs.to_str().unwrap(),
    ]);
    no_panic(&o);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let t = text(&o);
    for line in [2, 3, 4] {
        let l = t
            .lines()
            .find(|l| l.contains(&format!("pairs.jsonl:{line}:")))
            .unwrap_or_else(|| panic!("line {line}: {t}"));
        assert!(l.contains("outside the allowed root"), "{l}");
    }
    assert!(
        t.contains("pairs.jsonl:5:") && t.contains("\"image\" must be a string"),
        "{t}"
    );
    assert!(
        t.contains("pairs.jsonl:6:") && t.contains("\"label\" needs a \"mask\""),
        "{t}"
    );
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["pairs"], 1);
    assert_eq!(v["skipped"], 5);
}

#[test]
fn site_and_model_mismatches() {
    let tmp = tempfile::tempdir().unwrap();
    let (model, _) = packed_a(tmp.path());
    let img = good_image(tmp.path(), "x.png");
    let out = tmp.path().join("out");
    let site = tmp.path().join("site.safetensors");
    std::fs::write(
        &site,
        raw_st(
            &[
                ("residual.weight", "F32", vec![1, 7], vec![0; 28]),
                ("residual.bias", "F32", vec![1], vec![0; 4]),
            ],
            &BTreeMap::new(),
        ),
    )
    .unwrap();
    let o = travpro(&[
        "score",
        "-q",
        "--model",
        model.to_str().unwrap(),
        "--adapter",
        site.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        img.to_str().unwrap(),
    ]);
    no_panic(&o);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        text(&o)
            .contains("site.safetensors: tensor residual.weight: shape [1, 7], expected [1, 24]"),
        "{}",
        text(&o)
    );
    let f = TensorFile::read(&fixture("a_hd48_reg4").join("site.safetensors")).unwrap();
    assert!(f.tensors.contains_key("residual.weight"));
}

#[test]
fn a_photo_larger_than_one_gpu_binding_is_scored_beside_small_ones() {
    // 7000 × 6500 RGB = 136 MB of pixels: more than lavapipe's (and many GPUs') 128 MiB storage
    // binding, so it is shrunk on the CPU to the model's input and the batch still runs
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("in");
    std::fs::create_dir_all(&input).unwrap();
    {
        let f = std::fs::File::create(input.join("big.png")).unwrap();
        let mut enc = png::Encoder::new(std::io::BufWriter::new(f), 7000, 6500);
        enc.set_color(png::ColorType::Rgb);
        let mut w = enc.write_header().unwrap().into_stream_writer().unwrap();
        let row: Vec<u8> = (0..7000 * 3).map(|i| (i % 251) as u8).collect();
        for _ in 0..6500 {
            std::io::Write::write_all(&mut w, &row).unwrap();
        }
        w.finish().unwrap();
    }
    good_image(&input, "small.png");
    let out = tmp.path().join("out");
    let o = travpro(&[
        "score",
        "-q",
        "--save",
        "preference,nonground",
        "--batch",
        "2",
        "-o",
        out.to_str().unwrap(),
        input.to_str().unwrap(),
    ]);
    no_panic(&o);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    for stem in ["big", "small"] {
        let (shape, d) = npy(&out.join(format!("{stem}.preference.npy")));
        assert_eq!(shape, vec![8, 14]);
        assert!(d.iter().all(|v| v.is_finite()));
    }
    let img = image::RgbImage::from_pixel(100, 80, image::Rgb([1, 2, 3]));
    assert_eq!(
        travpro::pipeline::preprocess::shrink_for_gpu(&img, 1 << 20, 10, 10),
        None
    );
    assert_eq!(
        travpro::pipeline::preprocess::shrink_for_gpu(&img, 1000, 10, 12)
            .unwrap()
            .dimensions(),
        (10, 12)
    );
}
