//! The teacher: parity with numpy (tools/make_teacher_fixtures.py) on three shapes, prototype
//! statistics, streamed = in-memory, teacher-norm, bank and token-file errors, and the command
//! line's outputs and exit codes.

mod common;
use common::*;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use travpro::model::teacher::{Bank, Teacher};
use travpro::model::weights::{write_f32_tensors, Tensor};
use travpro::pipeline::teacher::{teacher_file, TeacherOptions};
use travpro::pipeline::tokens::TokenFile;
use travpro::seed::{self, Rng};

fn travpro(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_travpro"))
        .args(args)
        .output()
        .expect("running travpro")
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn npy(path: &Path) -> (Vec<u64>, Vec<f32>) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let f = npyz::NpyFile::new(&bytes[..]).unwrap();
    (f.shape().to_vec(), f.into_vec::<f32>().unwrap())
}

fn write_npy_f32(path: &Path, shape: &[usize], data: &[f32]) {
    travpro::pipeline::output::write_npy(path, shape, data).unwrap();
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// |Δd̂| < 1e-5 · std(d̂), the bar.
const DHAT: Tol = Tol::rel(1e-5, "d̂ against numpy (f64): f32 dot products and softmax");
/// α against numpy: 1e-5 absolute.
const ALPHA: Tol = Tol::abs(1e-5, "α against numpy: an f32 softmax, 1e-5 absolute");

fn assert_dhat(got: &[f32], want: &[f32], what: &str) {
    let e = check(what, got, want, DHAT);
    println!("{what}: max |Δd̂| / std = {e:.2e}");
}

fn k300() -> PathBuf {
    fixture("teacher").join("k300_c131")
}

/// The K = 256, C = 2560 bank of the generator, from src/seed.rs (not stored).
fn seeded_bank() -> Bank {
    let (k, c) = (256, 2560);
    let mut t = BTreeMap::new();
    let mut put = |name: &str, shape: Vec<usize>, data: Vec<f32>| {
        t.insert(name.to_string(), Tensor::new(shape, data));
    };
    put(
        "bank",
        vec![k, c],
        seed::tensor("teacher.bank", k * c, 0.52, 0.0),
    );
    put(
        "token_mean",
        vec![c],
        seed::tensor("teacher.token_mean", c, 2.0, 0.5),
    );
    put(
        "token_std",
        vec![c],
        seed::tensor("teacher.token_std", c, 0.5, 1.0),
    );
    put(
        "scores",
        vec![k],
        seed::tensor("teacher.scores", k, 1.0, 0.0),
    );
    put("log_tau", vec![1], vec![(0.07f64).ln() as f32]);
    put("map_mean", vec![1], vec![0.1]);
    put("map_std", vec![1], vec![0.8]);
    Bank::from_tensors(&t, HashMap::new(), "seeded bank", true).unwrap()
}

fn write_bank(path: &Path, b: &Bank) {
    write_f32_tensors(path, &b.tensors(), HashMap::new()).unwrap();
}

fn all_tokens(tf: &TokenFile) -> Vec<f32> {
    let mut v = Vec::new();
    tf.read_tokens(0, tf.n_tokens(), &mut v).unwrap();
    v
}

#[test]
fn parity_k256_c2560_qwen_width() {
    let tmp = tempfile::tempdir().unwrap();
    let bank_path = tmp.path().join("bank.safetensors");
    write_bank(&bank_path, &seeded_bank());
    let bank = Bank::read(&bank_path).unwrap();
    assert_eq!((bank.k, bank.c), (256, 2560));
    let dir = fixture("teacher").join("k256_c2560");
    let tf = TokenFile::open(&dir.join("tokens.npy")).unwrap();
    assert_eq!(tf.shape, [3, 5, 2560]);
    let expected = read_tensors(&dir.join("expected.safetensors"));
    let mut t = Teacher::new(gpu(), &bank, 1 << 16).unwrap();
    let (d, a) = t.run(&all_tokens(&tf), tf.n_tokens(), true).unwrap();
    assert_dhat(&d, &expected["dhat"].data, "K=256 C=2560");
    check(
        "α K=256 C=2560",
        &a.unwrap(),
        &expected["alpha"].data,
        ALPHA,
    );
    // the plain variant gives the same maps
    let (d2, a2) = t.run(&all_tokens(&tf), tf.n_tokens(), false).unwrap();
    assert!(a2.is_none());
    assert_eq!(d, d2);
}

#[test]
fn parity_k7_c5_f16_bank_bf16_tokens() {
    let dir = fixture("teacher").join("k7_c5");
    let bank = Bank::read(&dir.join("bank.safetensors")).unwrap();
    let tf = TokenFile::open(&dir.join("tokens.safetensors")).unwrap();
    // `tokens` is picked among the file's two tensors
    assert_eq!(tf.tensor, "tokens");
    assert_eq!(tf.shape, [2, 3, 4, 5]);
    let expected = read_tensors(&dir.join("expected.safetensors"));
    let mut t = Teacher::new(gpu(), &bank, 1024).unwrap();
    let (d, a) = t.run(&all_tokens(&tf), tf.n_tokens(), true).unwrap();
    assert_dhat(&d, &expected["dhat"].data, "K=7 C=5");
    check("α K=7 C=5", &a.unwrap(), &expected["alpha"].data, ALPHA);
}

fn stats_of(expected: &BTreeMap<String, Tensor>, which: &str) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    (
        expected[&format!("usage_{which}")].data.clone(),
        expected[&format!("eff_mean_{which}")].data.clone(),
        expected[&format!("eff_median_{which}")].data.clone(),
    )
}

