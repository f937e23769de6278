//! The GPU frame op (unpack RGB8/BGR8/RGBA8 with a stride, PIL-style resize, normalise) against
//! its CPU reference on random frames, and the GPU resize against PIL's own output.

mod common;
use common::op::{case, out, run_cases, Case, Tol};
use common::*;
use travpro::gpu::Gpu;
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

/// One level is 1/255/0.225 ≈ 0.017 in normalised units: stay far below it.
const BELOW_A_LEVEL: Tol = Tol::abs(1e-4, "f32 resize weights: far below one level (≈ 0.017)");

/// A frame to convert: (source w, h), format, bytes of padding per row, (destination w, h).
#[derive(Clone, Copy, Debug)]
struct Convert {
    src: (u32, u32),
    format: PixelFormat,
    pad: u32,
    dst: (u32, u32),
}

/// The case table: same size, odd down- and up-scales, one axis each way; every pixel format,
/// rows padded by 0, 1 or 5 bytes.
fn cases() -> Vec<Case<Convert>> {
    let formats = [PixelFormat::Rgb8, PixelFormat::Bgr8, PixelFormat::Rgba8];
    let sizes = [
        ((13, 7), (13, 7)),
        ((37, 29), (16, 12)),
        ((9, 5), (23, 17)),
        ((101, 3), (10, 9)),
        ((1, 1), (5, 4)),
        ((64, 48), (64, 20)),
    ];
    let mut v = Vec::new();
    for (i, &(src, dst)) in sizes.iter().enumerate() {
        for (k, &format) in formats.iter().enumerate() {
            let pad = [0, 1, 5][(i + k) % 3];
            let c = Convert {
                src,
                format,
                pad,
                dst,
            };
            let name = format!(
                "{}×{} {format:?} pad {pad} → {}×{}",
                src.0, src.1, dst.0, dst.1
            );
            v.push(case(name, c, BELOW_A_LEVEL));
        }
    }
    v
}

/// The op under test, the one place that calls it: unpack, resize to `dw`×`dh`, normalise.
fn frame_op(g: &Gpu, f: &Frame, dw: u32, dh: u32) -> Vec<f32> {
    frame::run_once(g, f, dw, dh).unwrap()
}

#[test]
fn frames_match_the_cpu_reference() {
    let g = gpu();
    let mut rng = Rng::new(7);
    run_cases("frame", &cases(), |c| {
        let Convert {
            src: (sw, sh),
            format,
            pad,
            dst: (dw, dh),
        } = c.shape;
        let (px, stride) = random_frame(&mut rng, sw, sh, format, pad);
        let f = Frame {
            pixels: &px,
            width: sw,
            height: sh,
            stride,
            format,
        };
        vec![out(
            "y",
            frame_op(&g, &f, dw, dh),
            frame::cpu(&f, dw, dh),
            c.tol,
        )]
    });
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

/// PIL's bilinear resize (its fixed-point weights and u8 rounding) against the GPU's f32 one.
const PIL_LEVELS: Tol = Tol::abs(1.5, "PIL rounds its fixed-point result to u8: ≤ 1.5 levels");

#[test]
fn gpu_resize_matches_pil_bilinear() {
    let dir = fixture("resize");
    let src = travpro::pipeline::preprocess::decode(&dir.join("src.png")).unwrap();
    let f = Frame::rgb(src.as_raw(), src.width(), src.height());
    let expected = read_tensors(&dir.join("expected.safetensors"));
    let (mean, std) = (frame::IMAGENET_MEAN, frame::IMAGENET_STD);
    // the case table: the sizes tools/ resized to with PIL, in levels (0..255, HWC)
    let cases: Vec<Case<&travpro::model::weights::Tensor>> = expected
        .iter()
        .map(|(key, t)| case(key.clone(), t, PIL_LEVELS))
        .collect();
    run_cases("frame vs PIL", &cases, |c| {
        let t = c.shape;
        let (h, w) = (t.shape[0], t.shape[1]);
        let got = frame_op(&gpu(), &f, w as u32, h as u32);
        let plane = w * h;
        // back to levels, interleaved as PIL's
        let levels = (0..plane * 3)
            .map(|j| {
                let (i, ch) = (j / 3, j % 3);
                (got[ch * plane + i] * std[ch] + mean[ch]) * 255.0
            })
            .collect();
        vec![out("levels", levels, t.data.clone(), c.tol)]
    });
}
