//! Sizes that lie: every size, count and shape a file states is checked (with checked
//! arithmetic) against README § Bounds before an allocation, a loop or a slice. Each class exits
//! with the documented code (2: the model or config, 1: a bad input among good ones), names the
//! file, the field and the bound, and never panics, aborts or hangs.

mod common;
use common::*;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::process::Output;
use std::time::{Duration, Instant};
use travpro::model::teacher::Bank;
use travpro::model::weights::Tensor;
use travpro::model::StudentWeights;
use travpro::model::{bounds, sizes};

fn no_panic(o: &Output) {
    let t = text(o);
    assert!(
        !t.contains("panicked") && !t.contains("RUST_BACKTRACE"),
        "a panic: {t}"
    );
    assert!(o.status.code().is_some(), "killed by a signal: {t}");
}

fn contains_all(t: &str, needles: &[&str]) {
    for n in needles {
        assert!(t.contains(n), "{n:?} not in: {t}");
    }
}

/// `travpro score` of one good image with `model`: exit 2, message holds `needles`, no output.
fn score_refuses(model: &Path, needles: &[&str]) {
    let tmp = tempfile::tempdir().unwrap();
    let img = tmp.path().join("x.png");
    std::fs::copy(fixture("a_hd48_reg4").join("img0.png"), &img).unwrap();
    let out = tmp.path().join("out");
    let t = Instant::now();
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
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    contains_all(&text(&o), needles);
    assert!(!out.exists(), "work was done before the model error");
    assert!(
        t.elapsed() < Duration::from_secs(20),
        "took {:?}",
        t.elapsed()
    );
}

/// Fixture A packed with `edit` applied to its weights (config included), unvalidated.
fn packed_edit(dir: &Path, name: &str, edit: impl Fn(&mut StudentWeights)) -> PathBuf {
    let (_, mut w) = packed_a(dir);
    edit(&mut w);
    let p = dir.join(format!("{name}.safetensors"));
    // write_packed does not validate: it writes what it is given
    w.write_packed(&p, safetensors::Dtype::F32).unwrap();
    p
}

#[test]
fn packed_model_metadata_beyond_the_bounds() {
    let tmp = tempfile::tempdir().unwrap();
    type Edit = Box<dyn Fn(&mut StudentWeights)>;
    let cases: Vec<(&str, Edit, Vec<&str>)> = vec![
        (
            "huge_image",
            Box::new(|w| w.config.heads.image_h = 1 << 40),
            vec!["image_h = 1099511627776", "1..=4096"],
        ),
        (
            "huge_grid",
            Box::new(|w| w.config.heads.grid_w = 1 << 30),
            // fixture A: 96 / 16 = 6 patches per row, so at most 24 cells
            vec!["grid_w = 1073741824", "1..=24"],
        ),
        (
            "huge_layers",
            Box::new(|w| w.config.backbone.num_hidden_layers = usize::MAX),
            vec!["num_hidden_layers", "1..=256"],
        ),
        (
            "huge_hidden",
            Box::new(|w| w.config.backbone.hidden_size = 1 << 50),
            vec!["hidden_size", "1..=8192"],
        ),
        (
            "huge_heads",
            Box::new(|w| w.config.backbone.num_attention_heads = 100_000),
            vec!["num_attention_heads = 100000", "1..=256"],
        ),
        (
            "huge_intermediate",
            Box::new(|w| w.config.backbone.intermediate_size = 1 << 33),
            vec!["intermediate_size", "1..=65536"],
        ),
        (
            "huge_registers",
            Box::new(|w| w.config.backbone.num_register_tokens = 1 << 20),
            vec!["num_register_tokens = 1048576", "0..=64"],
        ),
        (
            "huge_patch",
            Box::new(|w| w.config.backbone.patch_size = 1 << 20),
            vec!["patch_size = 1048576", "1..=64"],
        ),
    ];
    for (name, edit, needles) in cases {
        let p = packed_edit(tmp.path(), name, edit);
        let mut n = needles.clone();
        let file = format!("{name}.safetensors");
        n.push(&file);
        score_refuses(&p, &n);
    }
}