#[test]
fn parity_k300_c131_maps_and_statistics() {
    let dir = k300();
    let expected = read_tensors(&dir.join("expected.safetensors"));
    let bank = Bank::read(&dir.join("bank.safetensors")).unwrap();
    let mut t = Teacher::new(gpu(), &bank, 1 << 16).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    for (masked, which) in [(true, "ground"), (false, "all")] {
        let opts = TeacherOptions {
            save_alpha: true,
            stats: true,
            ground_masks: None,
            fail_fast: false,
        };
        let mut stats = Vec::new();
        for (name, file) in [("a", "a.safetensors"), ("b", "b.npy"), ("c", "c.npy")] {
            let stem = tmp.path().join(name);
            let mask = dir.join("masks").join(format!("{name}.npy"));
            let o = teacher_file(
                &mut t,
                &dir.join("tokens").join(file),
                &stem,
                masked.then_some(mask.as_path()),
                &opts,
            )
            .unwrap();
            let (shape, d) = npy(&tmp.path().join(format!("{name}.teacher.npy")));
            let want = &expected[&format!("dhat_{name}")];
            assert_eq!(
                shape,
                want.shape.iter().map(|&s| s as u64).collect::<Vec<_>>()
            );
            assert_dhat(&d, &want.data, &format!("K=300 C=131 {name}"));
            let (ashape, a) = npy(&tmp.path().join(format!("{name}.alpha.npy")));
            assert_eq!(*ashape.last().unwrap(), 300);
            if let Some(wa) = expected.get(&format!("alpha_{name}")) {
                check(&format!("α of {name}"), &a, &wa.data, ALPHA);
            }
            stats.push(o.stats.unwrap());
        }
        let (usage, eff_mean, eff_median) = stats_of(&expected, which);
        let counted = &expected[&format!("counted_{which}")].data;
        for (i, s) in stats.iter().enumerate() {
            assert_eq!(
                s.counted as f32, counted[i],
                "{which} tokens counted in input {i}"
            );
            let u: Vec<f32> = s
                .usage
                .as_ref()
                .unwrap()
                .iter()
                .map(|&v| v as f32)
                .collect();
            let eu = max_abs(&u, &usage[i * 300..(i + 1) * 300]);
            assert!(eu < 1e-6, "usage of input {i} ({which}): {eu:e}");
            // effective numbers are integers per token: the means and medians agree exactly
            assert!(
                (s.effective_mean.unwrap() - eff_mean[i] as f64).abs() < 1e-5,
                "effective mean of input {i} ({which}): {:?} vs {}",
                s.effective_mean,
                eff_mean[i]
            );
            assert_eq!(s.effective_median.unwrap() as f32, eff_median[i]);
        }
        let bc = travpro::pipeline::teacher::bhattacharyya(&stats);
        let want_bc = &expected[&format!("bhattacharyya_{which}")].data;
        for i in 0..3 {
            for j in 0..3 {
                let e = (bc[i][j].unwrap() - want_bc[i * 3 + j] as f64).abs();
                assert!(e < 1e-5, "Bhattacharyya [{i}][{j}] ({which}): {e:e}");
            }
        }
    }
}

