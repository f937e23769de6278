//! The cooperative-matrix flash attention (`ops::coop_attention`). Everywhere: its WGSL parses
//! and validates in naga (with the cooperative-matrix capability) and compiles to SPIR-V for
//! every head dim and workgroup size; the same kernel with the matrix steps emulated by scalar
//! loops matches the CPU (RoPE, f16 roundings, attention) on ragged token counts, prefixes,
//! batches and split key ranges; `CoopAttention::new` fails cleanly where the device has no
//! cooperative matrices (lavapipe). On an adapter with them (NVIDIA, AMD RDNA3, Apple; not
//! lavapipe): `cargo test --release --test coop_attention -- --ignored` runs the real kernel.
//!
//! Error bound: the reference ([`coop_attention::cpu_f16`]) rounds q·scale, k and v to f16 as
//! the kernel stages them; the kernel also rounds each softmax weight to f16 (relative error
//! ≤ 2⁻¹¹, normalised by the sum of the rounded weights), which moves an output by at most
//! 2·2⁻¹¹/(1 − 2⁻¹¹)·max|v| ≈ 2.0e-3 for |v| ≤ 2, plus f32 accumulation: the tests allow 2.5e-3
//! absolute.

mod common;

use travpro::gpu::Gpu;
use travpro::ops::coop_attention::{self, CoopAttention};
use travpro::ops::{self, rope};
use travpro::seed::Rng;

const HEAD_DIMS: [usize; 5] = [16, 32, 48, 64, 80];
const ABS_TOL: f64 = 2.5e-3;

fn validate(src: &str) -> naga::Module {
    let module = naga::front::wgsl::parse_str(src).unwrap_or_else(|e| {
        panic!(
            "coop attention WGSL does not parse:\n{}",
            e.emit_to_string(src)
        );
    });
    let info = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    )
    .validate(&module)
    .unwrap_or_else(|e| {
        panic!(
            "coop attention WGSL does not validate:\n{}",
            e.emit_to_string(src)
        )
    });
    naga::back::spv::write_vec(&module, &info, &naga::back::spv::Options::default(), None)
        .expect("coop attention module writes SPIR-V");
    module
}

#[test]
fn coop_attention_wgsl_validates_in_naga() {
    // workgroups of 4 subgroups at 16 (Intel), 32 (NVIDIA, AMD RDNA) and 64 (AMD wave64)
    for hd in HEAD_DIMS {
        for wg in [64, 128, 256] {
            validate(&coop_attention::full_wgsl(hd, wg, false));
            validate(&coop_attention::full_wgsl(hd, wg, true));
        }
    }
    // the real kernel really uses cooperative matrices: without the capability naga refuses it
    let src = coop_attention::full_wgsl(64, 128, false);
    let module = naga::front::wgsl::parse_str(&src).unwrap();
    let caps = naga::valid::Capabilities::all() - naga::valid::Capabilities::COOPERATIVE_MATRIX;
    assert!(
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), caps)
            .validate(&module)
            .is_err()
    );
    // and the emulated one does not
    let src = coop_attention::full_wgsl(64, 64, true);
    assert!(!src.contains("coop_mat") && !src.contains("wgpu_cooperative_matrix"));
    // the workgroup memory it declares: 320·HD + 9728 bytes
    assert_eq!(coop_attention::workgroup_bytes(64), 30208);
    assert_eq!(coop_attention::workgroup_bytes(80), 35328);
    assert!(coop_attention::workgroup_bytes(112) <= 48 * 1024);
    assert!(coop_attention::workgroup_bytes(128) > 48 * 1024);
}

#[test]
fn coop_attention_new_fails_cleanly_without_the_feature() {
    let g = common::gpu();
    for hd in [20, 40, 72] {
        let err = CoopAttention::emulated(&g, hd)
            .err()
            .expect("head dim not a multiple of 16");
        assert!(format!("{err:#}").contains("multiple of 16"), "{err:#}");
    }
    if g.coop_matrix() {
        eprintln!(
            "{} has cooperative matrices: nothing more to check",
            g.describe()
        );
        return;
    }
    let err = CoopAttention::new(&g, 64)
        .err()
        .expect("CoopAttention::new must fail");
    let msg = format!("{err:#}");
    assert!(msg.contains("cooperative"), "{msg}");
    // a head dim whose tiles exceed the adapter's workgroup memory is refused, not miscompiled
    let limit = g.limits.max_compute_workgroup_storage_size;
    let too_big = (16..=512)
        .step_by(16)
        .find(|&hd| coop_attention::workgroup_bytes(hd) > limit)
        .expect("some head dim exceeds the limit");
    let err = CoopAttention::emulated(&g, too_big).err().expect("too big");
    assert!(format!("{err:#}").contains("workgroup memory"), "{err:#}");
}

