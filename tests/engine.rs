//! The Engine (library API for the robot) against `travpro score`: bit-identical maps at f32 on
//! the same images; BGR, RGBA and padded frames equal their RGB originals; sites switch like
//! `--adapter`; frames of another size are resized on the GPU close to the CPU (PIL) path;
//! the streaming API returns what the synchronous one does.

mod common;
use common::*;
use std::path::Path;
use travpro::model::{Student, StudentWeights};
use travpro::pipeline::preprocess;
use travpro::{Engine, EngineOptions, Frame, PixelFormat};

fn engine(w: &StudentWeights) -> Engine {
    Engine::with_gpu(gpu(), w, EngineOptions::default()).unwrap()
}

fn demo() -> StudentWeights {
    StudentWeights::parse_packed(travpro::DEMO_MODEL, "demo").unwrap()
}

fn examples() -> Vec<std::path::PathBuf> {
    ["grass.png", "gravel.png", "rocket.jpg"]
        .iter()
        .map(|n| {
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("examples/images")
                .join(n)
        })
        .collect()
}

/// `img` re-laid out as `format` with `pad` bytes after each row.
fn relayout(img: &image::RgbImage, format: PixelFormat, pad: usize) -> (Vec<u8>, u32) {
    let bpp = format.bytes_per_pixel();
    let stride = img.width() as usize * bpp + pad;
    let mut out = vec![0xAB; stride * img.height() as usize];
    for (x, y, p) in img.enumerate_pixels() {
        let o = y as usize * stride + x as usize * bpp;
        let [r, g, b] = p.0;
        match format {
            PixelFormat::Rgb8 => out[o..o + 3].copy_from_slice(&[r, g, b]),
            PixelFormat::Bgr8 => out[o..o + 3].copy_from_slice(&[b, g, r]),
            PixelFormat::Rgba8 => out[o..o + 4].copy_from_slice(&[r, g, b, 77]),
        }
    }
    (out, stride as u32)
}

fn score_cli(model: &Path, input: &Path, out: &Path, extra: &[&str]) {
    let mut args = vec![
        "score",
        "-q",
        "--model",
        model.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--save",
        "preference,nonground",
        "--batch",
        "1",
    ];
    args.extend_from_slice(extra);
    args.push(input.to_str().unwrap());
    let o = travpro(&args);
    assert!(o.status.success(), "{}", text(&o));
}

#[test]
fn engine_equals_travpro_score_bit_for_bit_with_and_without_a_site() {
    let tmp = tempfile::tempdir().unwrap();
    let (model, w) = packed_a(tmp.path());
    let f = fixture("a_hd48_reg4");
    let site_path = f.join("site.safetensors");
    let input = tmp.path().join("in");
    std::fs::create_dir_all(&input).unwrap();
    for n in ["img0.png", "img1.png"] {
        std::fs::copy(f.join(n), input.join(n)).unwrap();
    }
    // an image that is not at the model's size (64×96) goes through the GPU resize
    let big = image::imageops::resize(
        &preprocess::decode(&f.join("img0.png")).unwrap(),
        131,
        77,
        image::imageops::FilterType::Nearest,
    );
    big.save(input.join("img2.png")).unwrap();
    score_cli(&model, &input, &tmp.path().join("plain"), &[]);
    score_cli(
        &model,
        &input,
        &tmp.path().join("site"),
        &["--adapter", site_path.to_str().unwrap()],
    );
    let mut e = engine(&w);
    let site = e.load_site(&site_path).unwrap();
    for active in [None, Some(site), None] {
        e.set_site(active).unwrap();
        assert_eq!(e.site(), active);
        let dir = tmp
            .path()
            .join(if active.is_some() { "site" } else { "plain" });
        for n in ["img0", "img1", "img2"] {
            let img = preprocess::decode(&input.join(format!("{n}.png"))).unwrap();
            let m = e
                .infer(&Frame::rgb(img.as_raw(), img.width(), img.height()))
                .unwrap();
            let (shape, d) = npy(&dir.join(format!("{n}.preference.npy")));
            assert_eq!(shape, vec![3, 4]);
            assert_eq!(
                m.preference, d,
                "{n} site {active:?}: d differs from travpro score"
            );
            let (_, pi) = npy(&dir.join(format!("{n}.nonground.npy")));
            assert_eq!(m.nonground, pi, "{n} site {active:?}: π differs");
        }
    }
    assert!(e.set_site(Some(7)).is_err());
    let bad = tmp.path().join("nope.safetensors");
    assert!(e.load_site(&bad).is_err());
    // a site from its bytes (the browser's way in) is the file's site
    let bytes = std::fs::read(&site_path).unwrap();
    let from_bytes = e.load_site_bytes(&bytes, "site bytes").unwrap();
    assert_eq!(e.site_data(from_bytes), e.site_data(site));
    let err = e
        .load_site_bytes(&bytes[..bytes.len() / 2], "half a site")
        .unwrap_err();
    assert!(format!("{err:#}").contains("half a site"), "{err:#}");
}

