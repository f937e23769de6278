//! What a new user trips on (issue 12): outputs never destroy inputs, several input directories
//! keep their names, adapter selection, messages and arguments, and an overlay a person can read.

mod common;
use common::*;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn travpro_env(env: &[(&str, &str)], args: &[&str]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_travpro"));
    c.args(args);
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().expect("running travpro")
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `dir` with the fixture's two images, `img0.png` and `img1.png`.
fn photos(dir: &Path) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    for n in ["img0.png", "img1.png"] {
        std::fs::copy(fixture("a_hd48_reg4").join(n), dir.join(n)).unwrap();
    }
    dir.to_path_buf()
}

fn scored(o: &Output) -> usize {
    let t = text(o);
    t.split("scored ")
        .nth(1)
        .unwrap_or_else(|| panic!("no summary: {t}"))
        .split(' ')
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

fn k300() -> PathBuf {
    fixture("teacher").join("k300_c131")
}

fn tree(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = walkdir::WalkDir::new(dir)
        .into_iter()
        .flatten()
        .map(|e| {
            e.path()
                .strip_prefix(dir)
                .unwrap()
                .to_string_lossy()
                .into_owned()
        })
        .collect();
    v.sort();
    v
}

// ---- 1. inputs are never written or re-read ----

#[test]
fn score_refuses_to_write_over_its_inputs() {
    let tmp = tempfile::tempdir().unwrap();
    let input = photos(&tmp.path().join("in"));
    let before = std::fs::read(input.join("img0.png")).unwrap();
    // OUT equal to the input directory
    let o = travpro(&["score", "-o", s(&input), s(&input)]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("is the input directory"), "{}", text(&o));
    // an overlay that would be the input file itself
    let o = travpro(&["score", "-o", s(&input), s(&input.join("img0.png"))]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains("would be written over the input"),
        "{}",
        text(&o)
    );
    assert_eq!(std::fs::read(input.join("img0.png")).unwrap(), before);
    assert_eq!(
        tree(&input),
        vec!["", "img0.png", "img1.png"],
        "nothing written"
    );
}

#[test]
fn score_into_a_folder_inside_the_inputs_never_rescores_its_outputs() {
    let tmp = tempfile::tempdir().unwrap();
    let input = photos(&tmp.path().join("in"));
    let out = input.join("out");
    for _ in 0..2 {
        let o = travpro(&["score", "-q", "-o", s(&out), s(&input)]);
        assert!(o.status.success(), "{}", text(&o));
        assert_eq!(scored(&o), 2, "{}", text(&o));
    }
    assert!(
        !out.join("out").exists(),
        "OUT was walked: {:?}",
        tree(&out)
    );
    // another output folder: the first run's overlays (marked PNGs) are not photos
    let o = travpro(&["score", "-q", "-o", s(&input.join("out2")), s(&input)]);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(scored(&o), 2, "{}", text(&o));
    assert!(!input.join("out2/out").exists());
    // the overlay carries the mark the walk looks for
    let dec = png::Decoder::new(std::io::BufReader::new(
        std::fs::File::open(out.join("img0.png")).unwrap(),
    ));
    let r = dec.read_info().unwrap();
    assert!(r
        .info()
        .uncompressed_latin1_text
        .iter()
        .any(|t| t.keyword == "Software" && t.text.starts_with("travpro")));
}

#[test]
fn teacher_refuses_its_input_directory_and_skips_its_outputs() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("tokens");
    std::fs::create_dir_all(&input).unwrap();
    std::fs::copy(k300().join("tokens/b.npy"), input.join("b.npy")).unwrap();
    let bank = k300().join("bank.safetensors");
    let o = travpro(&["teacher", "--bank", s(&bank), "-o", s(&input), s(&input)]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("is the input directory"), "{}", text(&o));
    // outputs inside the inputs, twice, then into a sibling folder: b.npy only, every time
    let out = input.join("out");
    for o in [&out, &out, &input.join("out2")] {
        let r = travpro(&["teacher", "--bank", s(&bank), "-o", s(o), s(&input)]);
        assert!(r.status.success(), "{}", text(&r));
        assert!(text(&r).contains("teacher: 1 file,"), "{}", text(&r));
    }
    assert_eq!(tree(&input.join("out2")), vec!["", "b.teacher.npy"]);
}

