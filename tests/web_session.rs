//! The web Engine's logic (`travpro-web`'s `Session`: what `engine.score`, `engine.overlay`,
//! `engine.setSite` run in a browser) natively, through the same async functions blocked on:
//! RGBA frames give `travpro score`'s maps and overlay (its .npy and .png, the native binary's
//! output), bad inputs give their messages. tests/web/test_web.py runs the browser itself.

mod common;
use common::*;
use travpro::gpu::wait;
use travpro_web::{check_rgba, Session};

fn rgba_of(path: &std::path::Path) -> image::RgbaImage {
    image::open(path).unwrap().to_rgba8()
}

#[test]
fn rgba_frames_give_score_maps_and_overlay() {
    let dir = tempfile::tempdir().unwrap();
    let png = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("examples/images/mini-heldout-0035.png");
    let out = dir.path().join("out");
    let o = travpro(&["score", png.to_str().unwrap(), "-o", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let mut s = Session::new(gpu(), None, "f32").unwrap();
    let img = rgba_of(&png);
    let (w, h) = img.dimensions();
    let maps = wait(s.score(img.as_raw(), w, h)).unwrap().unwrap();
    let (shape, d) = npy(&out.join("mini-heldout-0035.preference.npy"));
    assert_eq!(shape, vec![maps.grid_h as u64, maps.grid_w as u64]);
    // the same device and kernels as the binary: the same bits
    assert_eq!(maps.preference, d);
    assert_eq!(
        maps.nonground,
        npy(&out.join("mini-heldout-0035.nonground.npy")).1
    );
    let (px, ow, oh) = wait(s.overlay(img.as_raw(), w, h, true)).unwrap().unwrap();
    let want = image::open(out.join("mini-heldout-0035.png"))
        .unwrap()
        .to_rgba8();
    assert_eq!((ow, oh), want.dimensions());
    assert!(
        px == want.as_raw()[..],
        "the overlay differs from score --save png"
    );
    // without the legend: the photo's size
    let (_, bw, bh) = wait(s.overlay(img.as_raw(), w, h, false)).unwrap().unwrap();
    assert_eq!((bw, bh), (w, h));
}

#[test]
fn bad_frames_models_and_sites_say_what_is_wrong() {
    let e = check_rgba(256, 8, 9).unwrap_err().to_string();
    assert_eq!(
        e,
        "rgba has 256 bytes, but a 8×9 RGBA frame has 4·8·9 = 288"
    );
    assert!(check_rgba(288, 8, 9).is_ok());
    let mut s = Session::new(gpu(), None, "f32").unwrap();
    let e = wait(s.score(&[], 0, 8)).unwrap().unwrap_err();
    assert!(
        format!("{e:#}").contains("frame is 0×8: no pixels"),
        "{e:#}"
    );
    let e = Session::new(gpu(), Some(&[1, 2, 3, 4, 5, 6, 7, 8, 9]), "f32")
        .err()
        .unwrap();
    assert!(format!("{e:#}").starts_with("the model bytes: "), "{e:#}");
    let e = Session::new(gpu(), None, "f8").err().unwrap();
    assert!(
        format!("{e:#}").contains("expected f32, f16 or auto"),
        "{e:#}"
    );
    let e = s.set_site(&[0, 1, 2]).unwrap_err();
    assert!(format!("{e:#}").starts_with("the site bytes"), "{e:#}");
    let px = vec![100u8; 4 * 32 * 24];
    assert!(wait(s.score(&px, 32, 24)).unwrap().is_ok());
}

#[test]
fn a_site_from_bytes_gives_score_adapter_maps() {
    let dir = tempfile::tempdir().unwrap();
    let (model, _) = packed_a(dir.path());
    let f = fixture("a_hd48_reg4");
    let site = f.join("site.safetensors");
    let img = f.join("img0.png");
    let out = dir.path().join("out");
    let o = travpro(&[
        "score",
        img.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
        "--adapter",
        site.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--save",
        "preference",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let mut s = Session::new(gpu(), Some(&std::fs::read(&model).unwrap()), "f32").unwrap();
    let rgba = rgba_of(&img);
    let (w, h) = rgba.dimensions();
    let plain = wait(s.score(rgba.as_raw(), w, h)).unwrap().unwrap();
    s.set_site(&std::fs::read(&site).unwrap()).unwrap();
    let adapted = wait(s.score(rgba.as_raw(), w, h)).unwrap().unwrap();
    assert_eq!(adapted.preference, npy(&out.join("img0.preference.npy")).1);
    assert_ne!(adapted.preference, plain.preference);
    s.clear_site().unwrap();
    assert_eq!(
        wait(s.score(rgba.as_raw(), w, h))
            .unwrap()
            .unwrap()
            .preference,
        plain.preference
    );
}
