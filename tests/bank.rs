//! `travpro bank` and `grid-masks`: the k-means kernel against its CPU reference, Lloyd against
//! scikit-learn (tools/make_bank_fixtures.py: centroids after 1 and 6 iterations from a given
//! B0, an empty cluster re-seeded), chunked streaming bit-identical to one chunk, k-means++
//! against scikit-learn's median inertia, all-or-nothing inputs, `teacher-norm --bank` keeping a
//! clustered bank's statistics, and grid-masks against torch's pooling windows.

mod common;
use common::op::{case, check, out, run_cases, Case, Tol};
use common::*;
use std::path::{Path, PathBuf};
use travpro::model::bank::{kmeans, stats_hash, Init, KMeansOptions, MemoryTokens, Scorer};
use travpro::ops::kmeans::cpu_scores;
use travpro::seed::Rng;

fn dir(case: &str) -> PathBuf {
    fixture("bank").join(case)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn json(o: &std::process::Output) -> serde_json::Value {
    assert!(o.status.success(), "travpro failed: {}", text(o));
    serde_json::from_slice(&o.stdout).unwrap_or_else(|e| panic!("{e}: {}", text(o)))
}

/// Runs `bank` on a Lloyd fixture from its B0 with --tol 0.
fn lloyd(case: &str, iters: usize, chunk: usize, out: &Path) -> serde_json::Value {
    let d = dir(case);
    let o = travpro(&[
        "bank",
        "--stats",
        s(&d.join("stats.safetensors")),
        "--init",
        s(&d.join("init.safetensors")),
        "--tol",
        "0",
        "--iters",
        &iters.to_string(),
        "--ground-masks",
        s(&d.join("ground")),
        "--missing-mask",
        "ground",
        "--chunk-tokens",
        &chunk.to_string(),
        "--json",
        "-o",
        s(out),
        s(&d.join("tokens")),
    ]);
    json(&o)
}

/// Lloyd's centroids against scikit-learn's (f64): f32 sums of the assigned tokens.
const CENTROIDS: Tol = Tol::rel(
    1e-5,
    "f32 sums of the assigned tokens against scikit-learn (f64)",
);

fn check_centroids(got: &[f32], want: &[f32]) {
    check("centroids vs scikit-learn", got, want, CENTROIDS);
}

/// The kernel's scores against `cpu_scores` (f64): f32 dot products over C ≤ 64 channels.
const SCORES: Tol = Tol::rel(
    1e-5,
    "f32 dot products over C ≤ 64 against an f64 reference",
);

/// (tokens N, prototypes K, channels C)
fn kmeans_cases() -> Vec<Case<(usize, usize, usize)>> {
    [(130, 70, 37), (5, 3, 16), (64, 64, 64), (200, 257, 5)]
        .into_iter()
        .map(|(n, k, c)| case(format!("N={n} K={k} C={c}"), (n, k, c), SCORES))
        .collect()
}

/// The op under test (the k-means kernel, through the `Scorer` that `travpro bank` uses), the
/// one place that calls it: every score ⟨t, b⟩ − ½‖b‖² (or the plain logits ⟨t, b⟩ without
/// `half_norms`), and each token's best (score, prototype).
fn kmeans_op(
    bank: &[f32],
    tokens: &[f32],
    (k, c): (usize, usize),
    half_norms: bool,
) -> (Vec<f32>, Vec<(f32, usize)>) {
    let mut sc = Scorer::new(gpu(), k, c, 96).unwrap();
    sc.set_bank(bank, half_norms).unwrap();
    let mut scores = Vec::new();
    sc.scores(tokens, &mut scores).unwrap();
    (scores, sc.assign(tokens).unwrap())
}

fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

#[test]
fn kernel_matches_cpu_reference_on_ragged_shapes() {
    run_cases("kmeans", &kmeans_cases(), |cs| {
        let (n, k, c) = cs.shape;
        let mut rng = Rng::new((n * 1000 + k * 10 + c) as u64);
        let tokens = rng.vec(n * c, 1.0);
        let bank = rng.vec(k * c, 1.0);
        let hn: Vec<f32> = bank
            .chunks(c)
            .map(|b| 0.5 * b.iter().map(|v| v * v).sum::<f32>())
            .collect();
        let want = cpu_scores(&tokens, &bank, &hn, (n, k, c));
        let (scores, best) = kmeans_op(&bank, &tokens, (k, c), true);
        // the best score and the chosen prototype's reference score against the row's top, to
        // 1e-5 of the largest |score| (the chosen one is the argmax up to f32 rounding)
        let scale = want.iter().map(|v| v.abs()).fold(0.0, f64::max);
        let near_top = Tol::abs(1e-5 * scale, "best score: 1e-5 of the largest |score|");
        let tops: Vec<f32> = want
            .chunks(k)
            .map(|row| row.iter().cloned().fold(f64::NEG_INFINITY, f64::max) as f32)
            .collect();
        let chosen: Vec<f32> = best
            .iter()
            .enumerate()
            .map(|(t, &(_, bk))| want[t * k + bk] as f32)
            .collect();
        let best_scores = best.iter().map(|&(s, _)| s).collect();
        // plain logits (hn = 0)
        let (logits, _) = kmeans_op(&bank, &tokens, (k, c), false);
        let want_logits = cpu_scores(&tokens, &bank, &vec![0f32; k], (n, k, c));
        vec![
            out("scores", scores, f32s(&want), cs.tol),
            out("best score", best_scores, tops.clone(), near_top),
            out("score of the chosen k", chosen, tops, near_top),
            out("logits", logits, f32s(&want_logits), cs.tol),
        ]
    });
}

#[test]
fn ties_go_to_the_smallest_prototype() {
    let gpu = gpu();
    let c = 8;
    // prototypes 1, 3 and 66 are the same row: every token nearest to it must pick 1
    let mut rng = Rng::new(3);
    let mut bank = rng.vec(70 * c, 1.0);
    let row: Vec<f32> = (0..c).map(|i| 5.0 + i as f32).collect();
    for k in [1usize, 3, 66] {
        bank[k * c..(k + 1) * c].copy_from_slice(&row);
    }
    let tokens: Vec<f32> = (0..10).flat_map(|_| row.clone()).collect();
    let mut sc = Scorer::new(gpu, 70, c, 64).unwrap();
    sc.set_bank(&bank, true).unwrap();
    for (_, k) in sc.assign(&tokens).unwrap() {
        assert_eq!(k, 1);
    }
}

#[test]
fn lloyd_matches_scikit_learn() {
    let tmp = tempfile::tempdir().unwrap();
    let want = read_tensors(&dir("lloyd").join("expected.safetensors"));
    for (iters, name) in [(1, "centroids_1"), (6, "centroids")] {
        let out = tmp.path().join(format!("b{iters}.safetensors"));
        let j = lloyd("lloyd", iters, 8192, &out);
        assert_eq!(j["iterations"], iters);
        assert_eq!(j["tokens"], 97);
        let got = read_tensors(&out);
        check_centroids(&got["bank"].data, &want[name].data);
        let inertia: Vec<f64> = serde_json::from_value(j["inertia"].clone()).unwrap();
        let expected: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir("lloyd").join("expected.json")).unwrap())
                .unwrap();
        let want_inertia: Vec<f64> = serde_json::from_value(expected["inertia"].clone()).unwrap();
        assert_eq!(inertia.len(), iters);
        for (g, w) in inertia.iter().zip(&want_inertia) {
            assert!((g - w).abs() <= 1e-5 * w, "inertia {g} vs {w}");
        }
        // the partial bank: statistics copied, scores 0, log_tau ln 0.1, counts
        let stats = read_tensors(&dir("lloyd").join("stats.safetensors"));
        assert_eq!(got["token_mean"].data, stats["token_mean"].data);
        assert_eq!(got["token_std"].data, stats["token_std"].data);
        assert!(got["scores"].data.iter().all(|&v| v == 0.0));
        assert_eq!(got["log_tau"].data, vec![0.1f32.ln()]);
        assert_eq!(got["counts"].data.iter().sum::<f32>(), 97.0);
        assert!(
            !got.contains_key("map_mean"),
            "a partial bank has no map statistics"
        );
        let meta = travpro::model::weights::TensorFile::read(&out)
            .unwrap()
            .metadata;
        assert_eq!(
            meta["stats_hash"],
            stats_hash(&stats["token_mean"].data, &stats["token_std"].data)
        );
    }
}