#[test]
fn adapt_teacher_norm_and_convert_refuse_an_output_that_is_an_input() {
    let tmp = tempfile::tempdir().unwrap();
    let pairs = tmp.path().join("pairs.jsonl");
    std::fs::copy(fixture("eval/pairs.jsonl"), &pairs).unwrap();
    let before = std::fs::read(&pairs).unwrap();
    let o = travpro(&[
        "adapt",
        "--pairs",
        s(&pairs),
        "--val",
        s(&fixture("eval/pairs.jsonl")),
        "-o",
        s(&pairs),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("is also an input"), "{}", text(&o));
    assert_eq!(std::fs::read(&pairs).unwrap(), before);

    let tok = tmp.path().join("b.npy");
    std::fs::copy(k300().join("tokens/b.npy"), &tok).unwrap();
    let before = std::fs::read(&tok).unwrap();
    let o = travpro(&["teacher-norm", "-o", s(&tok), s(&tok)]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert_eq!(std::fs::read(&tok).unwrap(), before);

    let fx = tmp.path().join("fx");
    for part in ["backbone", "lora"] {
        std::fs::create_dir_all(fx.join(part)).unwrap();
        for e in std::fs::read_dir(fixture("a_hd48_reg4").join(part)).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), fx.join(part).join(e.file_name())).unwrap();
        }
    }
    let heads = fx.join("heads.safetensors");
    std::fs::copy(fixture("a_hd48_reg4/heads.safetensors"), &heads).unwrap();
    let before = std::fs::read(&heads).unwrap();
    let o = travpro(&[
        "convert",
        "--backbone",
        s(&fx.join("backbone")),
        "--heads",
        s(&heads),
        "-o",
        s(&heads),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert_eq!(std::fs::read(&heads).unwrap(), before);
}

// ---- 2. several input directories keep their names ----

fn floats(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

#[test]
fn teacher_sites_keep_their_names_and_stats_per_argument_match_numpy() {
    let expected = read_tensors(&k300().join("expected.safetensors"));
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("siteA"), tmp.path().join("siteB"));
    std::fs::create_dir_all(&a).unwrap();
    std::fs::create_dir_all(&b).unwrap();
    // both sites hold f.npy (the README's example); siteB also g.safetensors
    std::fs::copy(k300().join("tokens/b.npy"), a.join("f.npy")).unwrap();
    std::fs::copy(k300().join("tokens/c.npy"), b.join("f.npy")).unwrap();
    std::fs::copy(k300().join("tokens/a.safetensors"), b.join("g.safetensors")).unwrap();
    let out = tmp.path().join("out");
    let bank = k300().join("bank.safetensors");
    let o = travpro(&[
        "teacher",
        "--bank",
        s(&bank),
        "-o",
        s(&out),
        "--stats",
        s(&a),
        s(&b),
    ]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("by input argument"), "{t}");
    for (f, key) in [
        ("siteA/f.teacher.npy", "dhat_b"),
        ("siteB/f.teacher.npy", "dhat_c"),
        ("siteB/g.teacher.npy", "dhat_a"),
    ] {
        let (_, d) = npy(&out.join(f));
        assert!(rel_err(&d, &expected[key].data) <= 1e-5, "{f}");
    }
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("stats.json")).unwrap()).unwrap();
    assert_eq!(json["complete"], true);
    let by = json["by_argument"]["inputs"].as_array().unwrap();
    assert_eq!(by.len(), 2);
    assert_eq!(by[0]["input"], s(&a));
    assert_eq!(by[1]["input"], s(&b));
    // numpy's per-file usage (rows a, b, c of the generator), weighted by counted tokens
    let (u, n) = (&expected["usage_all"].data, &expected["counted_all"].data);
    let row = |i: usize| &u[i * 300..(i + 1) * 300];
    let want_a: Vec<f64> = row(1).iter().map(|&v| v as f64).collect();
    let want_b: Vec<f64> = (0..300)
        .map(|k| {
            (row(2)[k] as f64 * n[2] as f64 + row(0)[k] as f64 * n[0] as f64)
                / (n[2] as f64 + n[0] as f64)
        })
        .collect();
    for (entry, want, count) in [
        (&by[0], &want_a, n[1] as f64),
        (&by[1], &want_b, (n[0] + n[2]) as f64),
    ] {
        let got = floats(&entry["usage"]);
        let err = got
            .iter()
            .zip(want)
            .map(|(g, w)| (g - w).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-6, "{}: {err}", entry["input"]);
        assert_eq!(entry["counted_tokens"].as_f64().unwrap(), count);
        assert_eq!(entry["complete"], true);
    }
    let bc = &json["by_argument"]["bhattacharyya"];
    let want_bc: f64 = want_a
        .iter()
        .zip(&want_b)
        .map(|(p, q)| (p * q).sqrt())
        .sum();
    assert!((bc[0][1].as_f64().unwrap() - want_bc).abs() < 1e-6);
}