#[test]
fn absurd_layer_counts_in_convert_fail_in_well_under_a_second() {
    let tmp = tempfile::tempdir().unwrap();
    let f = fixture("a_hd48_reg4");
    let cfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(f.join("backbone/config.json")).unwrap()).unwrap();
    for (name, layers, needles) in [
        ("absurd", 1u64 << 40, vec!["num_hidden_layers", "1..=256"]),
        // within the bound, but more than the checkpoint's 2
        ("more", 40, vec!["num_hidden_layers = 40", "holds 2 layers"]),
    ] {
        let dir = tmp.path().join(name);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::copy(
            f.join("backbone/model.safetensors"),
            dir.join("model.safetensors"),
        )
        .unwrap();
        let mut c = cfg.clone();
        c["num_hidden_layers"] = serde_json::json!(layers);
        std::fs::write(dir.join("config.json"), serde_json::to_vec(&c).unwrap()).unwrap();
        let out = tmp.path().join(format!("{name}.safetensors"));
        let hh = f.join("heads.safetensors");
        let t = Instant::now();
        let o = travpro(&[
            "convert",
            "--backbone",
            dir.to_str().unwrap(),
            "--heads",
            hh.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ]);
        let took = t.elapsed();
        no_panic(&o);
        assert_eq!(o.status.code(), Some(2), "{name}: {}", text(&o));
        contains_all(&text(&o), &needles);
        assert!(text(&o).contains("config.json"), "{}", text(&o));
        assert!(!out.exists());
        // the process start included; the checkpoint's tensors are never converted
        assert!(took < Duration::from_millis(900), "{name}: took {took:?}");
    }
}

