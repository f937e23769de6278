//! `travpro adapt`: pairs drawn from a hidden target d* = d + w*ᵀφ are learnt (VAL accuracy rises
//! well above step 0); the best VAL step is kept, and reversed TRAIN pairs against a VAL that step 0
//! orders perfectly fall back to w = 0 (asserted, not implied); the site file scores as d′ says.

mod common;
use common::*;
use std::path::PathBuf;
use std::process::Command;
use travpro::metrics;
use travpro::model::{Student, StudentWeights};
use travpro::pipeline::preprocess;
use travpro::seed::Rng;

struct Scene {
    _tmp: tempfile::TempDir,
    dir: PathBuf,
    model: PathBuf,
}

/// 16 random frames; TRAIN and VAL point pairs ordered by d* = d + w*ᵀφ.
fn scene(reverse_train: bool) -> Scene {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().to_path_buf();
    let f = fixture("a_hd48_reg4");
    let w = StudentWeights::from_parts(
        &f.join("backbone"),
        Some(&f.join("lora")),
        &f.join("heads.safetensors"),
    )
    .unwrap();
    let model = dir.join("model.safetensors");
    w.write_packed(&model, safetensors::Dtype::F32).unwrap();
    let mut student = Student::new(gpu(), &w).unwrap();
    let (h, wd, cp) = (64usize, 96usize, w.config.heads.channels);
    let mut rng = Rng::new(42);
    let mut frames = Vec::new();
    for i in 0..16 {
        // smooth random pictures: a few colour blobs
        let c: Vec<f32> = rng.vec(12, 1.0);
        let img = image::RgbImage::from_fn(wd as u32, h as u32, |x, y| {
            let (fx, fy) = (x as f32 / wd as f32, y as f32 / h as f32);
            image::Rgb([0, 1, 2].map(|k| {
                (127.0
                    + 120.0
                        * (c[k] * 6.0 * fx + c[k + 3] * 5.0 * fy + c[k + 6] * 3.0).sin()
                        * c[k + 9].abs().max(0.3)) as u8
            }))
        });
        let p = dir.join(format!("frame{i}.png"));
        img.save(&p).unwrap();
        let (_, x) = preprocess::load(&p, wd as u32, h as u32).unwrap();
        frames.push((p, student.run(&x, true).unwrap().remove(0)));
    }
    // the hidden site: d* = d + w*ᵀφ, with w* large enough to reorder d
    let w_star = rng.vec(cp, 8.0);
    let target: Vec<Vec<f32>> = frames
        .iter()
        .map(|(_, m)| {
            let phi = m.features.as_ref().unwrap();
            (0..m.preference.len())
                .map(|c| {
                    m.preference[c] + (0..cp).map(|k| w_star[k] * phi[c * cp + k]).sum::<f32>()
                })
                .collect()
        })
        .collect();
    let point_score = |x: usize, y: usize, d: &[f32]| {
        let mut mask = vec![false; h * wd];
        mask[y * wd + x] = true;
        metrics::region_score(&metrics::coverage(&mask, h, wd, 3, 4), d).unwrap()
    };
    let mut write = |name: &str, n: usize, reverse: bool, by_d: bool| {
        let target = if by_d {
            frames.iter().map(|(_, m)| m.preference.clone()).collect()
        } else {
            target.clone()
        };
        let mut lines = Vec::new();
        let (mut agree, mut total) = (0, 0);
        while lines.len() < n {
            let (fa, fb) = (
                (rng.next_u64() % 16) as usize,
                (rng.next_u64() % 16) as usize,
            );
            let (xa, ya, xb, yb) = (
                (rng.next_u64() % wd as u64) as usize,
                (rng.next_u64() % h as u64) as usize,
                (rng.next_u64() % wd as u64) as usize,
                (rng.next_u64() % h as u64) as usize,
            );
            let (sa, sb) = (
                point_score(xa, ya, &target[fa]),
                point_score(xb, yb, &target[fb]),
            );
            if (sa - sb).abs() < 1e-2 {
                continue;
            }
            let ((pa, pxa, pya), (pb, pxb, pyb)) = if (sa > sb) != reverse {
                ((fa, xa, ya), (fb, xb, yb))
            } else {
                ((fb, xb, yb), (fa, xa, ya))
            };
            let region = |f: usize, x: usize, y: usize| serde_json::json!({"image": format!("frame{f}.png"), "point": [x, y]});
            lines.push(
                serde_json::json!({"pos": region(pa, pxa, pya), "neg": region(pb, pxb, pyb)})
                    .to_string(),
            );
            // how often the unadapted d already agrees
            let d_says = point_score(pxa, pya, &frames[pa].1.preference)
                > point_score(pxb, pyb, &frames[pb].1.preference);
            agree += d_says as usize;
            total += 1;
        }
        std::fs::write(dir.join(name), lines.join("\n")).unwrap();
        agree as f64 / total as f64
    };
    let train_agree = write("train.jsonl", 200, reverse_train, false);
    let val_agree = write("val.jsonl", 100, false, false);
    // VAL pairs that the unadapted d already orders perfectly: no step can beat step 0
    write("val_by_d.jsonl", 40, false, true);
    println!("d agrees with d* on {train_agree:.2} of TRAIN, {val_agree:.2} of VAL");
    if std::env::var("KEEP_SCENE").is_ok() {
        let kept = tmp.keep();
        println!("scene kept in {}", kept.display());
        let dir = kept.clone();
        return Scene {
            _tmp: tempfile::tempdir().unwrap(),
            dir,
            model,
        };
    }
    Scene {
        _tmp: tmp,
        dir,
        model,
    }
}