#[test]
fn bgr_rgba_and_padded_frames_equal_rgb() {
    let w = demo();
    let mut e = engine(&w);
    let img = preprocess::decode(&examples()[2]).unwrap();
    let rgb = e
        .infer(&Frame::rgb(img.as_raw(), img.width(), img.height()))
        .unwrap();
    assert_eq!((rgb.grid_h, rgb.grid_w), e.grid());
    for (format, pad) in [
        (PixelFormat::Rgb8, 5),
        (PixelFormat::Bgr8, 0),
        (PixelFormat::Bgr8, 3),
        (PixelFormat::Rgba8, 0),
        (PixelFormat::Rgba8, 64),
    ] {
        let (px, stride) = relayout(&img, format, pad);
        let f = Frame {
            pixels: &px,
            width: img.width(),
            height: img.height(),
            stride,
            format,
        };
        let m = e.infer(&f).unwrap();
        assert_eq!(m, rgb, "{format:?} pad {pad}");
    }
    // a bad frame is an error, and the engine goes on
    let short = Frame::rgb(&img.as_raw()[..100], img.width(), img.height());
    assert!(e.infer(&short).is_err());
    let again = e
        .infer(&Frame::rgb(img.as_raw(), img.width(), img.height()))
        .unwrap();
    assert_eq!(again, rgb);
}

#[test]
fn other_sizes_are_resized_on_the_gpu_close_to_the_cpu_path() {
    let w = demo();
    let mut e = engine(&w);
    let mut s = Student::new(gpu(), &w).unwrap();
    let (iw, ih) = e.input_size();
    for p in examples() {
        let img = preprocess::decode(&p).unwrap();
        assert_ne!((img.width(), img.height()), (iw, ih));
        let got = e
            .infer(&Frame::rgb(img.as_raw(), img.width(), img.height()))
            .unwrap();
        let (_, x) = preprocess::load(&p, iw, ih).unwrap();
        // the inputs: GPU resize vs the CPU one (rounded to 8 bits) within 1.5 levels
        let gx = travpro::ops::frame::run_once(
            &gpu(),
            &Frame::rgb(img.as_raw(), img.width(), img.height()),
            iw,
            ih,
        )
        .unwrap();
        let dx = gx
            .iter()
            .zip(&x)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(
            dx <= 1.5 / 255.0 / 0.224,
            "{}: inputs differ by {dx}",
            p.display()
        );
        // the maps: the engine's equal the student's on the GPU-resized input (bit for bit, both at
        // batch 1); against the CPU path's (rounded to 8 bits, ±0.5 level) they differ by what the
        // model makes of that rounding, which for a trained model with π near 0 or 1 can exceed the
        // map's own small spread (printed only)
        let same_input = s.run(&gx, false).unwrap().remove(0);
        let ed = rel_err(&got.preference, &same_input.preference);
        let ep = rel_err(&got.nonground, &same_input.nonground);
        let cpu = s.run(&x, false).unwrap().remove(0);
        println!(
            "{}: vs the GPU-resized input d {ed:.2e}, π {ep:.2e}; vs the CPU path d {:.2e}, π {:.2e}",
            p.display(),
            rel_err(&got.preference, &cpu.preference),
            rel_err(&got.nonground, &cpu.nonground)
        );
        assert_eq!(got.preference, same_input.preference, "{}", p.display());
        assert_eq!(got.nonground, same_input.nonground, "{}", p.display());
    }
}

