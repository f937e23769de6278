//! Loading: PEFT key prefixes, scaling rules, refused adapter kinds, and error messages that
//! name the tensor, its shape and the expected one.

mod common;
use common::*;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use travpro::model::lora::{self, LoraConfig};
use travpro::model::weights::{Tensor, TensorFile};
use travpro::model::StudentWeights;

fn write_st(
    path: &Path,
    tensors: &BTreeMap<String, Tensor>,
    meta: Option<HashMap<String, String>>,
) {
    let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = tensors
        .iter()
        .map(|(k, t)| {
            (
                k.clone(),
                bytemuck::cast_slice(&t.data).to_vec(),
                t.shape.clone(),
            )
        })
        .collect();
    let views: Vec<_> = bytes
        .iter()
        .map(|(k, b, s)| {
            (
                k.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                    .unwrap(),
            )
        })
        .collect();
    std::fs::write(path, safetensors::serialize(views, meta).unwrap()).unwrap();
}

fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
    }
}

fn load(dir: &Path, lora: Option<&Path>) -> anyhow::Result<StudentWeights> {
    StudentWeights::from_parts(&dir.join("backbone"), lora, &dir.join("heads.safetensors"))
}

#[test]
fn lora_merge_changes_weights_and_prefixes_do_not_matter() {
    let dir = fixture("a_hd48_reg4");
    let plain = load(&dir, None).unwrap();
    let merged = load(&dir, Some(&dir.join("lora"))).unwrap();
    let q = "layer.1.attention.q_proj.weight";
    assert_ne!(
        plain.get(q).data,
        merged.get(q).data,
        "LoRA B is non-zero, so the merge must move W"
    );
    assert_eq!(merged.config.lora.as_ref().unwrap().modules, 8);

    // transformers 4 saved keys as base_model.model.layer.N…, wrappers add more: same result
    let tmp = tempfile::tempdir().unwrap();
    for (from, to) in [
        ("base_model.model.model.layer.", "base_model.model.layer."),
        (
            "base_model.model.model.layer.",
            "base_model.model.backbone.encoder.layer.",
        ),
    ] {
        let alt = tmp.path().join(to.replace('.', "_"));
        copy_dir(&dir.join("lora"), &alt);
        let t = read_tensors(&alt.join("adapter_model.safetensors"));
        let renamed: BTreeMap<String, Tensor> = t
            .into_iter()
            .map(|(k, v)| (k.replace(from, to), v))
            .collect();
        write_st(&alt.join("adapter_model.safetensors"), &renamed, None);
        let w = load(&dir, Some(&alt)).unwrap();
        assert_eq!(w.tensors, merged.tensors, "prefix {to}");
    }
}

#[test]
fn backbone_prefixes_do_not_matter() {
    let dir = fixture("c_hd24_reg1_gated");
    let want = load(&dir, None).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    copy_dir(&dir.join("backbone"), &tmp.path().join("backbone"));
    std::fs::copy(
        dir.join("heads.safetensors"),
        tmp.path().join("heads.safetensors"),
    )
    .unwrap();
    let t = read_tensors(&dir.join("backbone/model.safetensors"));
    // e.g. a DINOv3ViTModel saved inside a wrapper: backbone.embeddings…, backbone.model.layer…
    let renamed: BTreeMap<String, Tensor> = t
        .into_iter()
        .map(|(k, v)| (format!("backbone.{k}"), v))
        .collect();
    write_st(
        &tmp.path().join("backbone/model.safetensors"),
        &renamed,
        None,
    );
    assert_eq!(load(tmp.path(), None).unwrap().tensors, want.tensors);
}

