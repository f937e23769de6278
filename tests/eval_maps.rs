//! `travpro eval --maps`: precomputed maps scored with eval's region pooling, against numpy and
//! scikit-learn (tools/make_eval_maps_fixtures.py): two images of different sizes and grids in
//! nested folders, f32 [h, w] and f64 [1, h, w] maps, every region kind, a missing map and a path
//! outside the JSONL's folder.

mod common;
use common::*;
use std::path::Path;
use std::process::Command;

fn expected() -> serde_json::Value {
    serde_json::from_str(
        &std::fs::read_to_string(fixture("eval_maps").join("expected.json")).unwrap(),
    )
    .unwrap()
}

fn eval_maps(
    maps: &Path,
    extra: &[&str],
    nonground: bool,
) -> (Option<i32>, serde_json::Value, String) {
    let dir = fixture("eval_maps");
    let mut c = Command::new(env!("CARGO_BIN_EXE_travpro"));
    c.args(["eval", "--json", "--maps"])
        .arg(maps)
        .arg("--pairs")
        .arg(dir.join("pairs.jsonl"))
        .args(extra);
    if nonground {
        c.arg("--nonground").arg(dir.join("nonground.jsonl"));
    }
    let o = c.output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr).to_string();
    let got = serde_json::from_slice(&o.stdout)
        .unwrap_or_else(|e| panic!("{e}: {} / {stderr}", String::from_utf8_lossy(&o.stdout)));
    (o.status.code(), got, stderr)
}

fn check_pairs(got: &serde_json::Value) {
    let want = expected();
    assert_eq!(got["pairs"], want["pairs"]);
    assert_eq!(got["skipped"], want["skipped"]);
    assert!((got["accuracy"].as_f64().unwrap() - want["accuracy"].as_f64().unwrap()).abs() < 1e-12);
    assert_eq!(
        got["relations"].as_object().unwrap().len(),
        want["relations"].as_object().unwrap().len()
    );
    for (rel, v) in want["relations"].as_object().unwrap() {
        let g = &got["relations"][rel];
        assert_eq!(g["pairs"], v["pairs"], "{rel}");
        let acc = v["correct"].as_f64().unwrap() / v["pairs"].as_f64().unwrap();
        assert!(
            (g["accuracy"].as_f64().unwrap() - acc).abs() < 1e-12,
            "{rel}"
        );
    }
}

#[test]
fn maps_match_numpy_and_scikit_learn() {
    let dir = fixture("eval_maps");
    let (code, got, stderr) = eval_maps(&dir.join("maps"), &["--suffix", ".teacher.npy"], true);
    assert_eq!(code, Some(1), "bad lines make the exit code 1: {stderr}");
    check_pairs(&got);
    let (ga, wa) = (
        got["nonground_auroc"].as_f64().unwrap(),
        expected()["nonground_auroc"].as_f64().unwrap(),
    );
    assert!((ga - wa).abs() < 1e-3, "AUROC {ga} vs scikit-learn {wa}");
    for line in expected()["bad_lines"].as_array().unwrap() {
        assert!(
            stderr.contains(&format!("pairs.jsonl:{line}:")),
            "line {line}: {stderr}"
        );
    }
    assert!(
        stderr.contains("nomap.teacher.npy: cannot open"),
        "{stderr}"
    );
    assert!(
        stderr.contains("not a plain JSONL-relative path"),
        "{stderr}"
    );
}

#[test]
fn default_suffix_is_scores_and_no_pi_gives_null() {
    // the same d maps under score's name, no π files, no --nonground: nonground_auroc is null
    let tmp = tempfile::tempdir().unwrap();
    let src = fixture("eval_maps").join("maps");
    for rel in ["imgs/a", "sub/deep/b"] {
        let to = tmp.path().join(rel);
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        std::fs::copy(
            src.join(format!("{rel}.teacher.npy")),
            tmp.path().join(format!("{rel}.preference.npy")),
        )
        .unwrap();
    }
    let (code, got, stderr) = eval_maps(tmp.path(), &[], false);
    assert_eq!(code, Some(1), "{stderr}");
    check_pairs(&got);
    assert!(got["nonground_auroc"].is_null(), "{got}");
    // asked for π without π maps: each line is reported, no AUROC
    let (_, got, stderr) = eval_maps(tmp.path(), &[], true);
    assert!(got["nonground_auroc"].is_null(), "{got}");
    assert!(
        stderr.contains("nonground.jsonl:1:") && stderr.contains("a.nonground.npy"),
        "{stderr}"
    );
}

#[test]
fn maps_usage_errors() {
    let dir = fixture("eval_maps");
    // --maps excludes a model; --suffix needs --maps
    for args in [vec!["--model", "x.safetensors"], vec![]] {
        let mut c = Command::new(env!("CARGO_BIN_EXE_travpro"));
        c.arg("eval").arg("--pairs").arg(dir.join("pairs.jsonl"));
        if args.is_empty() {
            c.args(["--suffix", ".teacher.npy"]);
        } else {
            c.arg("--maps").arg(dir.join("maps")).args(&args);
        }
        let o = c.output().unwrap();
        assert_eq!(
            o.status.code(),
            Some(2),
            "{args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    // a map of the wrong shape or dtype is a line error naming it
    let tmp = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(tmp.path().join("imgs")).unwrap();
    std::fs::create_dir_all(tmp.path().join("sub/deep")).unwrap();
    std::fs::write(
        tmp.path().join("imgs/a.preference.npy"),
        travpro::pipeline::output::npy_bytes(&[2, 3, 4], &[0.0; 24]).unwrap(),
    )
    .unwrap();
    let (_, _, stderr) = eval_maps(tmp.path(), &[], false);
    assert!(stderr.contains("is not [h, w]"), "{stderr}");
}