/// A token file bigger than one chunk streams to the same maps as the in-memory path.
#[test]
fn streamed_file_equals_in_memory() {
    let (k, c) = (37, 67);
    let shape = [3, 15, 28, c];
    let n = 3 * 15 * 28;
    let mut rng = Rng::new(42);
    let mut tens = BTreeMap::new();
    tens.insert("bank".into(), Tensor::new(vec![k, c], rng.vec(k * c, 0.5)));
    tens.insert("token_mean".into(), Tensor::new(vec![c], rng.vec(c, 1.0)));
    tens.insert(
        "token_std".into(),
        Tensor::new(vec![c], (0..c).map(|_| 1.0 + 0.5 * rng.uniform()).collect()),
    );
    tens.insert("scores".into(), Tensor::new(vec![k], rng.vec(k, 1.0)));
    tens.insert("log_tau".into(), Tensor::new(vec![1], vec![-2.0]));
    tens.insert("map_mean".into(), Tensor::new(vec![1], vec![0.2]));
    tens.insert("map_std".into(), Tensor::new(vec![1], vec![0.5]));
    let bank = Bank::from_tensors(&tens, HashMap::new(), "random bank", true).unwrap();
    let tokens = rng.vec(n * c, 2.0);
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("big.npy");
    write_npy_f32(&file, &shape, &tokens);

    // in memory, one chunk
    let mut whole = Teacher::new(gpu(), &bank, 1 << 16).unwrap();
    assert!(whole.chunk_tokens() >= n);
    let (d_mem, a_mem) = whole.run(&tokens, n, true).unwrap();

    // streamed from the file, 64 tokens per chunk (100 asked: rounded down to the 64-token block)
    let mut small = Teacher::new(gpu(), &bank, 100).unwrap();
    assert_eq!(small.chunk_tokens(), 64);
    let opts = TeacherOptions {
        save_alpha: true,
        stats: false,
        ground_masks: None,
        fail_fast: false,
    };
    let o = teacher_file(&mut small, &file, &tmp.path().join("big"), None, &opts).unwrap();
    assert_eq!(o.tokens, n);
    assert!(n > 10 * small.chunk_tokens());
    let (dshape, d) = npy(&tmp.path().join("big.teacher.npy"));
    assert_eq!(dshape, [3, 15, 28]);
    let (ashape, a) = npy(&tmp.path().join("big.alpha.npy"));
    assert_eq!(ashape, [3, 15, 28, k as u64]);
    assert_eq!(d, d_mem, "streamed d̂ differs from the in-memory path");
    assert_eq!(
        a,
        a_mem.unwrap(),
        "streamed α differs from the in-memory path"
    );
    // and both agree with the CPU reference
    let (want, _) = travpro::ops::teacher::cpu(
        &tokens,
        &bank.token_mean,
        &bank.token_std,
        &bank.bank,
        &bank.scores,
        (n, k, c),
        travpro::ops::teacher::Scalars {
            log_tau: bank.log_tau,
            map_mean: bank.map_mean,
            map_std: bank.map_std,
        },
    );
    assert_dhat(&d, &want, "streamed vs CPU");
}