fn adapt(s: &Scene, out: &str) -> serde_json::Value {
    adapt_with(s, out, "val.jsonl", true)
}

fn adapt_with(s: &Scene, out: &str, val: &str, json: bool) -> serde_json::Value {
    let o = Command::new(env!("CARGO_BIN_EXE_travpro"))
        .args(["adapt", "--model", s.model.to_str().unwrap()])
        .args(json.then_some("--json"))
        .arg("--pairs")
        .arg(s.dir.join("train.jsonl"))
        .arg("--val")
        .arg(s.dir.join(val))
        .arg("-o")
        .arg(s.dir.join(out))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    if json {
        serde_json::from_slice(&o.stdout).unwrap()
    } else {
        serde_json::Value::String(String::from_utf8_lossy(&o.stdout).into_owned())
    }
}

#[test]
fn adapt_learns_a_hidden_site_and_score_applies_it() {
    let s = scene(false);
    let r = adapt(&s, "site.safetensors");
    let (a0, a) = (
        r["val_accuracy_step0"].as_f64().unwrap(),
        r["val_accuracy"].as_f64().unwrap(),
    );
    println!("VAL accuracy {a0:.3} -> {a:.3} at step {}", r["step"]);
    assert!(a >= a0 + 0.15 && a >= 0.8, "VAL accuracy {a0} -> {a}");
    assert_eq!(r["fell_back"], false);
    assert_eq!(r["curve"].as_array().unwrap().len(), 301);

    // the site file records its provenance and scores as d′ = d + wᵀφ + b
    let site = travpro::model::Site::read(&s.dir.join("site.safetensors"), 24).unwrap();
    assert_eq!(site.metadata["train_pairs"], "200");
    assert_eq!(site.metadata["step"], r["step"].to_string());
    let run = |adapter: bool, out: &str| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_travpro"));
        c.args([
            "score",
            "-q",
            "--save",
            "preference,features",
            "--model",
            s.model.to_str().unwrap(),
            "-o",
        ])
        .arg(s.dir.join(out));
        if adapter {
            c.arg("--adapter").arg(s.dir.join("site.safetensors"));
        }
        let o = c.arg(s.dir.join("frame3.png")).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert!(
            !String::from_utf8_lossy(&o.stderr).contains("another model"),
            "fit on this very model"
        );
    };
    run(false, "plain");
    run(true, "site");
    let d = npy(&s.dir.join("plain/frame3.preference.npy")).1;
    let dp = npy(&s.dir.join("site/frame3.preference.npy")).1;
    let phi = npy(&s.dir.join("plain/frame3.features.npy")).1;
    for c in 0..d.len() {
        let want = d[c]
            + site
                .weight
                .iter()
                .zip(&phi[c * 24..(c + 1) * 24])
                .map(|(w, f)| w * f)
                .sum::<f32>()
            + site.bias;
        assert!(
            (dp[c] - want).abs() < 1e-4 * (1.0 + want.abs()),
            "cell {c}: {} vs {want}",
            dp[c]
        );
    }

    // eval with the site reproduces the VAL accuracy adapt reported
    let o = Command::new(env!("CARGO_BIN_EXE_travpro"))
        .args([
            "eval",
            "--json",
            "--model",
            s.model.to_str().unwrap(),
            "--adapter",
        ])
        .arg(s.dir.join("site.safetensors"))
        .arg("--pairs")
        .arg(s.dir.join("val.jsonl"))
        .output()
        .unwrap();
    let e: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(
        (e["accuracy"].as_f64().unwrap() - a).abs() <= 1.0 / 100.0 + 1e-9,
        "eval {} vs adapt {a}",
        e["accuracy"]
    );
}