#[test]
fn heads_metadata_beyond_the_bounds_in_convert() {
    let tmp = tempfile::tempdir().unwrap();
    let f = fixture("a_hd48_reg4");
    let heads = read_tensors(&f.join("heads.safetensors"));
    for (key, value, needles) in [
        (
            "image_h",
            "99999999999",
            vec!["metadata image_h = 99999999999", "16..=4096"],
        ),
        ("image_w", "4", vec!["metadata image_w = 4", "16..=4096"]),
        ("grid_h", "17", vec!["metadata grid_h = 17", "1..=16"]),
        ("grid_w", "0", vec!["metadata grid_w = 0", "1..=24"]),
        (
            "grid_w",
            "184467440737095516150",
            vec!["metadata grid_w", "not a positive integer"],
        ),
    ] {
        let mut meta: HashMap<String, String> = [
            ("grid_h", "3"),
            ("grid_w", "4"),
            ("image_h", "64"),
            ("image_w", "96"),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
        meta.insert(key.into(), value.into());
        let hp = tmp.path().join(format!("heads_{key}_{value}.safetensors"));
        let list: Vec<(&str, Vec<usize>, &[f32])> = heads
            .iter()
            .map(|(k, t)| (k.as_str(), t.shape.clone(), &t.data[..]))
            .collect();
        travpro::model::weights::write_f32_tensors(&hp, &list, meta).unwrap();
        let out = tmp.path().join("m.safetensors");
        let bb = f.join("backbone");
        let o = travpro(&[
            "convert",
            "--backbone",
            bb.to_str().unwrap(),
            "--heads",
            hp.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ]);
        no_panic(&o);
        assert_eq!(o.status.code(), Some(2), "{}", text(&o));
        let mut n = needles.clone();
        let name = hp.file_name().unwrap().to_str().unwrap().to_string();
        n.push(&name);
        contains_all(&text(&o), &n);
        assert!(!out.exists());
    }
}

#[test]
fn lora_rank_beyond_the_bound() {
    let tmp = tempfile::tempdir().unwrap();
    let f = fixture("a_hd48_reg4");
    for (cfg, needles) in [
        (
            r#"{"peft_type": "LORA", "r": 18446744073709551615, "lora_alpha": 8}"#,
            vec!["adapter_config.json: r = ", "1..=4096"],
        ),
        (
            r#"{"peft_type": "LORA", "r": 4, "rank_pattern": {"q_proj": 1000000}}"#,
            vec!["rank_pattern[\"q_proj\"] = 1000000", "1..=4096"],
        ),
        (
            r#"{"peft_type": "LORA", "r": 0}"#,
            vec!["adapter_config.json: r = 0", "1..=4096"],
        ),
    ] {
        let lora = tmp.path().join("lora");
        let _ = std::fs::remove_dir_all(&lora);
        std::fs::create_dir_all(&lora).unwrap();
        std::fs::copy(
            f.join("lora/adapter_model.safetensors"),
            lora.join("adapter_model.safetensors"),
        )
        .unwrap();
        std::fs::write(lora.join("adapter_config.json"), cfg).unwrap();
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
        assert_eq!(o.status.code(), Some(2), "{}", text(&o));
        contains_all(&text(&o), &needles);
        assert!(!out.exists());
    }
}

/// A model within every bound whose buffers cannot be bound on any adapter: refused by the
/// CPU-side plan sizing, before any weight reaches the GPU.
#[test]
fn a_model_that_cannot_fit_is_refused_before_upload() {
    let tmp = tempfile::tempdir().unwrap();
    // patch 1 over 4096 × 4096: 16.8 M tokens, x alone is 16.8 M × 96 × 4 = 6.4 GB
    let edit = |w: &mut StudentWeights| {
        w.config.backbone.patch_size = 1;
        w.config.heads.image_h = 4096;
        w.config.heads.image_w = 4096;
        w.tensors.insert(
            "embeddings.patch_embeddings.weight".into(),
            Tensor::new(vec![96, 3, 1, 1], vec![0.01; 96 * 3]),
        );
    };
    let p = packed_edit(tmp.path(), "cannot_fit", edit);
    let w = StudentWeights::read_packed(&p).unwrap();
    let g = gpu();
    let sizes = sizes::plan_sizes(&w.config, 1, 4).unwrap();
    let x = sizes.activation("x");
    assert_eq!(x, 4096 * 4096 * 96 * 4 + 5 * 96 * 4);
    assert!(
        x > g.max_binding(),
        "the adapter binds {} bytes",
        g.max_binding()
    );
    let before = g.buffer_bytes();
    let e = match travpro::model::Student::new(g.clone(), &w) {
        Ok(_) => panic!("a model that cannot fit was built"),
        Err(e) => format!("{e:#}"),
    };
    contains_all(
        &e,
        &["cannot run on this adapter", "needs", "storage binding"],
    );
    assert_eq!(
        g.buffer_bytes(),
        before,
        "buffers were allocated before the refusal"
    );
    // the CLI's message names the model file and the step
    score_refuses(
        &p,
        &[
            &format!("{}: loading the model onto the GPU", p.display()),
            "cannot run on this adapter",
        ],
    );
}

#[test]
fn plan_sizes_match_the_buffers_the_student_allocates() {
    // the sizes by hand, from fixture A: 64 × 96 image, patch 16 → 4 × 6 = 24 patches,
    // 1 + 4 prefix tokens, D = 96, I = 200, 3 × 4 cells, C′ = 24, batch 3
    let tmp = tempfile::tempdir().unwrap();
    let (_, w) = packed_a(tmp.path());
    let s = sizes::plan_sizes(&w.config, 3, 4).unwrap();
    let n = 29u64;
    for (name, want) in [
        ("image", 3 * 3 * 64 * 96 * 4),
        ("patches", 3 * 24 * 768 * 4),
        ("x", 3 * n * 96 * 4),
        ("qkv", 3 * n * 288 * 4),
        ("mlp", 3 * n * 200 * 4),
        ("pooled", 3 * 12 * 96 * 4),
        ("phi", 3 * 12 * 24 * 4),
        ("readback", 3 * 12 * 26 * 4),
    ] {
        assert_eq!(s.activation(name), want, "{name}");
    }
    // the input image (3 × 64 × 96) is wider per image than qkv (29 × 288)
    assert_eq!(s.largest_activation(), 3 * 3 * 64 * 96 * 4);
    // overflow is an error, never a wrapped size
    assert!(sizes::plan_sizes(&w.config, usize::MAX, 4).is_err());
    // and the student built from it allocates a batch of 3 (its buffers are these sizes)
    let mut st = travpro::model::Student::new(gpu(), &w).unwrap();
    let before = st.gpu().buffer_bytes();
    let imgs = vec![0.0f32; 3 * st.input_len()];
    st.run(&imgs, false).unwrap();
    let grown = st.gpu().buffer_bytes() - before;
    let sum: u64 = s.activations.iter().map(|a| a.1).sum();
    assert!(grown >= sum, "allocated {grown} < planned {sum}");
}

fn raw_npy(descr: &str, shape: &str, data: &[u8]) -> Vec<u8> {
    let mut h = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
    while (10 + h.len() + 1) % 64 != 0 {
        h.push(' ');
    }
    h.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend((h.len() as u16).to_le_bytes());
    out.extend(h.as_bytes());
    out.extend_from_slice(data);
    out
}

#[test]
fn token_files_whose_shapes_lie_beside_good_ones() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("in");
    std::fs::create_dir_all(&input).unwrap();
    let k7 = fixture("teacher/k7_c5");
    std::fs::copy(
        k7.join("tokens.safetensors"),
        input.join("good.safetensors"),
    )
    .unwrap();
    let data = vec![0u8; 4 * 5 * 4];
    let cases: [(&str, String, Vec<&str>); 5] = [
        // 2⁶⁴ + 4 tokens × C = 5 wraps to 20 floats in unchecked arithmetic
        (
            "wraps",
            "(4294967296, 4294967296, 1, 5)".into(),
            vec!["wraps.npy", "overflows"],
        ),
        (
            "wide",
            "(1, 1, 1000000)".into(),
            vec!["wide.npy", "C (last dimension) = 1000000", "1..=65536"],
        ),
        (
            "short",
            "(4, 5, 5)".into(),
            vec!["short.npy", "needs 400 bytes", "holds 80"],
        ),
        (
            "dims",
            "(1, 1, 1, 1, 1, 1, 1, 1, 1, 5)".into(),
            vec!["dims.npy", "more than 8 dimensions"],
        ),
        (
            "hugedim",
            "(99999999999999999999999, 1, 5)".into(),
            vec!["hugedim.npy", "bad dimension"],
        ),
    ];
    for (name, shape, _) in &cases {
        std::fs::write(
            input.join(format!("{name}.npy")),
            raw_npy("<f4", shape, &data),
        )
        .unwrap();
    }
    // a ground mask whose shape wraps
    let bank = k7.join("bank.safetensors");
    let out = tmp.path().join("out");
    let o = travpro(&[
        "teacher",
        "--bank",
        bank.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        input.to_str().unwrap(),
    ]);
    no_panic(&o);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    for (_, _, needles) in &cases {
        contains_all(&text(&o), needles);
    }
    // the good file beside them is written whole
    let (shape, v) = npy(&out.join("good.teacher.npy"));
    assert_eq!(v.len() as u64, shape.iter().product::<u64>());
    assert!(!out.join("wraps.teacher.npy").exists());
}

