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
//! 2·2⁻¹¹/(1 − 2⁻¹¹)·max|v| ≈ 2.0e-3 for |v| ≤ 2, plus f32 accumulation: the case table
//! ([`cases`], run by `common::op::run_cases`) allows 2.5e-3 absolute ([`F16_WEIGHTS`]).

mod common;

use common::cases::{att, vitb_attention, Att};
use common::op::{case, check, out, run_cases, Case, Outcome, Tol};
use travpro::gpu::Gpu;
use travpro::ops::coop_attention::{self, CoopAttention};
use travpro::ops::{self, rope};
use travpro::seed::Rng;

const HEAD_DIMS: [usize; 5] = [16, 32, 48, 64, 80];

/// The f16 rounding of each softmax weight (≤ 2·2⁻¹¹/(1 − 2⁻¹¹)·max|v| ≈ 2.0e-3 for |v| ≤ 2)
/// plus f32 accumulation, against the reference that rounds q·scale, k and v as the kernel does.
const F16_WEIGHTS: Tol = Tol::abs(
    2.5e-3,
    "f16 softmax weights: ≤ 2·2⁻¹¹·max|v| ≈ 2.0e-3 absolute, plus f32 sums",
);

/// The case table (batch, prefix, grid, heads, head_dim, key ranges): tokens around the 16-key
/// tile and the 64-query workgroup, ranges split, clamped and empty, and the ViT-B/16 length.
fn cases() -> Vec<Case<Att>> {
    let t = F16_WEIGHTS;
    vec![
        case("16: one key tile", att(1, 0, (4, 4), 2, 16, 1), t),
        case("17", att(2, 1, (4, 4), 1, 32, 1), t),
        case("31", att(1, 4, (3, 9), 2, 48, 1), t),
        case(
            "65: one query past a workgroup",
            att(2, 5, (6, 10), 1, 64, 1),
            t,
        ),
        case("64, two key ranges", att(1, 1, (9, 7), 2, 64, 2), t),
        case("63, three", att(2, 0, (7, 9), 1, 32, 3), t),
        case("64, three, hd 16", att(1, 4, (5, 12), 2, 16, 3), t),
        case(
            "7: a single tile, clamped to one range",
            att(2, 1, (2, 3), 2, 48, 2),
            t,
        ),
        case(
            "77: 5 tiles in ranges of 2, the fourth empty",
            att(1, 5, (6, 12), 1, 32, 4),
            t,
        ),
        case("93", att(1, 5, (8, 11), 1, 64, 3), t),
        case("5: a single patch", att(2, 4, (1, 1), 1, 32, 1), t),
        case("5 tokens, no patches", att(1, 5, (0, 0), 1, 64, 1), t),
        case("133, two ranges", att(1, 1, (12, 11), 1, 48, 2), t),
        // the ViT-B/16 length at 512² (CLS + 4 registers + 32×32 patches), 2 heads
        case("ViT-B length, 2 heads", vitb_attention(1, 2, 1), t),
        case(
            "ViT-B length, 2 heads, 3 ranges",
            vitb_attention(1, 2, 3),
            t,
        ),
    ]
}

/// Cases only the real kernel runs: head dim 80 (35 KiB of workgroup memory: more than
/// lavapipe's 32 KiB, so never emulated) and the ViT-B shape at full width.
fn device_cases() -> Vec<Case<Att>> {
    let t = F16_WEIGHTS;
    vec![
        case("hd 80, 65 tokens", att(2, 5, (6, 10), 2, 80, 1), t),
        case(
            "hd 80, 133 tokens, 3 ranges",
            att(1, 1, (12, 11), 2, 80, 3),
            t,
        ),
        case("ViT-B 12 heads", vitb_attention(1, 12, 1), t),
        case("ViT-B 12 heads, 4 ranges", vitb_attention(1, 12, 4), t),
    ]
}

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

/// RoPE tables for `s`; a non-empty table even without patches (the kernel never reads it then).
fn tables(s: &rope::Shape) -> (Vec<f32>, Vec<f32>) {
    let (cos, sin) = rope::tables(s.hp, s.wp, s.head_dim, 100.0);
    if cos.is_empty() {
        (vec![0.0; 4], vec![0.0; 4])
    } else {
        (cos, sin)
    }
}

/// The op under test, the one place that calls it: `qkv` [B·N, 3·D] → [B·N, D], the key range
/// in `a.splits` ranges.
fn coop_attention_op(
    g: &Gpu,
    op: &CoopAttention,
    a: &Att,
    qkv: &[f32],
    cos: &[f32],
    sin: &[f32],
) -> Vec<f32> {
    let s = &a.shape;
    let d = s.heads * s.head_dim;
    let rows = s.batch * s.tokens;
    let bq = g.upload("qkv", qkv).unwrap();
    let bc = g.upload("cos", cos).unwrap();
    let bs = g.upload("sin", sin).unwrap();
    let bo = g.storage("o", (rows * d * 4) as u64).unwrap();
    let scratch = g
        .storage("partials", op.scratch_bytes(s, a.splits).max(4))
        .unwrap();
    let launches = op.record_split(g, s, [&bq, &bc, &bs, &bo], Some((&scratch, a.splits)));
    // more splits than 16-key tiles are clamped; one range needs no merge
    let used = a.splits.min(s.tokens.div_ceil(op.key_tile()));
    assert_eq!(launches.len(), if used > 1 { 2 } else { 1 });
    ops::run(g, &launches);
    g.download(&bo, rows * d).unwrap()
}

/// Runs `cases` through the kernel `ops_for(head_dim)` against [`coop_attention::cpu_f16`].
fn run_table(
    g: &Gpu,
    what: &str,
    cases: &[Case<Att>],
    ops_for: &dyn Fn(usize) -> CoopAttention,
    seed: u64,
) -> Vec<Outcome> {
    let mut rng = Rng::new(seed);
    run_cases(what, cases, |c| {
        let s = &c.shape.shape;
        let qkv = rng.vec(s.batch * s.tokens * 3 * s.heads * s.head_dim, 2.0);
        let (cos, sin) = tables(s);
        let got = coop_attention_op(g, &ops_for(s.head_dim), &c.shape, &qkv, &cos, &sin);
        let want = coop_attention::cpu_f16(s, &qkv, &cos, &sin);
        vec![out("o", got, want, c.tol)]
    })
}

#[test]
fn coop_attention_emulated_matches_cpu() {
    let g = common::gpu();
    let make = |hd: usize| {
        CoopAttention::emulated(&g, hd).unwrap_or_else(|e| panic!("emulated hd {hd}: {e:#}"))
    };
    run_table(&g, "coop_attention (emulated)", &cases(), &make, 31);
}

#[test]
fn coop_attention_emulated_rounding_is_visible() {
    // the f16 reference is not the f32 one: the comparison above is not vacuous, and the f16
    // kernel stays within the stated bound of the exact (f32) attention too
    let g = common::gpu();
    let mut rng = Rng::new(32);
    let a = att(1, 1, (6, 6), 2, 32, 1);
    let s = a.shape;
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
    let got = coop_attention_op(&g, &op, &a, &qkv, &cos, &sin);
    let within = Tol::abs(1e-2, "the f16 kernel against the exact f32 attention");
    check("emulated kernel vs f32 attention", &got, &exact, within);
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
    let mut table = cases();
    table.extend(device_cases());
    run_table(&g, "coop_attention", &table, &make, 31);
}