#[test]
fn bank_errors_name_the_tensor_and_shape() {
    let dir = k300();
    let good = read_tensors(&dir.join("bank.safetensors"));
    let check = |edit: &dyn Fn(&mut BTreeMap<String, Tensor>), want: &[&str]| {
        let mut t = good.clone();
        edit(&mut t);
        let e = Bank::from_tensors(&t, HashMap::new(), "b.safetensors", true)
            .err()
            .map(|e| format!("{e:#}"))
            .expect("a bad bank was accepted");
        for w in want {
            assert!(e.contains(w), "{e:?} lacks {w:?}");
        }
    };
    check(
        &|t| drop(t.remove("scores")),
        &["b.safetensors", "scores", "missing"],
    );
    check(
        &|t| {
            t.insert("scores".into(), Tensor::new(vec![301], vec![0.0; 301]));
        },
        &["tensor scores", "[301]", "expected [300]"],
    );
    check(
        &|t| {
            t.insert("token_std".into(), Tensor::new(vec![130], vec![1.0; 130]));
        },
        &["tensor token_std", "[130]", "expected [131]"],
    );
    check(
        &|t| t.get_mut("token_std").unwrap().data[5] = 0.0,
        &["token_std", "element 5", "> 0"],
    );
    check(
        &|t| t.get_mut("bank").unwrap().data[7] = f32::NAN,
        &["tensor bank", "element 7", "finite"],
    );
    check(
        &|t| {
            t.insert(
                "bank".into(),
                Tensor::new(vec![300 * 131], vec![0.0; 300 * 131]),
            );
        },
        &["tensor bank", "expected [K, C]"],
    );
    check(
        &|t| {
            t.insert("log_tau".into(), Tensor::new(vec![2], vec![0.0; 2]));
        },
        &["tensor log_tau", "[2]", "expected [1]"],
    );
    // the partial bank lacks the statistics: refused as a bank, accepted by read_partial
    let partial = dir.join("partial_bank.safetensors");
    let e = format!("{:#}", Bank::read(&partial).unwrap_err());
    assert!(e.contains("token_mean") && e.contains("missing"), "{e}");
    let p = Bank::read_partial(&partial).unwrap();
    assert_eq!((p.k, p.c, p.map_std), (300, 131, 1.0));
}

#[test]
fn token_file_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let err = |p: &Path| format!("{:#}", TokenFile::open(p).err().expect("accepted"));
    // rank 2
    let p = tmp.path().join("flat.npy");
    write_npy_f32(&p, &[4, 5], &[0.0; 20]);
    let e = err(&p);
    assert!(
        e.contains("flat.npy") && e.contains("[4, 5]") && e.contains("[h, w, C]"),
        "{e}"
    );
    // garbage
    let p = tmp.path().join("junk.safetensors");
    std::fs::write(&p, b"definitely not tokens").unwrap();
    assert!(err(&p).contains("junk.safetensors"));
    // truncated npy
    let p = tmp.path().join("cut.npy");
    write_npy_f32(&p, &[2, 3, 4], &[1.0; 24]);
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() - 8]).unwrap();
    let e = err(&p);
    assert!(e.contains("cut.npy") && e.contains("[2, 3, 4]"), "{e}");
    // several tensors, none named tokens
    let p = tmp.path().join("two.safetensors");
    let d = [0f32; 6];
    write_f32_tensors(
        &p,
        &[("u", vec![1, 2, 3], &d[..]), ("v", vec![1, 2, 3], &d[..])],
        HashMap::new(),
    )
    .unwrap();
    let e = err(&p);
    assert!(
        e.contains("no tensor named tokens") && e.contains("u, v"),
        "{e}"
    );
    // empty
    let p = tmp.path().join("empty.npy");
    std::fs::write(&p, b"").unwrap();
    assert!(err(&p).contains("empty"));
    // the C check names the tensor and both shapes
    let tf = TokenFile::open(&k300().join("tokens").join("a.safetensors")).unwrap();
    let e = format!(
        "{:#}",
        travpro::pipeline::teacher::check_channels(&tf, 2560, "the bank").unwrap_err()
    );
    assert!(
        e.contains("tensor x")
            && e.contains("[5, 7, 131]")
            && e.contains("expected [5, 7, 2560]")
            && e.contains("the C of the bank is 2560"),
        "{e}"
    );
}

// ---------------------------------------------------------------- the command line