#[test]
fn score_sites_keep_their_names_and_same_named_sites_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let a = photos(&tmp.path().join("siteA"));
    let b = photos(&tmp.path().join("siteB"));
    let out = tmp.path().join("out");
    let o = travpro(&["score", "-q", "-o", s(&out), s(&a), s(&b)]);
    assert!(o.status.success(), "{}", text(&o));
    for site in ["siteA", "siteB"] {
        for n in ["img0", "img1"] {
            assert!(out.join(format!("{site}/{n}.preference.npy")).exists());
        }
    }
    let c = photos(&tmp.path().join("x/siteA"));
    let o = travpro(&["score", "-o", s(&tmp.path().join("o2")), s(&a), s(&c)]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("have the same name"), "{}", text(&o));
    assert!(!tmp.path().join("o2").exists(), "refused before any work");
}

#[test]
fn a_failed_input_leaves_stats_json_marked_incomplete_in_its_place() {
    let expected = read_tensors(&k300().join("expected.safetensors"));
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("bad.npy");
    std::fs::write(&bad, b"not an npy file").unwrap();
    let out = tmp.path().join("out");
    let (a, c) = (
        k300().join("tokens/a.safetensors"),
        k300().join("tokens/c.npy"),
    );
    let bank = k300().join("bank.safetensors");
    let o = travpro(&[
        "teacher",
        "--bank",
        s(&bank),
        "-o",
        s(&out),
        "--stats",
        s(&a),
        s(&bad),
        s(&c),
    ]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(1), "{t}");
    assert!(t.contains("incomplete"), "{t}");
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("stats.json")).unwrap()).unwrap();
    assert_eq!(json["complete"], false);
    assert_eq!(json["failed"].as_array().unwrap().len(), 1);
    let inputs = json["inputs"].as_array().unwrap();
    assert_eq!(inputs.len(), 3, "every input keeps its place");
    assert!(inputs[1]["usage"].is_null() && inputs[1]["error"].is_string());
    // c is still number 2, with numpy's usage
    let u = floats(&inputs[2]["usage"]);
    let want = &expected["usage_all"].data[600..900];
    let err = u
        .iter()
        .zip(want)
        .map(|(g, &w)| (g - w as f64).abs())
        .fold(0.0, f64::max);
    assert!(err < 1e-6, "{err}");
    assert!(json["bhattacharyya"][1][2].is_null());
    assert_eq!(json["by_argument"]["inputs"][1]["complete"], false);
}

// ---- 3. adapters ----

