//! The one full-size case: DINOv3 ViT-B/16 at 512×512 with LoRA r=8 on q,k,v,o, grid 15×28,
//! C′ = 64. Its 86 M weights are not stored: this test and tools/make_fixtures.py (`make_vitb`)
//! derive every one from the counter-based hash in src/seed.rs; only PyTorch's outputs are
//! committed. ~1 min on lavapipe.

mod common;
use common::*;
use travpro::model::synthetic;
use travpro::model::Student;
use travpro::pipeline::preprocess;

#[test]
fn vitb16_512_matches_pytorch() {
    let cfg = synthetic::vitb16_512_config(64);
    let w = synthetic::seeded_weights(&cfg, Some((8, 16.0))).unwrap();
    let pixels = synthetic::seeded_image(512, 512);
    let img = image::RgbImage::from_raw(512, 512, pixels).unwrap();
    let mut x = vec![0f32; 3 * 512 * 512];
    preprocess::normalize_into(&img, &mut x);

    let expected = read_tensors(&fixture("vitb16_512").join("expected.safetensors"));
    let mut s = Student::new(gpu(), &w).unwrap();
    let t = std::time::Instant::now();
    let maps = s.run(&x, true).unwrap();
    println!(
        "ViT-B/16 512² forward on {}: {:.1} s",
        gpu().describe(),
        t.elapsed().as_secs_f64()
    );
    let m = &maps[0];
    assert_eq!((m.grid_h, m.grid_w), (15, 28));
    let e_pi = rel_err(&m.nonground, item(&expected["nonground"], 0));
    let e_d = rel_err(&m.preference, item(&expected["preference"], 0));
    let e_f = rel_err(m.features.as_ref().unwrap(), item(&expected["features"], 0));
    println!("rel err π {e_pi:.2e}, d {e_d:.2e}, φ {e_f:.2e}");
    assert!(
        e_pi < 1e-4 && e_d < 1e-4 && e_f < 1e-4,
        "π {e_pi:e} d {e_d:e} φ {e_f:e}"
    );
}

/// The seed formula agrees with the generator's numpy twin (diagnoses the test above).
#[test]
fn seed_formula_matches_generator() {
    let t = read_tensors(&fixture("vitb16_512").join("seed_check.safetensors"));
    let unit: Vec<f32> = (0..97).map(|i| travpro::seed::unit("image", i)).collect();
    assert_eq!(t["image"].data, unit);
    let name = "layer.0.attention.q_proj.weight";
    assert_eq!(t[name].data, travpro::seed::tensor(name, 35, 0.5, 0.25));
}