#[test]
fn cli_teacher_outputs_and_stats_json() {
    let dir = k300();
    let expected = read_tensors(&dir.join("expected.safetensors"));
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let (bank, masks, tokens) = (
        dir.join("bank.safetensors"),
        dir.join("masks"),
        dir.join("tokens"),
    );
    let o = travpro(&[
        "teacher",
        "--bank",
        bank.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--save",
        "alpha",
        "--stats",
        "--ground-masks",
        masks.to_str().unwrap(),
        tokens.to_str().unwrap(),
    ]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("Bhattacharyya") && t.contains("eff.mean"), "{t}");
    assert!(t.contains("tokens/s") && t.contains("MB/s"), "{t}");
    for (name, shape) in [
        ("a", vec![5u64, 7]),
        ("b", vec![2, 5, 7]),
        ("c", vec![2, 3, 4]),
    ] {
        let (s, d) = npy(&out.join(format!("{name}.teacher.npy")));
        assert_eq!(s, shape);
        assert_dhat(&d, &expected[&format!("dhat_{name}")].data, name);
        let (s, _) = npy(&out.join(format!("{name}.alpha.npy")));
        assert_eq!(s[..s.len() - 1], shape[..]);
    }
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("stats.json")).unwrap()).unwrap();
    assert_eq!(json["K"], 300);
    let inputs = json["inputs"].as_array().unwrap();
    assert_eq!(inputs.len(), 3);
    let (usage, eff_mean, eff_median) = stats_of(&expected, "ground");
    for (i, inp) in inputs.iter().enumerate() {
        let u: Vec<f32> = inp["usage"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        assert!(max_abs(&u, &usage[i * 300..(i + 1) * 300]) < 1e-6);
        let e = &inp["effective_prototypes"];
        assert!((e["mean"].as_f64().unwrap() - eff_mean[i] as f64).abs() < 1e-5);
        assert_eq!(e["median"].as_f64().unwrap() as f32, eff_median[i]);
    }
    let bc = json["bhattacharyya"].as_array().unwrap();
    let want_bc = &expected["bhattacharyya_ground"].data;
    for i in 0..3 {
        for j in 0..3 {
            let v = bc[i][j].as_f64().unwrap();
            assert!((v - want_bc[i * 3 + j] as f64).abs() < 1e-5);
        }
    }
}