#[test]
fn reversed_train_pairs_fall_back_to_zero() {
    let s = scene(true);
    // On VAL ordered by d* (val.jsonl) reversed TRAIN pairs may or may not beat step 0 by a pair
    // of noise; what holds there is the keep-best rule: the kept step is the earliest maximum of
    // the VAL curve, and its accuracy is that maximum.
    let r = adapt(&s, "site.safetensors");
    let curve: Vec<f64> = r["curve"]
        .as_array()
        .expect("the JSON report has the curve")
        .iter()
        .map(|p| p["val_accuracy"].as_f64().unwrap())
        .collect();
    let best = curve.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let first = curve.iter().position(|&a| a == best).unwrap();
    assert_eq!(r["val_accuracy"].as_f64().unwrap(), best);
    assert_eq!(r["step"].as_u64().unwrap() as usize, first);
    assert_eq!(r["fell_back"], (first == 0));
    println!(
        "reversed TRAIN, VAL by d*: step 0 {:.3}, best {best:.3} at step {first}",
        curve[0]
    );
    // VAL that step 0 orders perfectly (val_by_d.jsonl): no step can beat it, yet the reversed
    // TRAIN pairs move w (VAL accuracy falls below 1 along the curve), so the fallback itself
    // must happen: w = 0, b = 0 written (not the last or any trained step), and reported.
    let r = adapt_with(&s, "fallback.safetensors", "val_by_d.jsonl", true);
    let curve: Vec<f64> = r["curve"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["val_accuracy"].as_f64().unwrap())
        .collect();
    assert_eq!(curve[0], 1.0);
    let worst = curve.iter().cloned().fold(f64::INFINITY, f64::min);
    assert!(
        worst < 0.9,
        "the reversed pairs never moved w: worst VAL accuracy {worst}"
    );
    assert_eq!(r["fell_back"], true, "{r}");
    assert_eq!(r["step"], 0, "{r}");
    assert_eq!(r["val_accuracy"].as_f64().unwrap(), 1.0);
    let site = travpro::model::Site::read(&s.dir.join("fallback.safetensors"), 24).unwrap();
    assert!(site.weight.iter().all(|&v| v == 0.0) && site.bias == 0.0);
    assert_eq!(site.metadata["fell_back"], "true");
    assert_eq!(site.metadata["step"], "0");
    assert_eq!(site.metadata["val_accuracy_step0"], "1");
    // and the text report says so
    let text = adapt_with(&s, "fallback2.safetensors", "val_by_d.jsonl", false);
    let text = text.as_str().unwrap();
    assert!(text.contains("no step beat step 0"), "{text}");
}
