//! Preprocessing against PIL: the resize (bilinear + antialias, `Image.resize(…, BILINEAR)`)
//! within ±2 levels, ImageNet normalization, and decoding of gray / RGBA / 16-bit inputs.

mod common;
use common::*;
use travpro::pipeline::preprocess;

#[test]
fn resize_matches_pil_bilinear() {
    let dir = fixture("resize");
    let src = preprocess::decode(&dir.join("src.png")).unwrap();
    let expected = read_tensors(&dir.join("expected.safetensors"));
    for (key, t) in &expected {
        let (h, w) = (t.shape[0], t.shape[1]);
        let ours = preprocess::resize(&src, w as u32, h as u32);
        let diffs: Vec<f32> = ours
            .as_raw()
            .iter()
            .zip(&t.data)
            .map(|(&a, &b)| (a as f32 - b).abs())
            .collect();
        let max = diffs.iter().cloned().fold(0.0, f32::max);
        let mean = diffs.iter().sum::<f32>() / diffs.len() as f32;
        println!("{key}: max {max}, mean {mean:.3} levels");
        assert!(max <= 2.0 && mean < 0.5, "{key}: max {max} mean {mean}");
    }
}

#[test]
fn same_size_skips_resize_and_normalizes_like_the_processor() {
    let img = image::RgbImage::from_fn(5, 3, |x, y| {
        image::Rgb([(x * 50) as u8, (y * 100) as u8, 255])
    });
    assert_eq!(preprocess::resize(&img, 5, 3), img);
    let mut x = vec![0f32; 45];
    preprocess::normalize_into(&img, &mut x);
    // pixel (x=2, y=1): R = 100, G = 100, B = 255, CHW layout
    let i = 5 + 2;
    assert!((x[i] - (100.0 / 255.0 - 0.485) / 0.229).abs() < 1e-6);
    assert!((x[15 + i] - (100.0 / 255.0 - 0.456) / 0.224).abs() < 1e-6);
    assert!((x[30 + i] - (1.0 - 0.406) / 0.225).abs() < 1e-6);
}

#[test]
fn gray_rgba_and_16_bit_decode_to_rgb8() {
    let tmp = tempfile::tempdir().unwrap();
    let gray = image::GrayImage::from_fn(4, 2, |x, _| image::Luma([(x * 60) as u8]));
    gray.save(tmp.path().join("g.png")).unwrap();
    let rgba = image::RgbaImage::from_fn(4, 2, |x, _| image::Rgba([10, 20, (x * 60) as u8, 7]));
    rgba.save(tmp.path().join("a.png")).unwrap();
    let deep = image::ImageBuffer::<image::Rgb<u16>, Vec<u16>>::from_fn(4, 2, |x, _| {
        image::Rgb([x as u16 * 257 * 60, 0, 65535])
    });
    deep.save(tmp.path().join("d.png")).unwrap();
    let g = preprocess::decode(&tmp.path().join("g.png")).unwrap();
    assert_eq!(g.get_pixel(2, 1).0, [120, 120, 120]);
    let a = preprocess::decode(&tmp.path().join("a.png")).unwrap();
    assert_eq!(a.get_pixel(3, 0).0, [10, 20, 180]);
    let d = preprocess::decode(&tmp.path().join("d.png")).unwrap();
    assert_eq!(d.get_pixel(1, 0).0, [60, 0, 255]);
    // a JPEG named .png decodes by content
    image::RgbImage::from_pixel(8, 8, image::Rgb([200, 100, 50]))
        .save_with_format(tmp.path().join("j.png"), image::ImageFormat::Jpeg)
        .unwrap();
    assert_eq!(
        preprocess::decode(&tmp.path().join("j.png"))
            .unwrap()
            .dimensions(),
        (8, 8)
    );
    // text is not an image
    std::fs::write(tmp.path().join("t.png"), "hello").unwrap();
    assert!(preprocess::decode(&tmp.path().join("t.png")).is_err());
}