#[test]
fn empty_cluster_is_reseeded_as_scikit_learn() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("b.safetensors");
    let j = lloyd("empty", 6, 8192, &out);
    let reseeded = j["reseeded"].as_array().unwrap();
    assert_eq!(reseeded.len(), 1, "{j}");
    assert_eq!(reseeded[0]["iteration"], 1);
    assert_eq!(reseeded[0]["k"], 2);
    let want = read_tensors(&dir("empty").join("expected.safetensors"));
    check_centroids(&read_tensors(&out)["bank"].data, &want["centroids"].data);
}

#[test]
fn chunked_stream_is_bit_identical_to_one_chunk() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (
        tmp.path().join("a.safetensors"),
        tmp.path().join("b.safetensors"),
    );
    let ja = lloyd("empty", 6, 7, &a);
    let jb = lloyd("empty", 6, 100_000, &b);
    assert_eq!(ja["inertia"], jb["inertia"]);
    assert_eq!(ja["final_inertia"], jb["final_inertia"]);
    let (ta, tb) = (read_tensors(&a), read_tensors(&b));
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&ta["bank"].data), bits(&tb["bank"].data));
    assert_eq!(ta["counts"].data, tb["counts"].data);
}

#[test]
fn kmeans_plus_plus_is_within_two_percent_of_scikit_learn() {
    let d = dir("pp");
    let want: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("expected.json")).unwrap()).unwrap();
    let median = want["median"].as_f64().unwrap();
    let tmp = tempfile::tempdir().unwrap();
    for seed in ["0", "1", "2"] {
        let out = tmp.path().join(format!("pp{seed}.safetensors"));
        let j = json(&travpro(&[
            "bank",
            "--stats",
            s(&d.join("stats.safetensors")),
            "--k",
            "8",
            "--seed",
            seed,
            "--json",
            "-o",
            s(&out),
            s(&d.join("tokens")),
        ]));
        let got = j["final_inertia"].as_f64().unwrap();
        assert!(
            got <= 1.02 * median,
            "seed {seed}: inertia {got} vs scikit-learn's median {median}"
        );
    }
}