fn shape(
    batch: usize,
    prefix: usize,
    hp: usize,
    wp: usize,
    heads: usize,
    hd: usize,
) -> rope::Shape {
    rope::Shape {
        batch,
        tokens: prefix + hp * wp,
        prefix,
        hp,
        wp,
        heads,
        head_dim: hd,
    }
}

/// Runs the kernel with `splits` key ranges against [`coop_attention::cpu_f16`]; returns (max
/// error on the reference's std, max absolute error).
fn check(g: &Gpu, op: &CoopAttention, rng: &mut Rng, s: rope::Shape, splits: usize) -> (f64, f64) {
    let d = s.heads * s.head_dim;
    let rows = s.batch * s.tokens;
    let qkv = rng.vec(rows * 3 * d, 2.0);
    let (cos, sin) = rope::tables(s.hp, s.wp, s.head_dim, 100.0);
    let (cos, sin) = if cos.is_empty() {
        (vec![0.0; 4], vec![0.0; 4])
    } else {
        (cos, sin)
    };
    let bq = g.upload("qkv", &qkv).unwrap();
    let bc = g.upload("cos", &cos).unwrap();
    let bs = g.upload("sin", &sin).unwrap();
    let bo = g.storage("o", (rows * d * 4) as u64).unwrap();
    let scratch = g
        .storage("partials", op.scratch_bytes(&s, splits).max(4))
        .unwrap();
    let launches = op.record_split(g, &s, [&bq, &bc, &bs, &bo], Some((&scratch, splits)));
    // more splits than 16-key tiles are clamped; one range needs no merge
    let used = splits.min(s.tokens.div_ceil(op.key_tile()));
    assert_eq!(launches.len(), if used > 1 { 2 } else { 1 });
    ops::run(g, &launches);
    let got = g.download(&bo, rows * d).unwrap();
    let want = coop_attention::cpu_f16(&s, &qkv, &cos, &sin);
    let abs = got
        .iter()
        .zip(&want)
        .map(|(&a, &b)| (a as f64 - b as f64).abs())
        .fold(0.0, f64::max);
    (common::rel_err(&got, &want), abs)
}

/// The emulated or real kernel over the cases; returns the worst absolute error.
fn check_all(g: &Gpu, ops_for: &dyn Fn(usize) -> CoopAttention, quick: bool) -> f64 {
    let mut rng = Rng::new(31);
    let mut worst = 0f64;
    // (batch, prefix, hp, wp, heads, head_dim, splits): tokens around 16 and 64
    let mut cases = vec![
        (1, 0, 4, 4, 2, 16, 1),   // 16: one key tile
        (2, 1, 4, 4, 1, 32, 1),   // 17
        (1, 4, 3, 9, 2, 48, 1),   // 31
        (2, 5, 6, 10, 1, 64, 1),  // 65: one query past a workgroup
        (1, 1, 9, 7, 2, 64, 2),   // 64, two key ranges
        (2, 0, 7, 9, 1, 32, 3),   // 63, three
        (1, 4, 5, 12, 2, 16, 3),  // 64
        (2, 1, 2, 3, 2, 48, 2),   // 7: a single tile, clamped to one range
        (1, 5, 6, 12, 1, 32, 4),  // 77: 5 tiles in ranges of 2, the fourth range empty
        (1, 5, 8, 11, 1, 64, 3),  // 93
        (2, 4, 1, 1, 1, 32, 1),   // 5: a single patch
        (1, 5, 0, 0, 1, 64, 1),   // 5 tokens, no patches
        (1, 1, 12, 11, 1, 48, 2), // 133
    ];
    if !quick {
        // the ViT-B/16 length at 512² (CLS + 4 registers + 32×32 patches), 2 heads
        cases.push((1, 5, 32, 32, 2, 64, 1));
        cases.push((1, 5, 32, 32, 2, 64, 3));
    }
    for (batch, prefix, hp, wp, heads, hd, splits) in cases {
        let s = shape(batch, prefix, hp, wp, heads, hd);
        let op = ops_for(hd);
        let (rel, abs) = check(g, &op, &mut rng, s, splits);
        eprintln!(
            "hd {hd} b {batch} prefix {prefix} grid {hp}x{wp} n {} splits {splits}: rel {rel:.2e} \
             abs {abs:.2e}",
            s.tokens
        );
        assert!(
            abs < ABS_TOL,
            "hd {hd} b {batch} prefix {prefix} grid {hp}x{wp} splits {splits}: abs {abs} rel {rel}"
        );
        worst = worst.max(abs);
    }
    worst
}

