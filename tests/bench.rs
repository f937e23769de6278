//! The profiler (timestamp queries per launch, kernel families, counted FLOPs), `travpro bench`
//! and the persistent pipeline cache.

mod common;
use common::*;
use std::process::Command;
use travpro::model::{Student, StudentWeights};
use travpro::ops::{frame::Frame, Family};

fn fixture_a() -> StudentWeights {
    let f = fixture("a_hd48_reg4");
    StudentWeights::from_parts(
        &f.join("backbone"),
        Some(&f.join("lora")),
        &f.join("heads.safetensors"),
    )
    .unwrap()
}

fn tmpdir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("travpro-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// FLOPs of the matrix products of one forward, from the architecture alone (not the engine):
/// patch GEMM, per layer qkv, QKᵀ and PV, o, up and down, and the head projection.
fn matmul_flops(w: &StudentWeights, batch: usize) -> f64 {
    let c = &w.config;
    let b = &c.backbone;
    let (d, i, h) = (
        b.hidden_size as f64,
        b.intermediate_size as f64,
        b.num_attention_heads as f64,
    );
    let (hp, wp) = c.patch_grid();
    let np = (hp * wp) as f64;
    let n = np + 1.0 + b.num_register_tokens as f64;
    let bt = batch as f64;
    let m = bt * n;
    let k_patch = (b.num_channels * b.patch_size * b.patch_size) as f64;
    let hd = d / h;
    let mlp_up = if b.use_gated_mlp { 2.0 } else { 1.0 };
    let layer = 2.0 * m * 3.0 * d * d
        + 4.0 * bt * h * n * n * hd
        + 2.0 * m * d * d
        + 2.0 * m * mlp_up * i * d
        + 2.0 * m * i * d;
    let cells = bt * (c.heads.grid_h * c.heads.grid_w) as f64;
    2.0 * bt * np * d * k_patch
        + b.num_hidden_layers as f64 * layer
        + 2.0 * cells * c.heads.channels as f64 * d
}

#[test]
fn profile_times_every_launch_by_family() {
    let w = fixture_a();
    let mut s = Student::new(gpu(), &w).unwrap();
    let (iw, ih) = (w.config.heads.image_w, w.config.heads.image_h);
    let pixels = travpro::model::synthetic::seeded_image(ih, iw);
    let f = Frame::rgb(&pixels, iw as u32, ih as u32);
    s.run_frames(&[f, f], false).unwrap();
    let per = s.profile(2).unwrap();
    let layers = w.config.backbone.num_hidden_layers;
    let count = |fam: Family| per.iter().filter(|p| p.0 == fam).count();
    assert_eq!(count(Family::Preprocess), 2, "one frame launch per image");
    assert_eq!(count(Family::Qkv), layers);
    assert_eq!(count(Family::Attention), layers);
    assert_eq!(count(Family::OutProj), layers);
    assert_eq!(count(Family::Mlp), 2 * layers, "up and down per layer");
    assert_eq!(count(Family::LayerNorm), 2 * layers + 1);
    assert_eq!(count(Family::Other), 0, "every launch has a family");
    assert!(per.iter().all(|p| p.1.is_finite() && p.1 >= 0.0));
    let total: f64 = per.iter().map(|p| p.1).sum();
    assert!(total > 0.0, "timestamps advanced");
    // per family, the counted FLOPs are the architecture's
    let b = &w.config.backbone;
    let (d, heads) = (b.hidden_size as f64, b.num_attention_heads as f64);
    let (hp, wp) = w.config.patch_grid();
    let n = (hp * wp + 1 + b.num_register_tokens) as f64;
    let m = 2.0 * n;
    let flops = |fam: Family| {
        per.iter()
            .filter(|p| p.0 == fam)
            .map(|p| p.2.flops)
            .sum::<f64>()
    };
    let l = layers as f64;
    assert_eq!(flops(Family::Qkv), l * 2.0 * m * 3.0 * d * d);
    assert_eq!(flops(Family::OutProj), l * 2.0 * m * d * d);
    assert_eq!(
        flops(Family::Attention),
        l * 4.0 * 2.0 * heads * n * n * (d / heads)
    );
    let want = matmul_flops(&w, 2);
    let counted = s.counted_cost(2).unwrap().flops;
    assert!(
        counted >= want && counted < want * 1.05,
        "{counted:e} vs {want:e}"
    );
}

/// The figure: one ViT-B/16 forward at 512² is ≈ 215 GFLOP.
#[test]
fn vitb16_512_is_215_gflop() {
    let cfg = travpro::model::synthetic::vitb16_512_config(64);
    let w = StudentWeights {
        config: cfg,
        tensors: Default::default(),
    };
    let g = matmul_flops(&w, 1) / 1e9;
    assert!((210.0..220.0).contains(&g), "{g} GFLOP");
}

fn bench_json(args: &[&str], envs: &[(&str, &std::path::Path)]) -> serde_json::Value {
    let mut c = Command::new(env!("CARGO_BIN_EXE_travpro"));
    c.arg("bench").args(args).arg("--json");
    for (k, v) in envs {
        c.env(k, v);
    }
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    serde_json::from_slice(&o.stdout).unwrap_or_else(|e| panic!("{e}: {}", text(&o)))
}

#[test]
fn bench_reports_latency_families_and_startup() {
    let dir = tmpdir("bench");
    let v = bench_json(
        &[
            "--model", "demo", "--batch", "1,2", "--iters", "3", "--warmup", "1",
        ],
        &[("TRAVPRO_PIPELINE_CACHE", &dir)],
    );
    let runs = v["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 2);
    for r in runs {
        // the demo model is fast here: every run asked for, within the default 30 s budget
        assert_eq!(r["timed_runs"], 3, "{r}");
        assert_eq!(r["pipelined_batches"], 3, "{r}");
        assert_eq!(r["profile_runs"], 3, "{r}");
        assert_eq!(r["warmed"], true, "{r}");
        let (p50, p90) = (r["p50_ms"].as_f64().unwrap(), r["p90_ms"].as_f64().unwrap());
        assert!(p50 > 0.0 && p90 >= p50, "{r}");
        assert!(r["images_per_s"].as_f64().unwrap() > 0.0);
        assert!(r["pipelined_images_per_s"].as_f64().unwrap() > 0.0);
        assert!(
            r["gpu_ms"].as_f64().unwrap() > 0.0,
            "lavapipe has timestamps"
        );
        let fams: Vec<&str> = r["families"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| f["family"].as_str().unwrap())
            .collect();
        for want in [
            "preprocess",
            "patch embed",
            "layernorm",
            "qkv gemm",
            "attention",
            "out-proj",
            "mlp",
            "heads",
        ] {
            assert!(fams.contains(&want), "{want} missing from {fams:?}");
        }
        let share: f64 = r["families"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| f["share"].as_f64().unwrap())
            .sum();
        assert!((share - 1.0).abs() < 1e-6);
    }
    let g1 = runs[0]["gflop"].as_f64().unwrap();
    let g2 = runs[1]["gflop"].as_f64().unwrap();
    assert!((g2 / g1 - 2.0).abs() < 0.01, "batch 2 is twice the work");
    assert!(runs[1]["buffer_bytes"].as_u64() > runs[0]["buffer_bytes"].as_u64());
    let st = &v["startup"];
    assert!(st["device_s"].as_f64().unwrap() > 0.0);
    assert!(st["pipelines_cold_s"].as_f64().unwrap() > 0.0);
    assert!(
        st["model_cached_s"].as_f64().is_some(),
        "lavapipe has PIPELINE_CACHE: {st}"
    );
    assert!(
        st["cache_bytes"].as_u64().unwrap() > 0,
        "the cached start read the cold start's file: {st}"
    );
    assert!(v["weight_bytes"].as_u64().unwrap() > 0);
}

#[test]
fn bench_text_report_and_bad_model() {
    let o = travpro(&[
        "bench",
        "--model",
        "demo",
        "--iters",
        "1",
        "--warmup",
        "0",
        "--no-startup",
    ]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("GFLOP/s") && t.contains("latency p50"), "{t}");
    assert!(t.contains("runs behind the figures: 1 timed"), "{t}");
    if gpu().info.device_type == wgpu::DeviceType::Cpu {
        assert!(t.contains("not GPU numbers"), "{t}");
    }
    let o = travpro(&["bench", "--model", "no-such-model", "--no-startup"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("vitb16-512"), "{}", text(&o));
    let o = travpro(&["bench", "--model", "demo", "--batch", "0", "--no-startup"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
}

#[test]
fn pipeline_cache_written_reused_and_survives_garbage() {
    let dir = tmpdir("pcache");
    let args = [
        "--model",
        "demo",
        "--iters",
        "1",
        "--warmup",
        "0",
        "--no-startup",
    ];
    bench_json(&args, &[("TRAVPRO_PIPELINE_CACHE", &dir)]);
    let files: Vec<_> = std::fs::read_dir(&dir).unwrap().flatten().collect();
    assert_eq!(files.len(), 1, "one cache file per adapter");
    let file = files[0].path();
    assert!(std::fs::metadata(&file).unwrap().len() > 0);
    // a corrupt cache is ignored (wgpu validates its header), the run still works, and the
    // file is replaced by a good one (also when the garbage is larger than a real cache)
    let good = std::fs::read(&file).unwrap();
    for garbage in [
        b"garbage, not a pipeline cache".to_vec(),
        vec![0xA5; 2 << 20],
    ] {
        std::fs::write(&file, &garbage).unwrap();
        bench_json(&args, &[("TRAVPRO_PIPELINE_CACHE", &dir)]);
        let now = std::fs::read(&file).unwrap();
        assert_ne!(now, garbage, "a rejected cache file was kept");
        assert_eq!(now.len(), good.len());
    }
    // off: nothing is written, not even under XDG_CACHE_HOME
    let xdg = tmpdir("pcache-xdg");
    let mut c = Command::new(env!("CARGO_BIN_EXE_travpro"));
    c.arg("bench")
        .args(args)
        .env("TRAVPRO_PIPELINE_CACHE", "off")
        .env("XDG_CACHE_HOME", &xdg);
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    // (the driver may keep its own cache there: Mesa writes mesa_shader_cache)
    assert!(!xdg.join("travpro").exists());
    // unset: the default folder under XDG_CACHE_HOME
    let mut c = Command::new(env!("CARGO_BIN_EXE_travpro"));
    c.arg("bench")
        .args(args)
        .env_remove("TRAVPRO_PIPELINE_CACHE")
        .env("XDG_CACHE_HOME", &xdg);
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(xdg.join("travpro").read_dir().unwrap().count() == 1);
}

/// A device whose every forward takes `forward_s` on a fake clock; counts the forwards.
struct FakeRuns {
    clock: f64,
    forward_s: f64,
    forwards: usize,
    inflight: usize,
}

impl travpro::pipeline::bench::Runs for FakeRuns {
    fn now(&self) -> f64 {
        self.clock
    }
    fn run(&mut self) -> anyhow::Result<()> {
        self.clock += self.forward_s;
        self.forwards += 1;
        Ok(())
    }
    fn submit(&mut self, _slot: usize) -> anyhow::Result<()> {
        self.inflight += 1;
        Ok(())
    }
    fn finish(&mut self) -> anyhow::Result<()> {
        assert!(self.inflight > 0, "finish without a batch in flight");
        self.inflight -= 1;
        self.run()
    }
    fn profile(&mut self) -> anyhow::Result<Vec<(Family, f64, travpro::ops::Cost)>> {
        self.run()?;
        Ok(vec![(Family::Qkv, self.forward_s, Default::default())])
    }
}

fn fake_schedule(
    forward_s: f64,
    budget_s: Option<f64>,
) -> (travpro::pipeline::bench::Schedule, FakeRuns) {
    use travpro::pipeline::bench::{schedule, BenchOptions, Budget};
    let opts = BenchOptions {
        batches: vec![1],
        iters: 10,
        warmup: 2,
        profile_reps: 3,
        budget_s,
    };
    let mut r = FakeRuns {
        clock: 100.0,
        forward_s,
        forwards: 0,
        inflight: 0,
    };
    let s = schedule(&mut r, &opts, Budget { seconds: budget_s }, true).unwrap();
    assert_eq!(r.inflight, 0, "every batch in flight was read back");
    (s, r)
}

/// The budget (30 s by default): ViT-B on lavapipe (~73 s a forward) stops at one run per
/// figure, 3 forwards (the first pair in flight: batch 0 is the unwarmed timed run, the pair the
/// stream; then one profiled run); a GPU (2 ms) does every run asked for; no budget means every
/// run on any device.
#[test]
fn budget_stops_adding_runs_once_every_figure_has_one() {
    let (s, r) = fake_schedule(73.0, Some(30.0));
    assert_eq!(
        (
            s.warmup_runs,
            s.latencies.len(),
            s.pipelined_batches,
            s.profile_runs
        ),
        (0, 1, 2, 1)
    );
    assert!(!s.warmed);
    assert_eq!(r.forwards, 3, "the first pair in flight, one profiled");
    assert_eq!(s.latencies, vec![73.0]);
    assert_eq!(s.pipelined_s, 146.0);

    let (s, r) = fake_schedule(0.002, Some(30.0));
    assert_eq!(
        (
            s.warmup_runs,
            s.latencies.len(),
            s.pipelined_batches,
            s.profile_runs
        ),
        (2, 10, 10, 3)
    );
    assert!(
        s.warmed && s.latencies.len() >= 10,
        "statistically useful on a GPU"
    );
    assert_eq!(
        r.forwards,
        2 + 10 + 10 + 3,
        "the warm-up pair built both slots"
    );

    // 0.5 s a forward (a small model on a CPU driver): warm, then cut by the deadlines
    // (warm-up 3 s, timed 12 s, in flight 21 s, profiled 30 s of the budget)
    let (s, r) = fake_schedule(0.5, Some(30.0));
    assert!(s.warmed);
    assert_eq!(s.warmup_runs, 2);
    assert_eq!(s.latencies.len(), 10);
    assert_eq!(s.pipelined_batches, 10);
    assert_eq!(s.profile_runs, 3);
    assert!(r.clock - 100.0 <= 30.0 + 0.5);

    // 8 s: the pair is kept (16 s); no further timed run (past 12 s); a fresh stream would
    // end past 21 s, so the pair stands as the stream; profiled runs until 30 s (two)
    let (s, r) = fake_schedule(8.0, Some(30.0));
    assert_eq!(
        (
            s.warmup_runs,
            s.latencies.len(),
            s.pipelined_batches,
            s.profile_runs
        ),
        (0, 1, 2, 2)
    );
    assert_eq!(r.forwards, 4);

    // 1.5 s: the pair is kept (3 s); timed runs until 12 s; a fresh stream until 21 s
    let (s, r) = fake_schedule(1.5, Some(30.0));
    assert_eq!(
        (s.latencies.len(), s.pipelined_batches, s.profile_runs),
        (7, 7, 3)
    );
    assert!(r.clock - 100.0 <= 30.0 + 1.5);

    let (s, r) = fake_schedule(73.0, None);
    assert_eq!(
        (s.latencies.len(), s.pipelined_batches, s.profile_runs),
        (10, 10, 3)
    );
    assert_eq!(r.forwards, 2 + 9 + 10 + 3);
}

/// Two batches in flight: reading batch 0 back waits for batch 0's submit only, not for batch 1
/// queued behind it (it once waited for every submission, so a stream's first latency was two
/// forwards). A forward of ~0.1–0.5 s here; the best of three ratios (noise only slows).
#[test]
fn reading_back_a_batch_does_not_wait_for_the_next_in_flight() {
    use std::time::Instant;
    let mut cfg = travpro::model::synthetic::vitb16_512_config(16);
    cfg.backbone.hidden_size = 384;
    cfg.backbone.num_attention_heads = 6;
    cfg.backbone.intermediate_size = 1536;
    cfg.backbone.num_hidden_layers = 1;
    (cfg.heads.image_h, cfg.heads.image_w) = (256, 256);
    (cfg.heads.grid_h, cfg.heads.grid_w) = (8, 8);
    let w = travpro::model::synthetic::seeded_weights(&cfg, None).unwrap();
    let mut s = Student::new(gpu(), &w).unwrap();
    let pixels = travpro::model::synthetic::seeded_image(256, 256);
    let f = [Frame::rgb(&pixels, 256, 256)];
    let p = s.submit_frames(1, &f, false).unwrap();
    s.finish(p).unwrap();
    s.run_frames(&f, false).unwrap();
    let mut best = f64::MAX;
    for _ in 0..3 {
        let t = Instant::now();
        s.run_frames(&f, false).unwrap();
        let one = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let p0 = s.submit_frames(0, &f, false).unwrap();
        let p1 = s.submit_frames(1, &f, false).unwrap();
        let m0 = s.finish(p0).unwrap();
        let first = t.elapsed().as_secs_f64();
        let m1 = s.finish(p1).unwrap();
        let both = t.elapsed().as_secs_f64();
        assert_eq!(m0[0].preference, m1[0].preference, "same frame, same maps");
        eprintln!("one {one:.3} s, batch 0 of the pair {first:.3} s, both {both:.3} s");
        best = best.min(first / one);
    }
    assert!(
        best < 1.5,
        "batch 0 took {best:.2}× a lone forward: it waited for batch 1"
    );
}