#[test]
fn library_kmeans_on_memory_tokens_equals_the_command() {
    let d = dir("lloyd");
    let stats = read_tensors(&d.join("stats.safetensors"));
    let init = read_tensors(&d.join("init.safetensors"));
    // b.safetensors alone (no mask): the library on the same tokens in memory
    let tf = travpro::pipeline::tokens::TokenFile::open(&d.join("tokens/b.safetensors")).unwrap();
    let mut raw = Vec::new();
    tf.read_tokens(0, tf.n_tokens(), &mut raw).unwrap();
    let mut stream = MemoryTokens {
        raw: &raw,
        mean: &stats["token_mean"].data,
        std: &stats["token_std"].data,
    };
    let opts = KMeansOptions {
        k: 5,
        iters: 3,
        tol: 0.0,
        init: Init::Given(init["bank"].data.clone()),
        seed: 0,
        chunk_tokens: 16,
    };
    let r = kmeans(gpu(), &mut stream, &opts, &mut |_, _| {}).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("b.safetensors");
    let j = json(&travpro(&[
        "bank",
        "--stats",
        s(&d.join("stats.safetensors")),
        "--init",
        s(&d.join("init.safetensors")),
        "--tol",
        "0",
        "--iters",
        "3",
        "--json",
        "-o",
        s(&out),
        s(&d.join("tokens/b.safetensors")),
    ]));
    assert_eq!(j["tokens"], 60);
    assert_eq!(read_tensors(&out)["bank"].data, r.centroids);
}