#[test]
fn info_marks_the_adapter_used_and_gpu_picks_the_second_of_two_same_named_ones() {
    // lavapipe through Vulkan and through GL: two adapters with one name
    let env = [("WGPU_BACKEND", "vulkan,gl")];
    let o = travpro_env(&env, &["info"]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    let heads: Vec<&str> = t.lines().filter(|l| l.starts_with("adapter ")).collect();
    assert!(heads.len() >= 2, "need two adapters under vulkan,gl: {t}");
    assert_eq!(heads.iter().filter(|l| l.ends_with("<- used")).count(), 1);
    let o = travpro_env(&env, &["info", "--gpu", "1"]);
    let t = text(&o);
    let marked: Vec<&str> = t.lines().filter(|l| l.ends_with("<- used")).collect();
    assert_eq!(marked.len(), 1, "{t}");
    assert!(marked[0].starts_with("adapter 1:"), "{t}");
    let backend1 = t
        .lines()
        .skip_while(|l| !l.starts_with("adapter 1:"))
        .nth(1)
        .unwrap()
        .to_string();
    // the backends by their names (wgpu's Debug would print `Gl`), Vulkan first as wgpu lists them
    assert!(backend1.contains("backend: GL, type: CPU"), "{t}");
    let backend0 = t.lines().nth(1).unwrap();
    assert!(backend0.contains("backend: Vulkan, type: CPU"), "{t}");
    let tmp = tempfile::tempdir().unwrap();
    let img = fixture("a_hd48_reg4").join("img0.png");
    let o = travpro_env(
        &env,
        &[
            "score",
            "-q",
            "--gpu",
            "1",
            "-o",
            s(&tmp.path().join("o")),
            s(&img),
        ],
    );
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("(GL, CPU)"), "{}", text(&o));
    // out of range: exit 2, naming what there is
    let o = travpro_env(&env, &["info", "--gpu", "9"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("there are"), "{}", text(&o));
}

#[test]
fn info_applies_the_adapter_name() {
    let o = travpro_env(&[("WGPU_ADAPTER_NAME", "llvmpipe")], &["info"]);
    assert!(o.status.success(), "{}", text(&o));
    let t = text(&o);
    let marked: Vec<&str> = t.lines().filter(|l| l.ends_with("<- used")).collect();
    assert_eq!(marked.len(), 1, "{t}");
    assert!(marked[0].contains("llvmpipe"), "{t}");
    let o = travpro_env(&[("WGPU_ADAPTER_NAME", "no-such-gpu-xyz")], &["info"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(!text(&o).contains("<- used"), "{}", text(&o));
}

#[test]
fn unknown_backend_and_power_preference_are_errors_listing_the_valid_values() {
    let img = fixture("a_hd48_reg4").join("img0.png");
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("o");
    for (k, v, valid) in [
        ("WGPU_BACKEND", "vulkna", "vulkan (vk)"),
        ("WGPU_POWER_PREF", "fast", "low, high, none"),
    ] {
        for args in [vec!["info"], vec!["score", "-o", s(&out), s(&img)]] {
            let o = travpro_env(&[(k, v)], &args);
            let t = text(&o);
            assert_eq!(o.status.code(), Some(2), "{k}={v} {args:?}: {t}");
            assert!(t.contains(v) && t.contains(valid), "{t}");
            assert!(!t.contains("install a Vulkan driver"), "{t}");
        }
    }
}

#[test]
fn engine_options_gpu_chooses_the_adapter() {
    use travpro::pipeline::engine::{Engine, EngineOptions};
    let w = travpro::model::StudentWeights::parse_packed(travpro::DEMO_MODEL, "demo").unwrap();
    let e = Engine::new(
        &w,
        EngineOptions {
            gpu: Some(0),
            ..Default::default()
        },
    )
    .unwrap();
    let first = travpro::gpu::list_adapters().unwrap()[0].get_info();
    assert_eq!(e.student().gpu().info.name, first.name);
    assert_eq!(e.student().gpu().info.backend, first.backend);
    let err = Engine::new(
        &w,
        EngineOptions {
            gpu: Some(99),
            ..Default::default()
        },
    )
    .err()
    .expect("adapter 99 does not exist");
    assert!(format!("{err:#}").contains("GPU adapter 99"), "{err:#}");

    // TRAVPRO_GPU, the C API's way to choose: capi/src/lib.rs's unit tests
}

// ---- 4. messages and arguments ----

#[test]
fn eval_with_no_scored_pair_has_no_accuracy() {
    let tmp = tempfile::tempdir().unwrap();
    let pairs = tmp.path().join("pairs.jsonl");
    std::fs::write(
        &pairs,
        "{\"pos\": {\"image\": \"missing.png\"}, \"neg\": {\"image\": \"missing.png\"}}\n",
    )
    .unwrap();
    let o = travpro(&["eval", "--pairs", s(&pairs), "--json"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let line = String::from_utf8_lossy(&o.stdout);
    let j: serde_json::Value = serde_json::from_str(line.trim()).unwrap();
    assert_eq!(j["pairs"], 0);
    assert!(j["accuracy"].is_null(), "{j}");
    let o = travpro(&["eval", "--pairs", s(&pairs)]);
    assert!(
        text(&o).contains("accuracy: n/a") && text(&o).contains("0 images"),
        "{}",
        text(&o)
    );
}

#[test]
fn adapt_options_are_validated_before_any_work() {
    let p = fixture("eval/pairs.jsonl");
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("site.safetensors");
    for (flag, why) in [
        ("--beta=-1", "--beta -1"),
        ("--beta=inf", "--beta inf"),
        ("--lr=nan", "--lr NaN"),
        ("--lr=0", "--lr 0"),
        ("--steps=0", "--steps 0"),
        ("--weight-decay=-0.5", "--weight-decay -0.5"),
        ("--batch-pairs=0", "--batch-pairs 0"),
    ] {
        let o = travpro(&[
            "adapt",
            "--pairs",
            s(&p),
            "--val",
            s(&p),
            "-o",
            s(&out),
            flag,
        ]);
        assert_eq!(o.status.code(), Some(2), "{flag}: {}", text(&o));
        assert!(text(&o).contains(why), "{flag}: {}", text(&o));
        assert!(!text(&o).contains("demo model"), "refused before loading");
    }
    assert!(!out.exists());
    let o = travpro(&[
        "adapt",
        "--pairs",
        s(&p),
        "--val",
        s(&p),
        "-o",
        s(&out),
        "--steps",
        "3",
    ]);
    let t = text(&o);
    assert!(t.contains("--pairs and --val are the same file"), "{t}");
    assert!(out.exists());
    // a bad line of the one file is reported once, not once for TRAIN and once for VAL
    let bad: Vec<&str> = t.lines().filter(|l| l.contains("pairs.jsonl:4:")).collect();
    assert_eq!(bad.len(), 1, "{t}");
}

#[test]
fn counts_and_resume_messages_read_as_english() {
    let tmp = tempfile::tempdir().unwrap();
    let img = fixture("a_hd48_reg4").join("img0.png");
    let out = tmp.path().join("o");
    let o = travpro(&["score", "-q", "-o", s(&out), s(&img)]);
    assert!(text(&o).contains("scored 1 image in"), "{}", text(&o));
    let input = photos(&tmp.path().join("in"));
    let o = travpro(&["score", "-q", "-o", s(&out), s(&input)]);
    assert!(o.status.success());
    let o = travpro(&["score", "-q", "--skip-existing", "-o", s(&out), s(&input)]);
    let t = text(&o);
    assert!(
        t.contains("all 2 inputs already done: nothing to score"),
        "{t}"
    );
    assert!(!t.contains("no images found"), "{t}");
}

#[test]
fn a_failing_image_is_named_once() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("in");
    std::fs::create_dir_all(&input).unwrap();
    std::fs::write(input.join("broken.png"), b"\x89PNG\r\n\x1a\n truncated").unwrap();
    let o = travpro(&["score", "-o", s(&tmp.path().join("o")), s(&input)]);
    assert_eq!(o.status.code(), Some(1));
    let t = text(&o);
    assert_eq!(t.matches("broken.png").count(), 1, "{t}");
}

#[test]
fn errors_name_the_file_not_a_temporary_one() {
    let tmp = tempfile::tempdir().unwrap();
    let target = tmp.path().join("missing/dir/stats.safetensors");
    let o = travpro(&[
        "teacher-norm",
        "-o",
        s(&target),
        s(&k300().join("tokens/b.npy")),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains(s(&target)) && !text(&o).contains(".stats.safetensors.tmp"),
        "{}",
        text(&o)
    );
    // a NaN in the heads file: the error names it
    let fx = tmp.path().join("fx");
    std::fs::create_dir_all(&fx).unwrap();
    let src = fixture("a_hd48_reg4");
    let mut heads = read_tensors(&src.join("heads.safetensors"));
    let meta = travpro::model::weights::TensorFile::read(&src.join("heads.safetensors"))
        .unwrap()
        .metadata;
    heads.get_mut("proj.weight").unwrap().data[3] = f32::NAN;
    let views: Vec<(&str, Vec<usize>, &[f32])> = heads
        .iter()
        .map(|(n, t)| (n.as_str(), t.shape.clone(), &t.data[..]))
        .collect();
    let bad = fx.join("heads.safetensors");
    travpro::model::weights::write_f32_tensors(&bad, &views, meta).unwrap();
    let o = travpro(&[
        "convert",
        "--backbone",
        s(&src.join("backbone")),
        "--heads",
        s(&bad),
        "-o",
        s(&fx.join("m.safetensors")),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains(s(&bad)) && text(&o).contains("NaN"),
        "{}",
        text(&o)
    );
}

#[test]
fn chunk_tokens_rounding_is_reported_and_bench_help_states_its_defaults() {
    let tmp = tempfile::tempdir().unwrap();
    let bank = k300().join("bank.safetensors");
    let o = travpro(&[
        "teacher",
        "--bank",
        s(&bank),
        "-o",
        s(&tmp.path().join("o")),
        "--chunk-tokens",
        "100",
        s(&k300().join("tokens/b.npy")),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("--chunk-tokens 100: using 64")
            && text(&o).contains("64 tokens per chunk"),
        "{}",
        text(&o)
    );
    let o = travpro(&["bench", "--help"]);
    let t = text(&o);
    assert!(
        t.contains("--model demo") && t.contains("f32") && t.contains("vitb16-512"),
        "{t}"
    );
}

// ---- 5. the overlay ----

use travpro::pipeline::output::{
    legend_bar_columns, legend_bar_rows, legend_height, legend_pi_columns, overlay_with,
    OverlayOptions, Scale,
};

/// matplotlib's viridis table (`_viridis_data`): entries 0, 128 (≈ 0.5) and 255, × 255.
const VIRIDIS_0: [f64; 3] = [0.267004 * 255.0, 0.004874 * 255.0, 0.329415 * 255.0];
const VIRIDIS_HALF: [f64; 3] = [0.127568 * 255.0, 0.566949 * 255.0, 0.550556 * 255.0];
const VIRIDIS_1: [f64; 3] = [0.993248 * 255.0, 0.906157 * 255.0, 0.143936 * 255.0];

fn maps(d: f32, pi: f32) -> travpro::model::Maps {
    travpro::model::Maps {
        grid_h: 3,
        grid_w: 4,
        nonground: vec![pi; 12],
        preference: vec![d; 12],
        features: None,
    }
}

fn gray(w: u32, h: u32, v: u8) -> image::RgbImage {
    image::RgbImage::from_pixel(w, h, image::Rgb([v, v, v]))
}

/// `got` within 1 (8-bit rounding; the table is sampled, not interpolated the same way) of `want`.
fn near(got: image::Rgb<u8>, want: [f64; 3], what: &str) {
    for k in 0..3 {
        assert!(
            (got[k] as f64 - want[k]).abs() <= 1.0,
            "{what}: {:?} vs {want:?}",
            got.0
        );
    }
}

fn blend(c: [f64; 3], photo: f64) -> [f64; 3] {
    c.map(|v| 0.6 * v + 0.4 * photo)
}

#[test]
fn a_fixed_scale_gives_one_colour_per_value_across_images() {
    let photo = gray(64, 48, 100);
    let no_legend = |scale| OverlayOptions {
        scale,
        legend: false,
    };
    // d = 5 on 0..10 is the middle of the colour map whatever else the image holds
    let fixed = no_legend(Scale::Fixed(0.0, 10.0));
    let a = overlay_with(&photo, &maps(5.0, 0.0), &fixed);
    near(*a.get_pixel(30, 20), blend(VIRIDIS_HALF, 100.0), "fixed 5");
    let b = overlay_with(&photo, &maps(10.0, 0.0), &fixed);
    near(*b.get_pixel(30, 20), blend(VIRIDIS_1, 100.0), "fixed 10");
    let c = overlay_with(&photo, &maps(-3.0, 0.0), &fixed);
    near(
        *c.get_pixel(30, 20),
        blend(VIRIDIS_0, 100.0),
        "fixed, below LO",
    );
    // per image, a constant map is its own minimum: dark purple, whatever its value
    let per = no_legend(Scale::PerImage);
    let p = overlay_with(&photo, &maps(5.0, 0.0), &per);
    near(*p.get_pixel(30, 20), blend(VIRIDIS_0, 100.0), "per-image");
    assert_eq!(a.dimensions(), (64, 48), "no legend: the photo's size");
    for bad in [
        "fixed:1,1",
        "fixed:2,1",
        "fixed:a,b",
        "fixed:nan,1",
        "minmax",
    ] {
        assert!(bad.parse::<Scale>().is_err(), "{bad}");
    }
    assert_eq!(
        "fixed:-2,2".parse::<Scale>().unwrap(),
        Scale::Fixed(-2.0, 2.0)
    );
}

#[test]
fn non_ground_is_a_soft_tint_not_solid_red() {
    let photo = gray(64, 48, 100);
    let opts = OverlayOptions {
        scale: Scale::Fixed(0.0, 10.0),
        legend: false,
    };
    let red = [230.0, 30.0, 30.0];
    for (pi, s) in [(0.2f32, 0.0), (0.5, 0.35), (0.9, 0.7)] {
        let o = overlay_with(&photo, &maps(5.0, pi), &opts);
        let c: [f64; 3] = [0, 1, 2].map(|k| (1.0 - s) * VIRIDIS_HALF[k] + s * red[k]);
        near(*o.get_pixel(30, 20), blend(c, 100.0), &format!("π = {pi}"));
    }
}

#[test]
fn the_legend_band_holds_the_colour_bar_and_the_pi_ramp() {
    let (w, h) = (512u32, 300u32);
    let photo = gray(w, h, 100);
    let o = overlay_with(
        &photo,
        &maps(1.0, 0.0),
        &OverlayOptions {
            scale: Scale::Fixed(-2.0, 2.0),
            legend: true,
        },
    );
    assert_eq!(o.dimensions(), (w, h + legend_height(w)));
    assert!(legend_height(w) >= 16);
    let (r0, r1) = legend_bar_rows(h, w);
    let y = (r0 + r1) / 2;
    let (x0, x1) = legend_bar_columns(w);
    near(*o.get_pixel(x0, y), VIRIDIS_0, "bar start = LO");
    near(*o.get_pixel(x1, y), VIRIDIS_1, "bar end = HI");
    near(*o.get_pixel((x0 + x1) / 2, y), VIRIDIS_HALF, "bar middle");
    let (p0, p1) = legend_pi_columns(w);
    assert!(p1 > p0 + 10 && p0 > x1);
    near(*o.get_pixel(p0, y), VIRIDIS_HALF, "π = 0");
    let red = [230.0, 30.0, 30.0];
    let at1: [f64; 3] = [0, 1, 2].map(|k| 0.3 * VIRIDIS_HALF[k] + 0.7 * red[k]);
    near(*o.get_pixel(p1, y), at1, "π = 1");
    // the labels: light pixels in the text row below the bar, at both ends
    let light = |x0: u32, x1: u32| {
        (x0..x1).any(|x| (r1 + 1..o.height()).any(|y| o.get_pixel(x, y)[0] > 200))
    };
    assert!(
        light(x0, x0 + 30) && light(x1 - 30, x1 + 1),
        "LO and HI labels"
    );
    // the photo above the band is the overlay without legend
    let plain = overlay_with(
        &photo,
        &maps(1.0, 0.0),
        &OverlayOptions {
            scale: Scale::Fixed(-2.0, 2.0),
            legend: false,
        },
    );
    assert!((0..h).all(|yy| o.get_pixel(7, yy) == plain.get_pixel(7, yy)));
}

#[test]
fn score_scale_and_legend_flags_reach_the_png() {
    let tmp = tempfile::tempdir().unwrap();
    let img = fixture("a_hd48_reg4").join("img0.png");
    let (iw, ih) = image::image_dimensions(&img).unwrap();
    let run = |dir: &str, extra: &[&str]| {
        let out = tmp.path().join(dir);
        let mut args = vec!["score", "-q", "--save", "png", "-o", s(&out)];
        args.extend_from_slice(extra);
        args.push(s(&img));
        let o = travpro(&args);
        assert!(o.status.success(), "{}", text(&o));
        image::open(out.join("img0.png")).unwrap().to_rgb8()
    };
    let with = run("a", &[]);
    assert_eq!(with.dimensions(), (iw, ih + legend_height(iw)));
    let without = run("b", &["--no-legend"]);
    assert_eq!(without.dimensions(), (iw, ih));
    // a scale far above every d: the whole photo is at the colour map's start
    let low = run("c", &["--no-legend", "--scale", "fixed:1000,2000"]);
    assert_ne!(low, without, "a fixed scale changes the colours");
    let o = travpro(&[
        "score",
        "--scale",
        "fixed:2,1",
        "-o",
        s(&tmp.path().join("d")),
        s(&img),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
}

#[test]
fn ground_masks_mirror_the_site_names_too() {
    let expected = read_tensors(&k300().join("expected.safetensors"));
    let tmp = tempfile::tempdir().unwrap();
    let masks = tmp.path().join("masks");
    for (site, tok, mask) in [("siteA", "b.npy", "b.npy"), ("siteB", "c.npy", "c.npy")] {
        std::fs::create_dir_all(tmp.path().join(site)).unwrap();
        std::fs::create_dir_all(masks.join(site)).unwrap();
        std::fs::copy(
            k300().join("tokens").join(tok),
            tmp.path().join(site).join("f.npy"),
        )
        .unwrap();
        std::fs::copy(
            k300().join("masks").join(mask),
            masks.join(site).join("f.npy"),
        )
        .unwrap();
    }
    let out = tmp.path().join("out");
    let o = travpro(&[
        "teacher",
        "--bank",
        s(&k300().join("bank.safetensors")),
        "-o",
        s(&out),
        "--stats",
        "--ground-masks",
        s(&masks),
        s(&tmp.path().join("siteA")),
        s(&tmp.path().join("siteB")),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("stats.json")).unwrap()).unwrap();
    let n = &expected["counted_ground"].data;
    let by = json["by_argument"]["inputs"].as_array().unwrap();
    assert_eq!(by[0]["counted_tokens"].as_f64().unwrap(), n[1] as f64);
    assert_eq!(by[1]["counted_tokens"].as_f64().unwrap(), n[2] as f64);
}

/// No adapter: the hint names what the backend asked for needs (a fresh Debian with lavapipe has no
/// EGL, so WGPU_BACKEND=gl finds nothing there: checked in a debootstrap chroot, 2026-12-21).
#[test]
fn no_adapter_hint_names_the_packages_of_the_backend_asked_for() {
    use travpro::gpu::no_adapter_hint;
    for gl in ["gl", "GL", "opengl", "gles", "gl,gles"] {
        let h = no_adapter_hint(Some(gl));
        assert!(
            h.contains("libegl-mesa0") && h.contains("libgl1-mesa-dri"),
            "{gl}: {h}"
        );
    }
    for vk in [None, Some("vulkan"), Some("vulkan,gl"), Some("vk")] {
        let h = no_adapter_hint(vk);
        assert!(
            h.contains("mesa-vulkan-drivers") && !h.contains("egl"),
            "{vk:?}: {h}"
        );
    }
}