#[test]
fn cli_teacher_chunked_equals_default() {
    let dir = k300();
    let tmp = tempfile::tempdir().unwrap();
    let bank = dir.join("bank.safetensors");
    let input = dir.join("tokens").join("b.npy");
    let run = |out: &Path, extra: &[&str]| {
        let mut args = vec![
            "teacher",
            "--bank",
            bank.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        args.push(input.to_str().unwrap());
        let o = travpro(&args);
        assert!(o.status.success(), "{}", text(&o));
        std::fs::read(out.join("b.teacher.npy")).unwrap()
    };
    let a = run(&tmp.path().join("one"), &[]);
    let b = run(&tmp.path().join("many"), &["--chunk-tokens", "1"]);
    assert_eq!(a, b);
}

#[test]
fn cli_teacher_bad_bank_is_exit_2() {
    let dir = k300();
    let tmp = tempfile::tempdir().unwrap();
    let input = dir.join("tokens").join("a.safetensors");
    let out = tmp.path().join("out");
    // missing file
    let o = travpro(&[
        "teacher",
        "--bank",
        tmp.path().join("nope.safetensors").to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        input.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    // scores of the wrong length
    let mut t = read_tensors(&dir.join("bank.safetensors"));
    t.insert("scores".into(), Tensor::new(vec![299], vec![0.0; 299]));
    let bad = tmp.path().join("bad.safetensors");
    let views: Vec<(&str, Vec<usize>, &[f32])> = t
        .iter()
        .map(|(n, x)| (n.as_str(), x.shape.clone(), &x.data[..]))
        .collect();
    write_f32_tensors(&bad, &views, HashMap::new()).unwrap();
    let o = travpro(&[
        "teacher",
        "--bank",
        bad.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        input.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let t = text(&o);
    assert!(
        t.contains("bad.safetensors")
            && t.contains("tensor scores")
            && t.contains("expected [300]"),
        "{t}"
    );
    assert!(!out.join("a.teacher.npy").exists());
}

#[test]
fn cli_teacher_bad_token_file_is_exit_1_and_the_rest_written() {
    let dir = k300();
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("in");
    std::fs::create_dir_all(input.join("day2")).unwrap();
    std::fs::copy(
        dir.join("tokens").join("a.safetensors"),
        input.join("a.safetensors"),
    )
    .unwrap();
    std::fs::copy(dir.join("tokens").join("c.npy"), input.join("day2/c.npy")).unwrap();
    std::fs::write(input.join("broken.npy"), b"\x93NUMPY garbage").unwrap();
    write_npy_f32(&input.join("wide.npy"), &[2, 3, 64], &[0.5; 384]);
    let out = tmp.path().join("out");
    let bank = dir.join("bank.safetensors");
    let o = travpro(&[
        "teacher",
        "--bank",
        bank.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        input.to_str().unwrap(),
    ]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(1), "{t}");
    assert!(t.contains("broken.npy"), "{t}");
    assert!(
        t.contains("wide.npy")
            && t.contains("shape [2, 3, 64]")
            && t.contains("expected [2, 3, 131]"),
        "{t}"
    );
    assert!(t.contains("2 failed"), "{t}");
    assert!(out.join("a.teacher.npy").exists());
    assert!(out.join("day2/c.teacher.npy").exists());
    assert!(!out.join("wide.teacher.npy").exists());
    // no temporary file left behind
    let leftovers: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
        .collect();
    assert!(leftovers.is_empty());
}

#[test]
fn cli_teacher_missing_mask_fails_that_input() {
    let dir = k300();
    let tmp = tempfile::tempdir().unwrap();
    let masks = tmp.path().join("masks");
    std::fs::create_dir_all(&masks).unwrap();
    std::fs::copy(dir.join("masks/a.npy"), masks.join("a.npy")).unwrap();
    // a mask of the wrong shape for c
    std::fs::copy(dir.join("masks/a.npy"), masks.join("c.npy")).unwrap();
    let out = tmp.path().join("out");
    let bank = dir.join("bank.safetensors");
    let a = dir.join("tokens/a.safetensors");
    let c = dir.join("tokens/c.npy");
    let o = travpro(&[
        "teacher",
        "--bank",
        bank.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--stats",
        "--ground-masks",
        masks.to_str().unwrap(),
        a.to_str().unwrap(),
        c.to_str().unwrap(),
    ]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(1), "{t}");
    assert!(
        t.contains("ground mask") && t.contains("[5, 7]") && t.contains("[2, 3, 4]"),
        "{t}"
    );
    assert!(out.join("a.teacher.npy").exists() && out.join("stats.json").exists());
}

#[test]
fn cli_teacher_norm_matches_numpy_and_makes_a_bank() {
    let dir = k300();
    let expected = read_tensors(&dir.join("expected.safetensors"));
    let tmp = tempfile::tempdir().unwrap();
    let tokens = dir.join("tokens");
    // token statistics alone
    let stats = tmp.path().join("stats.safetensors");
    let o = travpro(&[
        "teacher-norm",
        "-o",
        stats.to_str().unwrap(),
        "--chunk-tokens",
        "10",
        tokens.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let s = read_tensors(&stats);
    assert_eq!(s.len(), 2);
    let em = max_abs(&s["token_mean"].data, &expected["norm_token_mean"].data);
    let es = max_abs(&s["token_std"].data, &expected["norm_token_std"].data);
    assert!(
        em < 1e-5 && es < 1e-5,
        "token_mean {em:e}, token_std {es:e}"
    );

    // with a partial bank and ground masks: a complete bank
    let bank = tmp.path().join("bank.safetensors");
    let (partial, masks) = (dir.join("partial_bank.safetensors"), dir.join("masks"));
    let o = travpro(&[
        "teacher-norm",
        "-o",
        bank.to_str().unwrap(),
        "--bank",
        partial.to_str().unwrap(),
        "--ground-masks",
        masks.to_str().unwrap(),
        tokens.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let b = Bank::read(&bank).unwrap();
    let want = &expected["norm_map"].data; // ground mean, std; all mean, std
    let f_std = want[1];
    assert!(
        (b.map_mean - want[0]).abs() <= 1e-5 * f_std && (b.map_std - want[1]).abs() <= 1e-5 * f_std,
        "map_mean {} vs {}, map_std {} vs {}",
        b.map_mean,
        want[0],
        b.map_std,
        want[1]
    );
    assert!(max_abs(&b.token_std, &expected["norm_token_std"].data) < 1e-5);
    // the assembled bank runs
    let out = tmp.path().join("out");
    let o = travpro(&[
        "teacher",
        "--bank",
        bank.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        tokens.join("a.safetensors").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));

    // a token file of another C is refused before anything is written
    let odd = tmp.path().join("odd");
    std::fs::create_dir_all(&odd).unwrap();
    write_npy_f32(&odd.join("w.npy"), &[1, 2, 9], &[1.0; 18]);
    let bad_out = tmp.path().join("bad.safetensors");
    let o = travpro(&[
        "teacher-norm",
        "-o",
        bad_out.to_str().unwrap(),
        "--bank",
        partial.to_str().unwrap(),
        odd.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).contains("expected [1, 2, 131]"), "{}", text(&o));
    assert!(!bad_out.exists());
}
