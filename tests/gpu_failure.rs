//! A GPU failure in the middle of a run, injected with the test-only hook
//! `TRAVPRO_TEST_FAIL_SUBMIT=N` (submit N fails as a validation error would): `score` reports the
//! batch's images failed by path, writes nothing for them, goes on with the next batches and
//! exits 1; the Engine returns the error and stays usable.

mod common;
use common::*;
use std::process::Command;

#[test]
fn score_reports_the_failed_batch_and_goes_on() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("in");
    std::fs::create_dir_all(&input).unwrap();
    let names = ["a", "b", "c", "d"];
    for n in names {
        std::fs::copy(
            fixture("a_hd48_reg4").join("img0.png"),
            input.join(format!("{n}.png")),
        )
        .unwrap();
    }
    let (model, _) = packed_a(tmp.path());
    let out = tmp.path().join("out");
    let o = Command::new(env!("CARGO_BIN_EXE_travpro"))
        .env("TRAVPRO_TEST_FAIL_SUBMIT", "3")
        .args(["score", "-q", "--batch", "1", "--model"])
        .arg(&model)
        .arg("-o")
        .arg(&out)
        .arg(&input)
        .output()
        .unwrap();
    let t = text(&o);
    assert!(!t.contains("panicked"), "{t}");
    assert_eq!(o.status.code(), Some(1), "{t}");
    // exactly one image (one batch of one) failed, named by its path, with nothing written
    let missing: Vec<_> = names
        .iter()
        .filter(|n| !out.join(format!("{n}.preference.npy")).exists())
        .collect();
    assert_eq!(missing.len(), 1, "{missing:?}: {t}");
    let m = missing[0];
    let failed = input.join(format!("{m}.png"));
    assert!(
        t.contains(&format!("skipped {}: GPU error", failed.display())) && t.contains("injected"),
        "{t}"
    );
    for kind in ["preference.npy", "nonground.npy", "png"] {
        assert!(
            !out.join(format!("{m}.{kind}")).exists(),
            "{m}.{kind} written"
        );
    }
    // the batches after the failure were scored completely
    for n in names.iter().filter(|n| *n != m) {
        let (shape, v) = npy(&out.join(format!("{n}.preference.npy")));
        assert_eq!(shape, vec![3, 4]);
        assert!(v.iter().all(|x| x.is_finite()));
    }
    assert!(
        t.contains("scored 3 images") && t.contains("; 1 failed"),
        "{t}"
    );
}

#[test]
fn the_engine_returns_the_error_and_stays_usable() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, w) = packed_a(tmp.path());
    let img =
        travpro::pipeline::preprocess::decode(&fixture("a_hd48_reg4").join("img0.png")).unwrap();
    let frame = travpro::Frame::rgb(img.as_raw(), img.width(), img.height());
    // read when the student is built; the only test in this binary that builds one in-process
    std::env::set_var("TRAVPRO_TEST_FAIL_SUBMIT", "2");
    let mut e = travpro::Engine::with_gpu(gpu(), &w, travpro::EngineOptions::default()).unwrap();
    std::env::remove_var("TRAVPRO_TEST_FAIL_SUBMIT");
    let first = e.infer(&frame).unwrap();
    let err = format!("{:#}", e.infer(&frame).expect_err("the injected failure"));
    assert!(err.contains("injected"), "{err}");
    // usable after the error: the same maps as before
    assert_eq!(e.infer(&frame).unwrap(), first);
    assert_eq!(e.infer(&frame).unwrap(), first);
}
