//! The GPU frame op (unpack RGB8/BGR8/RGBA8 with a stride, PIL-style resize, normalise) against
//! its CPU reference on random frames, and the GPU resize against PIL's own output.

mod common;
use common::*;
use travpro::ops::frame::{self, Frame, PixelFormat};
use travpro::seed::Rng;

/// Random pixels for a `w`×`h` frame in `format` with `pad` bytes after each row.
fn random_frame(rng: &mut Rng, w: u32, h: u32, format: PixelFormat, pad: u32) -> (Vec<u8>, u32) {
    let stride = w * format.bytes_per_pixel() as u32 + pad;
    let bytes = (0..stride * h)
        .map(|_| (rng.next_u64() >> 56) as u8)
        .collect();
    (bytes, stride)
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    assert!(a.iter().all(|v| v.is_finite()));
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn frames_match_the_cpu_reference() {
    let g = gpu();
    let mut rng = Rng::new(7);
    let formats = [PixelFormat::Rgb8, PixelFormat::Bgr8, PixelFormat::Rgba8];
    // (src w, h) → (dst w, h): same size, odd down- and up-scales, one axis each way
    let cases = [
        ((13, 7), (13, 7)),
        ((37, 29), (16, 12)),
        ((9, 5), (23, 17)),
        ((101, 3), (10, 9)),
        ((1, 1), (5, 4)),
        ((64, 48), (64, 20)),
    ];
    for (i, &((sw, sh), (dw, dh))) in cases.iter().enumerate() {
        for (k, &format) in formats.iter().enumerate() {
            let pad = [0, 1, 5][(i + k) % 3];
            let (px, stride) = random_frame(&mut rng, sw, sh, format, pad);
            let f = Frame {
                pixels: &px,
                width: sw,
                height: sh,
                stride,
                format,
            };
            let got = frame::run_once(&g, &f, dw, dh).unwrap();
            let want = frame::cpu(&f, dw, dh);
            // one level is 1/255/0.225 ≈ 0.017 in normalised units: stay far below it
            let err = max_abs(&got, &want);
            assert!(
                err < 1e-4,
                "{sw}×{sh} {format:?} pad {pad} → {dw}×{dh}: {err}"
            );
        }
    }
}

#[test]
fn bad_frames_are_refused() {
    let px = vec![0u8; 30];
    let ok = Frame::rgb(&px, 5, 2);
    assert!(ok.validate().is_ok());
    for f in [
        Frame { width: 0, ..ok },
        Frame { stride: 14, ..ok },
        Frame { height: 3, ..ok },
        Frame {
            format: PixelFormat::Rgba8,
            ..ok
        },
        Frame {
            width: 20000,
            stride: 60000,
            ..ok
        },
    ] {
        assert!(f.validate().is_err(), "{f:?}");
        assert!(frame::run_once(&gpu(), &f, 4, 4).is_err());
    }
    assert_eq!(PixelFormat::from_code(3), None);
    for c in 0..3 {
        assert_eq!(PixelFormat::from_code(c).unwrap().code(), c);
    }
}

#[test]
fn gpu_resize_matches_pil_bilinear() {
    let dir = fixture("resize");
    let src = travpro::pipeline::preprocess::decode(&dir.join("src.png")).unwrap();
    let f = Frame::rgb(src.as_raw(), src.width(), src.height());
    let expected = read_tensors(&dir.join("expected.safetensors"));
    let (mean, std) = (frame::IMAGENET_MEAN, frame::IMAGENET_STD);
    for (key, t) in &expected {
        let (h, w) = (t.shape[0], t.shape[1]);
        let got = frame::run_once(&gpu(), &f, w as u32, h as u32).unwrap();
        let plane = w * h;
        let mut max = 0f32;
        for i in 0..plane {
            for c in 0..3 {
                let level = (got[c * plane + i] * std[c] + mean[c]) * 255.0;
                max = max.max((level - t.data[i * 3 + c]).abs());
            }
        }
        println!("{key}: max {max} levels");
        assert!(max <= 1.5, "{key}: GPU resize is {max} levels from PIL");
    }
}