#[test]
fn rslora_rank_and_alpha_patterns_follow_peft() {
    let text =
        std::fs::read_to_string(fixture("b_hd64_reg0").join("lora/adapter_config.json")).unwrap();
    let cfg = LoraConfig::from_json(&text).unwrap();
    assert!(cfg.use_rslora);
    // rank_pattern {"layer.1.attention.q_proj": 2}, alpha_pattern {"down_proj": 3}, r 6, alpha 12
    let (r, s) = cfg.scaling("model.layer.1.attention.q_proj").unwrap();
    assert_eq!(r, 2);
    assert!((s - 12.0 / 2f64.sqrt()).abs() < 1e-12);
    let (r, s) = cfg.scaling("model.layer.0.mlp.down_proj").unwrap();
    assert_eq!(r, 6);
    assert!((s - 3.0 / 6f64.sqrt()).abs() < 1e-12);
    let (r, _) = cfg.scaling("model.layer.11.attention.q_proj").unwrap();
    assert_eq!(r, 6, "layer.1 must not match layer.11");
    // and the rank from the pattern is what the file holds
    let t = read_tensors(&fixture("b_hd64_reg0").join("lora/adapter_model.safetensors"));
    assert_eq!(
        t["base_model.model.model.layer.1.attention.q_proj.lora_A.weight"].shape,
        vec![2, 128]
    );
}

#[test]
fn plain_scaling_is_alpha_over_r() {
    let cfg = LoraConfig::from_json(r#"{"peft_type": "LORA", "r": 4, "lora_alpha": 8}"#).unwrap();
    assert_eq!(cfg.scaling("x.q_proj").unwrap(), (4, 2.0));
}

type EditCfg = Box<dyn Fn(&mut serde_json::Value)>;
type EditTensors = Box<dyn Fn(&mut BTreeMap<String, Tensor>)>;

fn adapter_with(
    dir: &Path,
    edit_cfg: impl Fn(&mut serde_json::Value),
    edit_tensors: impl Fn(&mut BTreeMap<String, Tensor>),
) {
    let src = fixture("a_hd48_reg4").join("lora");
    copy_dir(&src, dir);
    let mut cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("adapter_config.json")).unwrap())
            .unwrap();
    edit_cfg(&mut cfg);
    std::fs::write(dir.join("adapter_config.json"), cfg.to_string()).unwrap();
    let mut t = read_tensors(&src.join("adapter_model.safetensors"));
    edit_tensors(&mut t);
    write_st(&dir.join("adapter_model.safetensors"), &t, None);
}

#[test]
fn dora_lora_bias_and_unknown_targets_are_refused() {
    let dir = fixture("a_hd48_reg4");
    let tmp = tempfile::tempdir().unwrap();
    let q = "base_model.model.model.layer.0.attention.q_proj";
    let cases: Vec<(&str, EditCfg, EditTensors, &str)> = vec![
        (
            "dora_cfg",
            Box::new(|c| c["use_dora"] = true.into()),
            Box::new(|_| {}),
            "DoRA",
        ),
        (
            "dora_tensor",
            Box::new(|_| {}),
            Box::new(move |t| {
                t.insert(
                    format!("{q}.lora_magnitude_vector"),
                    Tensor::new(vec![96], vec![1.0; 96]),
                );
            }),
            "DoRA",
        ),
        (
            "bias_cfg",
            Box::new(|c| c["lora_bias"] = true.into()),
            Box::new(|_| {}),
            "lora_bias",
        ),
        (
            "bias_tensor",
            Box::new(|_| {}),
            Box::new(move |t| {
                t.insert(
                    format!("{q}.lora_B.bias"),
                    Tensor::new(vec![96], vec![0.5; 96]),
                );
            }),
            "lora_bias",
        ),
        (
            "patch_target",
            Box::new(|_| {}),
            Box::new(|t| {
                t.insert(
                    "base_model.model.embeddings.patch_embeddings.lora_A.weight".into(),
                    Tensor::new(vec![4, 768], vec![0.0; 3072]),
                );
                t.insert(
                    "base_model.model.embeddings.patch_embeddings.lora_B.weight".into(),
                    Tensor::new(vec![96, 4], vec![0.0; 384]),
                );
            }),
            "unsupported",
        ),
        (
            "wrong_rank",
            Box::new(|c| c["r"] = 3.into()),
            Box::new(|_| {}),
            "expected [3, 96]",
        ),
        (
            "other_hidden",
            Box::new(|_| {}),
            Box::new(move |t| {
                t.insert(
                    format!("{q}.lora_A.weight"),
                    Tensor::new(vec![4, 128], vec![0.0; 512]),
                );
            }),
            "expected [4, 96]",
        ),
    ];
    for (name, c, t, needle) in cases {
        let d = tmp.path().join(name);
        adapter_with(&d, c, t);
        let err = format!("{:#}", load(&dir, Some(&d)).unwrap_err());
        assert!(err.contains(needle), "{name}: {err}");
    }
}