#[test]
fn missing_mask_or_bad_input_writes_nothing() {
    let d = dir("lloyd");
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("b.safetensors");
    let base = |extra: &[&str]| {
        let mut a = vec![
            "bank",
            "--stats",
            s(&d.join("stats.safetensors")).to_string().leak(),
            "--init",
            s(&d.join("init.safetensors")).to_string().leak(),
            "-o",
            s(&out).to_string().leak(),
        ];
        a.extend_from_slice(extra);
        travpro(&a)
    };
    // b.safetensors has no mask: the default --missing-mask error refuses
    let masks = d.join("ground");
    let o = base(&["--ground-masks", s(&masks), s(&d.join("tokens"))]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("no ground mask"), "{}", text(&o));
    assert!(!out.exists());
    // an unreadable token file among good ones
    let bad = tmp.path().join("bad.npy");
    std::fs::write(&bad, b"not a token file").unwrap();
    let o = base(&[s(&d.join("tokens")), s(&bad)]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(!out.exists());
    // --k disagreeing with --init FILE
    let o = base(&["--k", "4", s(&d.join("tokens"))]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(!out.exists());
}

#[test]
fn teacher_norm_keeps_a_clustered_banks_statistics() {
    let d = dir("lloyd");
    let tmp = tempfile::tempdir().unwrap();
    let clustered = tmp.path().join("clustered.safetensors");
    lloyd("lloyd", 2, 8192, &clustered);
    // scores as fit-teacher would leave them (bank's own are 0: f would be constant)
    let rewrite =
        |from: &Path, to: &Path, edit: &dyn Fn(&mut travpro::model::weights::TensorFile)| {
            let mut t = travpro::model::weights::TensorFile::read(from).unwrap();
            edit(&mut t);
            let views: Vec<(&str, Vec<usize>, &[f32])> = t
                .tensors
                .iter()
                .map(|(n, x)| (n.as_str(), x.shape.clone(), &x.data[..]))
                .collect();
            travpro::model::weights::write_f32_tensors(to, &views, t.metadata.clone()).unwrap();
        };
    let bank = tmp.path().join("bank.safetensors");
    rewrite(&clustered, &bank, &|t| {
        let s = t.tensors.get_mut("scores").unwrap();
        s.data = (0..s.data.len()).map(|i| i as f32).collect();
    });
    let out = tmp.path().join("full.safetensors");
    let o = travpro(&[
        "teacher-norm",
        "--bank",
        s(&bank),
        "--ground-masks",
        s(&d.join("ground")),
        "-o",
        s(&out),
        s(&d.join("tokens/a.npy")),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let (b, f) = (read_tensors(&bank), read_tensors(&out));
    // the corpus (a.npy alone) has other statistics than stats.safetensors: kept anyway
    assert_eq!(f["token_mean"].data, b["token_mean"].data);
    assert_eq!(f["token_std"].data, b["token_std"].data);
    assert!(f["map_std"].data[0] > 0.0);
    // a bank whose statistics were changed after clustering is refused
    let tampered = tmp.path().join("tampered.safetensors");
    rewrite(&bank, &tampered, &|t| {
        t.tensors.get_mut("token_mean").unwrap().data[0] += 1.0;
    });
    let out2 = tmp.path().join("full2.safetensors");
    let o = travpro(&[
        "teacher-norm",
        "--bank",
        s(&tampered),
        "-o",
        s(&out2),
        s(&d.join("tokens/a.npy")),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("stats_hash"), "{}", text(&o));
    assert!(!out2.exists());
}

fn npy_u8(path: &Path) -> (Vec<u64>, Vec<u8>) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let f = npyz::NpyFile::new(&bytes[..]).unwrap();
    (f.shape().to_vec(), f.into_vec::<u8>().unwrap())
}

#[test]
fn grid_masks_match_torch_pooling_and_are_found_by_their_names() {
    let d = dir("grid");
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("g");
    // a directory keeps the relative paths below it; a file given directly is named by its stem
    for (grid, input, file) in [
        ("4x6", d.join("masks"), "sub/random"),
        ("2x2", d.join("masks/tie.png"), "tie"),
    ] {
        if grid == "4x6" {
            // tie.png (4 x 4 pixels) is smaller than a 4x6 grid: reported, exit 1, the rest written
            let o = travpro(&["grid-masks", "--grid", grid, "-o", s(&out), s(&input)]);
            assert_eq!(o.status.code(), Some(1), "{}", text(&o));
            assert!(text(&o).contains("tie.png"), "{}", text(&o));
        } else {
            let o = travpro(&["grid-masks", "--grid", grid, "-o", s(&out), s(&input)]);
            assert!(o.status.success(), "{}", text(&o));
        }
        let (shape, got) = npy_u8(&out.join(format!("{file}.npy")));
        let (wshape, want) = npy_u8(&d.join("expected").join(format!("{file}.npy")));
        assert_eq!(shape, wshape);
        assert_eq!(got, want, "{file}");
        // what bank / teacher-norm read: nonzero = ground
        let m = travpro::pipeline::tokens::read_mask(&out.join(format!("{file}.npy"))).unwrap();
        let ground = want.iter().filter(|&&v| v == 1).count();
        assert_eq!(m.ground.iter().filter(|&&g| g).count(), ground);
    }
    // ties are non-ground: the 2x2 case has three half-and-half windows
    let (_, tie) = npy_u8(&out.join("tie.npy"));
    assert_eq!(tie, vec![0, 0, 0, 1]);
    let o = travpro(&[
        "grid-masks",
        "--grid",
        "4by6",
        "-o",
        s(&out),
        s(&d.join("masks")),
    ]);
    assert_eq!(o.status.code(), Some(2));
}