#[test]
fn coop_attention_emulated_matches_cpu() {
    let g = common::gpu();
    let make = |hd: usize| {
        CoopAttention::emulated(&g, hd).unwrap_or_else(|e| panic!("emulated hd {hd}: {e:#}"))
    };
    let e = check_all(&g, &make, false);
    eprintln!("emulated coop attention: worst abs error {e:.2e}");
}

#[test]
fn coop_attention_emulated_rounding_is_visible() {
    // the f16 reference is not the f32 one: the comparison above is not vacuous, and the f16
    // kernel stays within the stated bound of the exact (f32) attention too
    let g = common::gpu();
    let mut rng = Rng::new(32);
    let s = shape(1, 1, 6, 6, 2, 32);
    let d = s.heads * s.head_dim;
    let qkv = rng.vec(s.tokens * 3 * d, 2.0);
    let (cos, sin) = rope::tables(s.hp, s.wp, s.head_dim, 100.0);
    let mut rotated = qkv.clone();
    rope::cpu(&s, &cos, &sin, &mut rotated);
    let exact = ops::attention::cpu(&rotated, s.batch, s.tokens, s.heads, s.head_dim);
    let rounded = coop_attention::cpu_f16(&s, &qkv, &cos, &sin);
    let diff = exact
        .iter()
        .zip(&rounded)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(
        diff > 1e-5 && diff < 1e-2,
        "f16 rounding moved outputs by {diff}"
    );
    let op = CoopAttention::emulated(&g, 32).unwrap();
    let bq = g.upload("qkv", &qkv).unwrap();
    let bc = g.upload("cos", &cos).unwrap();
    let bs = g.upload("sin", &sin).unwrap();
    let bo = g.storage("o", (s.tokens * d * 4) as u64).unwrap();
    ops::run(&g, &op.record_split(&g, &s, [&bq, &bc, &bs, &bo], None));
    let got = g.download(&bo, s.tokens * d).unwrap();
    let vs_exact = got
        .iter()
        .zip(&exact)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(
        vs_exact < 1e-2,
        "emulated kernel vs f32 attention: {vs_exact}"
    );
}

#[test]
#[ignore = "needs an adapter with cooperative matrix (not lavapipe); run: cargo test --release --test coop_attention -- --ignored"]
fn coop_attention_matches_cpu() {
    travpro::gpu::request_coop_matrix(true);
    let g = Gpu::new().unwrap();
    assert!(
        g.coop_matrix(),
        "{} offers no cooperative matrices (16×16×16 f16→f32), or TRAVPRO_COOP_MATRIX=0 is set",
        g.describe()
    );
    for hd in HEAD_DIMS {
        let op = CoopAttention::new(&g, hd).unwrap_or_else(|e| panic!("hd {hd}: {e:#}"));
        if hd == 64 {
            eprintln!(
                "{}: cooperative-matrix attention, {} invocations per workgroup",
                g.describe(),
                op.workgroup_size()
            );
        }
    }
    let make =
        |hd: usize| CoopAttention::new(&g, hd).unwrap_or_else(|e| panic!("coop hd {hd}: {e:#}"));
    let e = check_all(&g, &make, false);
    eprintln!("coop attention: worst abs error {e:.2e}");
    let mut rng = Rng::new(33);
    // head dim 80 (35 KiB of workgroup memory: more than lavapipe's 32 KiB, so never emulated)
    let op = CoopAttention::new(&g, 80).unwrap();
    for (s, splits) in [
        (shape(2, 5, 6, 10, 2, 80), 1),
        (shape(1, 1, 12, 11, 2, 80), 3),
    ] {
        let (rel, abs) = check(&g, &op, &mut rng, s, splits);
        eprintln!(
            "hd 80 n {} splits {splits}: rel {rel:.2e} abs {abs:.2e}",
            s.tokens
        );
        assert!(abs < ABS_TOL, "hd 80 n {} splits {splits}: {abs}", s.tokens);
    }
    // the ViT-B shape at full width: 12 heads
    let op = CoopAttention::new(&g, 64).unwrap();
    for splits in [1, 4] {
        let (rel, abs) = check(&g, &op, &mut rng, shape(1, 5, 32, 32, 12, 64), splits);
        eprintln!("vitb 12 heads splits {splits}: rel {rel:.2e} abs {abs:.2e}");
        assert!(abs < ABS_TOL, "vitb splits {splits}: {abs}");
    }
}