#[test]
fn wrong_shapes_missing_and_extra_tensors_are_named() {
    let dir = fixture("a_hd48_reg4");
    let tmp = tempfile::tempdir().unwrap();
    let base = read_tensors(&dir.join("backbone/model.safetensors"));
    let cases: Vec<(&str, EditTensors, &str)> = vec![
        (
            "shape",
            Box::new(|t| {
                t.insert(
                    "model.layer.1.mlp.up_proj.weight".into(),
                    Tensor::new(vec![199, 96], vec![0.0; 199 * 96]),
                );
            }),
            "tensor layer.1.mlp.up_proj.weight: shape [199, 96], expected [200, 96]",
        ),
        (
            "missing",
            Box::new(|t| {
                t.remove("model.layer.0.norm2.bias");
            }),
            "tensor layer.0.norm2.bias (shape [96]) is missing",
        ),
        (
            "extra",
            Box::new(|t| {
                t.insert(
                    "model.layer.0.attention.k_proj.bias".into(),
                    Tensor::new(vec![96], vec![0.0; 96]),
                );
            }),
            "layer.0.attention.k_proj.bias is not part of this configuration",
        ),
        (
            "nan",
            Box::new(|t| {
                t.get_mut("norm.weight").unwrap().data[3] = f32::NAN;
            }),
            "tensor norm.weight: element 3 is NaN",
        ),
    ];
    for (name, edit, needle) in cases {
        let d = tmp.path().join(name);
        copy_dir(&dir.join("backbone"), &d.join("backbone"));
        std::fs::copy(dir.join("heads.safetensors"), d.join("heads.safetensors")).unwrap();
        let mut t = base.clone();
        edit(&mut t);
        write_st(&d.join("backbone/model.safetensors"), &t, None);
        let err = format!("{:#}", load(&d, None).unwrap_err());
        assert!(err.contains(needle), "{name}: {err}");
    }
}

