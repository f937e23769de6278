//! A GPU failure in the middle of a run, injected with the test-only hook
//! `TRAVPRO_TEST_FAIL_SUBMIT=N` (submit N fails as a validation error would): `score` reports the
//! batch's images failed by path, writes nothing for them, goes on with the next batches and
//! exits 1; the Engine returns the error and stays usable. `TRAVPRO_TEST_LOSE_DEVICE=N`
//! destroys the device before submit N (what a driver reset does): `score` stops with exit 1, a
//! summary and no partial outputs; the Engine reports the loss on every later call.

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

/// The hooks are read when a student is built: one in-process build at a time.
static HOOKS: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn engine_with_hook(
    w: &travpro::model::StudentWeights,
    hook: &str,
    gpu: std::sync::Arc<travpro::gpu::Gpu>,
) -> travpro::Engine {
    let _one = HOOKS.lock().unwrap_or_else(|p| p.into_inner());
    std::env::set_var(hook, "2");
    let e = travpro::Engine::with_gpu(gpu, w, travpro::EngineOptions::default());
    std::env::remove_var(hook);
    e.unwrap()
}

#[test]
fn the_engine_returns_the_error_and_stays_usable() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, w) = packed_a(tmp.path());
    let img =
        travpro::pipeline::preprocess::decode(&fixture("a_hd48_reg4").join("img0.png")).unwrap();
    let frame = travpro::Frame::rgb(img.as_raw(), img.width(), img.height());
    let mut e = engine_with_hook(
        &w,
        "TRAVPRO_TEST_FAIL_SUBMIT",
        travpro::gpu::Gpu::new().unwrap(),
    );
    let first = e.infer(&frame).unwrap();
    let err = format!("{:#}", e.infer(&frame).expect_err("the injected failure"));
    assert!(err.contains("injected"), "{err}");
    // usable after the error: the same maps as before
    assert_eq!(e.infer(&frame).unwrap(), first);
    assert_eq!(e.infer(&frame).unwrap(), first);
}

#[test]
fn the_engine_reports_a_lost_device_on_every_later_call() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, w) = packed_a(tmp.path());
    let img =
        travpro::pipeline::preprocess::decode(&fixture("a_hd48_reg4").join("img0.png")).unwrap();
    let frame = travpro::Frame::rgb(img.as_raw(), img.width(), img.height());
    // its own device: this one is destroyed
    let mut e = engine_with_hook(
        &w,
        "TRAVPRO_TEST_LOSE_DEVICE",
        travpro::gpu::Gpu::new().unwrap(),
    );
    e.infer(&frame).unwrap();
    assert!(e.device_lost().is_none());
    let err = e.infer(&frame).expect_err("the device was destroyed");
    assert!(travpro::gpu::is_device_lost(&err), "{err:#}");
    assert!(e.device_lost().is_some());
    for _ in 0..2 {
        let err = e.infer(&frame).expect_err("still lost");
        assert!(travpro::gpu::is_device_lost(&err), "{err:#}");
        let err = e.push(&frame).expect_err("still lost");
        assert!(travpro::gpu::is_device_lost(&err), "{err:#}");
    }
}

#[test]
fn score_stops_when_the_device_is_lost() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("in");
    std::fs::create_dir_all(&input).unwrap();
    let names = ["a", "b", "c", "d", "e"];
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
        .env("TRAVPRO_TEST_LOSE_DEVICE", "3")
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
    assert!(
        t.contains("stopped: ") && t.contains("GPU device lost"),
        "{t}"
    );
    // each image has all its outputs or none; the first two batches ran before the loss
    let done: Vec<_> = names
        .iter()
        .filter(|n| out.join(format!("{n}.preference.npy")).exists())
        .collect();
    for n in names {
        let all = ["preference.npy", "nonground.npy", "png"]
            .map(|k| out.join(format!("{n}.{k}")).exists());
        assert!(
            all.iter().all(|&x| x == all[0]),
            "{n}: partial outputs {all:?}"
        );
    }
    assert!((1..=2).contains(&done.len()), "{done:?}: {t}");
    // the batch submitted on the lost device is reported by path; the rest are counted
    let failed = names
        .iter()
        .filter(|n| {
            t.contains(&format!(
                "skipped {}",
                input.join(format!("{n}.png")).display()
            ))
        })
        .count();
    assert!(failed >= 1, "{t}");
    let not_scored = names.len() - done.len() - failed;
    assert!(
        t.contains(&format!("{} not scored", count(not_scored, "image"))),
        "{not_scored} not scored: {t}"
    );
}

fn count(n: usize, what: &str) -> String {
    format!("{n} {what}{}", if n == 1 { "" } else { "s" })
}

/// A device the application opened and shares (`Gpu::from_device`) keeps the application's
/// device-lost callback: travpro does not replace it, so the application hears of the loss; travpro
/// reports the loss as the errors it causes (its own cell stays empty).
#[test]
fn a_shared_device_keeps_the_applications_lost_callback() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, w) = packed_a(tmp.path());
    let img =
        travpro::pipeline::preprocess::decode(&fixture("a_hd48_reg4").join("img0.png")).unwrap();
    let frame = travpro::Frame::rgb(img.as_raw(), img.width(), img.height());
    // the application's own device (the features and limits travpro asks for), with its callback
    let mine = travpro::gpu::Gpu::new().unwrap();
    let (device, queue) =
        pollster::block_on(mine.adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("application"),
            required_features: mine.device.features(),
            required_limits: mine.limits.clone(),
            ..Default::default()
        }))
        .unwrap();
    let heard = std::sync::Arc::new(std::sync::Mutex::new(None));
    let cell = heard.clone();
    device.set_device_lost_callback(move |reason, _| *cell.lock().unwrap() = Some(reason));
    let shared = travpro::gpu::Gpu::from_device(mine.adapter.clone(), device.clone(), queue);
    let mut e = engine_with_hook(&w, "TRAVPRO_TEST_LOSE_DEVICE", shared.clone());
    e.infer(&frame).unwrap();
    assert!(heard.lock().unwrap().is_none());
    e.infer(&frame).expect_err("the device was destroyed");
    let _ = device.poll(wgpu::PollType::wait_indefinitely());
    assert_eq!(
        *heard.lock().unwrap(),
        Some(wgpu::DeviceLostReason::Destroyed),
        "the application's callback was not called"
    );
    assert!(shared.lost().is_none(), "travpro replaced the callback");
    assert!(e.device_lost().is_none());
}