#[test]
fn ground_masks_whose_shapes_wrap() {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("m.npy");
    std::fs::write(
        &p,
        raw_npy("|b1", "(4294967296, 4294967296, 1)", &[1, 0, 1]),
    )
    .unwrap();
    let e = format!(
        "{:#}",
        travpro::pipeline::tokens::read_mask(&p)
            .err()
            .expect("a wrapping mask was accepted")
    );
    contains_all(&e, &["m.npy", "overflows"]);
}

fn bank_err(t: &BTreeMap<String, Tensor>) -> String {
    match Bank::from_tensors(t, HashMap::new(), "b.safetensors", false) {
        Ok(_) => panic!("a bank beyond the bounds was accepted"),
        Err(e) => format!("{e:#}"),
    }
}

#[test]
fn bank_sizes_beyond_the_bounds() {
    let good = read_tensors(&fixture("teacher/k7_c5").join("bank.safetensors"));
    let k = bounds::MAX_BANK_K + 1;
    let mut t: BTreeMap<String, Tensor> = good.clone();
    t.insert("bank".into(), Tensor::new(vec![k, 1], vec![0.0; k]));
    contains_all(
        &bank_err(&t),
        &["b.safetensors", "tensor bank: K = 65537", "1..=65536"],
    );
    let c = bounds::MAX_TOKEN_C + 1;
    let mut t = good.clone();
    t.insert("bank".into(), Tensor::new(vec![1, c], vec![0.0; c]));
    contains_all(&bank_err(&t), &["tensor bank: C = 65537", "1..=65536"]);
}

#[test]
fn jsonl_numbers_beyond_the_bounds() {
    use travpro::pipeline::pairs::{parse_pairs, Resolver};
    let file = Path::new("/tmp/bounds/pairs.jsonl");
    let r = Resolver::new(file, None).unwrap();
    let text = concat!(
        r#"{"pos": {"image": "a.png", "point": [5e9, 2]}, "neg": {"image": "a.png"}}"#,
        "\n",
        r#"{"pos": {"image": "a.png", "mask": "m.png", "label": 70000}, "neg": {"image": "a.png"}}"#,
        "\n",
        r#"{"pos": {"image": "a.png", "point": [3, 4]}, "neg": {"image": "a.png"}}"#,
        "\n"
    );
    let (pairs, errors) = parse_pairs(text, file, &r);
    assert_eq!(pairs.len(), 1);
    assert_eq!(errors.len(), 2);
    let all: String = errors.iter().map(|e| format!("{e}\n")).collect();
    contains_all(
        &all,
        &[
            "x = 5000000000 is outside travpro's bound",
            "\"label\" = 70000 is outside the bound 0..=65535",
        ],
    );
}