#[test]
fn heads_metadata_and_config_errors_are_clear() {
    let dir = fixture("a_hd48_reg4");
    let tmp = tempfile::tempdir().unwrap();
    let heads = TensorFile::read(&dir.join("heads.safetensors")).unwrap();
    let mut meta = heads.metadata.clone();
    meta.remove("grid_w");
    write_st(
        &tmp.path().join("heads.safetensors"),
        &heads.tensors,
        Some(meta),
    );
    let err = format!(
        "{:#}",
        StudentWeights::from_parts(
            &dir.join("backbone"),
            None,
            &tmp.path().join("heads.safetensors")
        )
        .unwrap_err()
    );
    assert!(err.contains("grid_w"), "{err}");

    let mut t = heads.tensors.clone();
    t.insert(
        "proj.weight".into(),
        Tensor::new(vec![24, 95], vec![0.0; 24 * 95]),
    );
    write_st(
        &tmp.path().join("heads2.safetensors"),
        &t,
        Some(heads.metadata.clone()),
    );
    let err = format!(
        "{:#}",
        StudentWeights::from_parts(
            &dir.join("backbone"),
            None,
            &tmp.path().join("heads2.safetensors")
        )
        .unwrap_err()
    );
    assert!(
        err.contains("proj.weight") && err.contains("[24, 95]") && err.contains("96"),
        "{err}"
    );

    for (edit, needle) in [
        (r#""hidden_act": "gelu_new""#, "hidden_act"),
        (r#""model_type": "dinov2""#, "model_type"),
        (r#""num_attention_heads": 5"#, "divisible"),
    ] {
        let d = tmp.path().join("cfg");
        copy_dir(&dir.join("backbone"), &d);
        let text = std::fs::read_to_string(d.join("config.json")).unwrap();
        let key = edit.split(':').next().unwrap();
        let line = text
            .lines()
            .find(|l| l.trim_start().starts_with(key))
            .unwrap()
            .to_string();
        let comma = if line.trim_end().ends_with(',') {
            ","
        } else {
            ""
        };
        std::fs::write(
            d.join("config.json"),
            text.replace(&line, &format!("  {edit}{comma}")),
        )
        .unwrap();
        let err = format!(
            "{:#}",
            StudentWeights::from_parts(&d, None, &dir.join("heads.safetensors")).unwrap_err()
        );
        assert!(err.contains(needle), "{edit}: {err}");
    }
}

#[test]
fn merge_math_is_w_plus_scaled_ba() {
    // a hand-sized check of W += s·B·A on a 2×3 weight with r = 1
    let dir = fixture("a_hd48_reg4");
    let mut w = load(&dir, None).unwrap();
    let name = "layer.0.attention.v_proj.weight";
    let before = w.get(name).data.clone();
    let mut ab = BTreeMap::new();
    let a: Vec<f32> = (0..96).map(|i| i as f32 * 0.01).collect();
    let b: Vec<f32> = (0..96).map(|o| if o == 5 { 2.0 } else { 0.0 }).collect();
    ab.insert(
        "m.layer.0.attention.v_proj.lora_A.weight".to_string(),
        Tensor::new(vec![1, 96], a.clone()),
    );
    ab.insert(
        "m.layer.0.attention.v_proj.lora_B.weight".to_string(),
        Tensor::new(vec![96, 1], b),
    );
    let cfg = LoraConfig::from_json(r#"{"r": 1, "lora_alpha": 3}"#).unwrap();
    lora::merge(&mut w.tensors, &cfg, &ab, "test").unwrap();
    let after = &w.get(name).data;
    for o in 0..96 {
        for i in 0..96 {
            let want = before[o * 96 + i] + if o == 5 { 3.0 * 2.0 * a[i] } else { 0.0 };
            assert!((after[o * 96 + i] - want).abs() < 1e-6);
        }
    }
}

/// `travpro convert` on the same parts writes the same bytes every time (each process hashes the
/// metadata map with its own random seed, so two keys came out in either order: 8 runs all alike
/// by chance 1 in 128; the header is now written with sorted keys), and the file reads back as the
/// weights it was made from.
#[test]
fn convert_is_reproducible() {
    let tmp = tempfile::tempdir().unwrap();
    let f = fixture("a_hd48_reg4");
    let mut files = Vec::new();
    for run in 0..8 {
        let out = tmp.path().join(format!("run{run}.safetensors"));
        let o = travpro(&[
            "convert",
            "--backbone",
            f.join("backbone").to_str().unwrap(),
            "--lora",
            f.join("lora").to_str().unwrap(),
            "--heads",
            f.join("heads.safetensors").to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        files.push(std::fs::read(&out).unwrap());
    }
    assert!(
        files.iter().all(|b| b == &files[0]),
        "convert wrote different bytes"
    );
    let parsed = TensorFile::parse(&files[0], "run0").unwrap();
    assert!(parsed.metadata.len() >= 2, "{:?}", parsed.metadata.keys());
    let (_, want) = packed_a(tmp.path());
    let got = StudentWeights::parse_packed(&files[0], "run0").unwrap();
    assert_eq!(got.fingerprint(), want.fingerprint());
}

/// The header of a written safetensors file lists its keys in order (the metadata's too).
#[test]
fn safetensors_headers_are_sorted() {
    let tmp = tempfile::tempdir().unwrap();
    let meta: HashMap<String, String> = (0..40)
        .map(|i| (format!("k{i:02}"), i.to_string()))
        .collect();
    let p = tmp.path().join("t.safetensors");
    travpro::model::weights::write_f32_tensors(
        &p,
        &[("b", vec![2], &[1.0, 2.0]), ("a", vec![1], &[3.0])],
        meta.clone(),
    )
    .unwrap();
    let bytes = std::fs::read(&p).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    assert_eq!(n % 8, 0);
    let header = std::str::from_utf8(&bytes[8..8 + n]).unwrap();
    let positions: Vec<usize> = (0..40)
        .map(|i| header.find(&format!("\"k{i:02}\"")).unwrap())
        .collect();
    assert!(
        positions.windows(2).all(|w| w[0] < w[1]),
        "metadata keys out of order: {header}"
    );
    assert!(header.find("\"a\"").unwrap() < header.find("\"b\"").unwrap());
    let back = TensorFile::parse(&bytes, "t").unwrap();
    assert_eq!(back.metadata, meta);
    assert_eq!(back.tensors["b"].data, vec![1.0, 2.0]);
    assert_eq!(back.tensors["a"].data, vec![3.0]);
}
