//! The fused RoPE + flash-attention kernel against its CPU reference (`rope::cpu` on q and k of
//! the patch tokens, then `attention::cpu`) on random inputs: head dims with vec4 loads (24, 48,
//! 64, 80) and the scalar fallback (20, 36), 0/1/4/5 prefix tokens, non-square patch grids,
//! batch 1 and 3, token counts around the 32-key tile and the 64-query workgroup, and the
//! ViT-B/16 length (1029 tokens: more than 16 key tiles, where an earlier kernel with scalar
//! private arrays was miscompiled by lavapipe).

mod common;

use common::cases::{att, vitb_attention, Att};
use common::op::{case, out, run_cases, Case, Tol};
use travpro::gpu::Gpu;
use travpro::ops::{self, attention, rope};
use travpro::seed::Rng;

/// f32 rounding of a softmax-weighted sum of values of magnitude ≤ 2 (shared with the bench).
const SOFTMAX_SUM: Tol = common::cases::SOFTMAX_SUM;

/// The case table: head dims with vec4 loads (24, 48, 64, 80) and the scalar fallback (20, 36),
/// 0/1/4/5 prefix tokens, non-square grids, batch 1 and 3, token counts around the 32-key tile
/// and the 64-query workgroup, no patches at all, split key ranges, and the ViT-B/16 length.
fn cases() -> Vec<Case<Att>> {
    let t = SOFTMAX_SUM;
    vec![
        case(
            "32 tokens: exactly one key tile",
            att(1, 0, (4, 8), 2, 24, 1),
            t,
        ),
        case("33: one key past a tile", att(3, 1, (4, 8), 2, 48, 1), t),
        case("31", att(1, 4, (3, 9), 1, 64, 1), t),
        case(
            "65: one query past a workgroup",
            att(3, 5, (6, 10), 2, 80, 1),
            t,
        ),
        case("64: exactly one workgroup", att(1, 1, (9, 7), 3, 64, 1), t),
        case("63, scalar fallback", att(3, 0, (7, 9), 1, 20, 1), t),
        case("64, scalar fallback", att(1, 4, (5, 12), 2, 36, 1), t),
        case("7, scalar fallback", att(3, 1, (2, 3), 2, 36, 1), t),
        case("93", att(1, 5, (8, 11), 2, 48, 1), t),
        case("5: a single patch", att(3, 4, (1, 1), 1, 24, 1), t),
        case("97", att(1, 1, (12, 8), 1, 20, 1), t),
        // prefix = tokens: nothing rotated, the kernel is plain softmax attention
        case("no patches, 37 tokens", att(2, 37, (0, 0), 2, 48, 1), t),
        case("no patches, 130 tokens", att(1, 130, (0, 0), 3, 64, 1), t),
        case("no patches, 5 tokens", att(3, 5, (0, 0), 1, 24, 1), t),
        case("no patches, 1 token", att(1, 1, (0, 0), 1, 64, 1), t),
        // the ViT-B/16 length: more than 16 key tiles, where an earlier kernel with scalar
        // private arrays was miscompiled by lavapipe
        case("ViT-B 1029 tokens, 12 heads", vitb_attention(1, 12, 1), t),
        // flash-decoding: the key tiles split over workgroups, partial (m, l, acc) merged after
        case(
            "68 tokens (3 tiles), 2 ranges",
            att(1, 5, (7, 9), 2, 64, 2),
            t,
        ),
        case(
            "68 tokens, one tile per range",
            att(1, 5, (7, 9), 2, 64, 3),
            t,
        ),
        case(
            "68 tokens, 40 ranges: clamped",
            att(1, 5, (7, 9), 2, 64, 40),
            t,
        ),
        case(
            "batch 3, hd 24, 66 tokens, 2 ranges",
            att(3, 1, (5, 13), 3, 24, 2),
            t,
        ),
        case(
            "scalar loads, 103 tokens, 3 ranges",
            att(2, 4, (9, 11), 2, 20, 3),
            t,
        ),
        case(
            "no prefix, 100 tokens, 4 ranges",
            att(1, 0, (10, 10), 1, 48, 4),
            t,
        ),
        case(
            "ViT-B length, 3 heads, 3 ranges",
            vitb_attention(1, 3, 3),
            t,
        ),
        case(
            "ViT-B length, 2 heads, 8 ranges",
            vitb_attention(1, 2, 8),
            t,
        ),
    ]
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

/// The op under test, the one place that calls it: `qkv` [B·N, 3·D] → [B·N, D] with the key
/// range in `splits` ranges (partials, then the merge launch).
fn attention_op(g: &Gpu, a: &Att, qkv: &[f32], cos: &[f32], sin: &[f32]) -> Vec<f32> {
    let s = &a.shape;
    let att = attention::Attention::new(g, s.head_dim).unwrap();
    assert_eq!(att.vec4_loads(), s.head_dim.is_multiple_of(8));
    let rows = s.batch * s.tokens;
    let d = s.heads * s.head_dim;
    let bq = g.upload("qkv", qkv).unwrap();
    let bc = g.upload("cos", cos).unwrap();
    let bs = g.upload("sin", sin).unwrap();
    let bo = g.storage("o", (rows * d * 4) as u64).unwrap();
    let scratch = g
        .storage("partials", att.scratch_bytes(s, a.splits).max(4))
        .unwrap();
    let launches = att.record_split(g, s, [&bq, &bc, &bs, &bo], Some((&scratch, a.splits)));
    ops::run(g, &launches);
    g.download(&bo, rows * d).unwrap()
}

/// The reference: `rope::cpu` on q and k of the patch tokens, then `attention::cpu`.
fn reference(s: &rope::Shape, qkv: &[f32], cos: &[f32], sin: &[f32]) -> Vec<f32> {
    let mut rotated = qkv.to_vec();
    rope::cpu(s, cos, sin, &mut rotated);
    attention::cpu(&rotated, s.batch, s.tokens, s.heads, s.head_dim)
}

#[test]
fn fused_rope_attention_case_table() {
    let g = common::gpu();
    let mut rng = Rng::new(11);
    run_cases("attention", &cases(), |c| {
        let s = &c.shape.shape;
        // inputs uniform in [-2, 2)
        let qkv = rng.vec(s.batch * s.tokens * 3 * s.heads * s.head_dim, 2.0);
        let (cos, sin) = tables(s);
        let got = attention_op(&g, &c.shape, &qkv, &cos, &sin);
        vec![out("o", got, reference(s, &qkv, &cos, &sin), c.tol)]
    });
}

fn shape(
    batch: usize,
    prefix: usize,
    hp: usize,
    wp: usize,
    heads: usize,
    hd: usize,
) -> rope::Shape {
    att(batch, prefix, (hp, wp), heads, hd, 1).shape
}

#[test]
fn rope_changes_the_output() {
    // the same q, k, v with and without the patch rotation differ: RoPE is really applied
    let g = common::gpu();
    let mut rng = Rng::new(14);
    let with = att(1, 1, (3, 4), 1, 24, 1);
    let without = att(1, with.shape.tokens, (0, 0), 1, 24, 1);
    let qkv = rng.vec(with.shape.tokens * 3 * 24, 2.0);
    let (cos, sin) = rope::tables(3, 4, 24, 100.0);
    let a = attention_op(&g, &with, &qkv, &cos, &sin);
    let b = attention_op(&g, &without, &qkv, &cos, &sin);
    let diff = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(diff > 1e-3, "rope had no effect: {diff}");
}

#[test]
fn head_dim_must_be_a_multiple_of_four() {
    let g = common::gpu();
    for hd in [0, 18, 22, 516] {
        assert!(attention::Attention::new(&g, hd).is_err(), "hd {hd}");
    }
}

#[test]
fn split_counts() {
    // the split chosen for the ViT-B shapes: batch 1 splits, batch 8 already fills the GPU
    let g = common::gpu();
    let att = attention::Attention::new(&g, 64).unwrap();
    let one = att.splits_for(&vitb_attention(1, 12, 1).shape);
    let eight = att.splits_for(&vitb_attention(8, 12, 1).shape);
    assert!(one > 1 && one <= attention::max_splits(), "{one}");
    assert_eq!(eight, 1);
    assert_eq!(
        att.splits_for(&shape(1, 1, 2, 2, 1, 64)),
        1,
        "one tile: no split"
    );
}