#[test]
fn streaming_returns_the_synchronous_maps_one_frame_later() {
    let w = demo();
    let mut e = Engine::with_gpu(
        gpu(),
        &w,
        EngineOptions {
            want_features: true,
            ..Default::default()
        },
    )
    .unwrap();
    let imgs: Vec<_> = examples()
        .iter()
        .map(|p| preprocess::decode(p).unwrap())
        .collect();
    let frames = preprocess::frames(&imgs);
    let want = e.infer_batch(&frames).unwrap();
    let want_one: Vec<_> = frames.iter().map(|f| e.infer(f).unwrap()).collect();
    for (a, b) in want.iter().zip(&want_one) {
        assert!(rel_err(&a.preference, &b.preference) < 1e-5);
        assert_eq!(
            a.features.as_ref().unwrap().len(),
            8 * 14 * w.config.heads.channels
        );
    }
    let mut got = Vec::new();
    for round in 0..2 {
        for f in &frames {
            if let Some(m) = e.push(f).unwrap() {
                got.push(m);
            }
            assert_eq!(e.in_flight(), 1, "round {round}");
        }
    }
    got.extend(e.flush().unwrap());
    assert_eq!(e.in_flight(), 0);
    assert!(e.flush().unwrap().is_none());
    assert_eq!(got.len(), 2 * frames.len());
    for (i, m) in got.iter().enumerate() {
        assert_eq!(m, &want_one[i % frames.len()], "stream frame {i}");
    }
}

#[test]
fn unified_memory_uploads_give_the_same_maps() {
    // frames written through mapped storage buffers (the integrated-GPU path), forced on here
    let g = travpro::gpu::Gpu::open(Some(true)).unwrap();
    println!("{}", g.describe());
    let w = demo();
    let mut uma = Engine::with_gpu(g, &w, EngineOptions::default()).unwrap();
    let mut e = engine(&w);
    let imgs: Vec<_> = examples()
        .iter()
        .map(|p| preprocess::decode(p).unwrap())
        .collect();
    let frames = preprocess::frames(&imgs);
    for round in 0..2 {
        for f in &frames {
            assert_eq!(uma.infer(f).unwrap(), e.infer(f).unwrap(), "round {round}");
        }
    }
    let mut streamed = Vec::new();
    for f in &frames {
        streamed.extend(uma.push(f).unwrap());
    }
    streamed.extend(uma.flush().unwrap());
    for (m, f) in streamed.iter().zip(&frames) {
        assert_eq!(m, &e.infer(f).unwrap());
    }
    assert_eq!(
        uma.infer_batch(&frames).unwrap(),
        e.infer_batch(&frames).unwrap()
    );
}

#[test]
fn the_stream_example_plays_a_folder() {
    // cargo test builds the examples next to the binary: target/<profile>/examples/
    let exe = Path::new(env!("CARGO_BIN_EXE_travpro"))
        .parent()
        .unwrap()
        .join("examples/stream");
    assert!(exe.exists(), "{}: not built", exe.display());
    let images = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/images");
    for extra in [&[][..], &["--drop-when-busy"][..]] {
        let o = std::process::Command::new(&exe)
            .arg(&images)
            .args(["--hz", "40", "--frames", "6"])
            .args(extra)
            .output()
            .unwrap();
        let t = text(&o);
        assert!(o.status.success(), "{t}");
        assert!(t.contains("p50") && t.contains("p99"), "{t}");
        if extra.is_empty() {
            assert!(t.contains("scored 6 frames, dropped 0"), "{t}");
        }
    }
    let o = std::process::Command::new(&exe)
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("src"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(text(&o).contains("no PNG or JPEG frames"), "{}", text(&o));
}
