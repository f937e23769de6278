//! The fused RoPE + flash-attention kernel against its CPU reference (`rope::cpu` on q and k of
//! the patch tokens, then `attention::cpu`) on random inputs: head dims with vec4 loads (24, 48,
//! 64, 80) and the scalar fallback (20, 36), 0/1/4/5 prefix tokens, non-square patch grids,
//! batch 1 and 3, token counts around the 32-key tile and the 64-query workgroup, and the
//! ViT-B/16 length (1029 tokens: more than 16 key tiles, where an earlier kernel with scalar
//! private arrays was miscompiled by lavapipe).

mod common;

use travpro::gpu::Gpu;
use travpro::ops::{self, attention, rope};
use travpro::seed::Rng;

/// Runs the fused kernel and the reference; returns (max error on the reference's scale, max
/// absolute error). Inputs are uniform in [-2, 2); averaging over many keys shrinks the output's
/// spread (std ≈ 0.07 at 1029 tokens), so the bound is on both: [`ok`].
fn check(g: &Gpu, rng: &mut Rng, s: rope::Shape) -> (f64, f64) {
    check_split(g, rng, s, 1)
}

/// As [`check`], with the key range split into `splits` (partials, then the merge launch).
fn check_split(g: &Gpu, rng: &mut Rng, s: rope::Shape, splits: usize) -> (f64, f64) {
    let att = attention::Attention::new(g, s.head_dim).unwrap();
    assert_eq!(att.vec4_loads(), s.head_dim.is_multiple_of(8));
    let d = s.heads * s.head_dim;
    let rows = s.batch * s.tokens;
    let qkv = rng.vec(rows * 3 * d, 2.0);
    let (cos, sin) = rope::tables(s.hp, s.wp, s.head_dim, 100.0);
    // a non-empty table even without patches (the kernel never reads it then)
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
        .storage("partials", att.scratch_bytes(&s, splits).max(4))
        .unwrap();
    ops::run(
        g,
        &att.record_split(g, &s, [&bq, &bc, &bs, &bo], Some((&scratch, splits))),
    );
    let got = g.download(&bo, rows * d).unwrap();
    let mut rotated = qkv.clone();
    rope::cpu(&s, &cos, &sin, &mut rotated);
    let want = attention::cpu(&rotated, s.batch, s.tokens, s.heads, s.head_dim);
    let abs = got
        .iter()
        .zip(&want)
        .map(|(&a, &b)| (a as f64 - b as f64).abs())
        .fold(0.0, f64::max);
    (common::rel_err(&got, &want), abs)
}

/// f32 rounding of a softmax-weighted sum of values of magnitude ≤ 2: the absolute error stays
/// near 1e-6; relative to the output's std it grows with the token count.
fn ok((rel, abs): (f64, f64)) -> bool {
    rel < 1e-4 && abs < 1e-5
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

#[test]
fn fused_rope_attention_head_dims_prefixes_grids() {
    let g = common::gpu();
    let mut rng = Rng::new(11);
    // (batch, prefix, hp, wp, heads, head_dim): tokens 31, 32, 33, 63, 64, 65, 97 and small ones
    let cases = [
        (1, 0, 4, 8, 2, 24),  // 32: exactly one key tile
        (3, 1, 4, 8, 2, 48),  // 33: one key past a tile
        (1, 4, 3, 9, 1, 64),  // 31
        (3, 5, 6, 10, 2, 80), // 65: one query past a workgroup
        (1, 1, 9, 7, 3, 64),  // 64: exactly one workgroup
        (3, 0, 7, 9, 1, 20),  // 63, scalar fallback
        (1, 4, 5, 12, 2, 36), // 64, scalar fallback
        (3, 1, 2, 3, 2, 36),  // 7, scalar fallback
        (1, 5, 8, 11, 2, 48), // 93
        (3, 4, 1, 1, 1, 24),  // 5: a single patch
        (1, 1, 12, 8, 1, 20), // 97
    ];
    for (batch, prefix, hp, wp, heads, hd) in cases {
        let s = shape(batch, prefix, hp, wp, heads, hd);
        let (e, abs) = check(&g, &mut rng, s);
        eprintln!(
            "hd {hd} b {batch} prefix {prefix} grid {hp}x{wp} n {}: rel {e:.2e} abs {abs:.2e}",
            s.tokens
        );
        assert!(
            ok((e, abs)),
            "hd {hd} prefix {prefix} grid {hp}x{wp}: {e} {abs}"
        );
    }
}

#[test]
fn attention_without_patches_is_plain_attention() {
    // prefix = tokens: nothing rotated, the kernel is plain softmax attention
    let g = common::gpu();
    let mut rng = Rng::new(12);
    for (batch, tokens, heads, hd) in [
        (2, 37, 2, 48),
        (1, 130, 3, 64),
        (3, 5, 1, 24),
        (1, 1, 1, 64),
    ] {
        let s = shape(batch, tokens, 0, 0, heads, hd);
        let (e, abs) = check(&g, &mut rng, s);
        eprintln!("no rope hd {hd} n {tokens}: rel {e:.2e} abs {abs:.2e}");
        assert!(ok((e, abs)), "hd {hd} n {tokens}: {e} {abs}");
    }
}

#[test]
fn fused_rope_attention_vitb_length() {
    // ViT-B/16 at 512²: CLS + 4 registers + 32×32 patches = 1029 tokens, 12 heads × 64
    let g = common::gpu();
    let mut rng = Rng::new(13);
    let s = shape(1, 5, 32, 32, 12, 64);
    let (e, abs) = check(&g, &mut rng, s);
    eprintln!("vitb 1029 tokens 12 heads: rel {e:.2e} abs {abs:.2e}");
    assert!(ok((e, abs)), "1029 tokens: {e} {abs}");
}

#[test]
fn rope_changes_the_output() {
    // the same q, k, v with and without the patch rotation differ: RoPE is really applied
    let g = common::gpu();
    let mut rng = Rng::new(14);
    let (hd, heads) = (24, 1);
    let with = shape(1, 1, 3, 4, heads, hd);
    let without = shape(1, with.tokens, 0, 0, heads, hd);
    let d = heads * hd;
    let qkv = rng.vec(with.tokens * 3 * d, 2.0);
    let (cos, sin) = rope::tables(3, 4, hd, 100.0);
    let att = attention::Attention::new(&g, hd).unwrap();
    let bq = g.upload("qkv", &qkv).unwrap();
    let bc = g.upload("cos", &cos).unwrap();
    let bs = g.upload("sin", &sin).unwrap();
    let run = |s: &rope::Shape| {
        let bo = g.storage("o", (s.tokens * d * 4) as u64).unwrap();
        ops::run(&g, &[att.record(&g, s, &bq, &bc, &bs, &bo)]);
        g.download(&bo, s.tokens * d).unwrap()
    };
    let (a, b) = (run(&with), run(&without));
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
fn split_key_ranges_are_merged_exactly() {
    // flash-decoding: the key tiles split over workgroups, partial (m, l, acc) merged after
    let g = common::gpu();
    let mut rng = Rng::new(15);
    for (s, splits) in [
        (shape(1, 5, 7, 9, 2, 64), 2),   // 68 tokens: 3 tiles
        (shape(1, 5, 7, 9, 2, 64), 3),   // one tile per split
        (shape(1, 5, 7, 9, 2, 64), 40),  // more splits than tiles: clamped
        (shape(3, 1, 5, 13, 3, 24), 2),  // batch 3, head dim 24 (vec4 loads), 66 tokens
        (shape(2, 4, 9, 11, 2, 20), 3),  // scalar loads
        (shape(1, 0, 10, 10, 1, 48), 4), // no prefix, 100 tokens: 4 tiles
        (shape(1, 5, 32, 32, 3, 64), 3), // the ViT-B length, 33 tiles in 3 ranges
        (shape(1, 5, 32, 32, 2, 64), 8),
    ] {
        let (e, abs) = check_split(&g, &mut rng, s, splits);
        eprintln!(
            "tokens {} hd {} splits {splits}: rel {e:.2e} abs {abs:.2e}",
            s.tokens, s.head_dim
        );
        assert!(ok((e, abs)), "{s:?} splits {splits}: {e} {abs}");
    }
    // the split chosen for the ViT-B shapes: batch 1 splits, batch 8 already fills the GPU
    let att = attention::Attention::new(&g, 64).unwrap();
    let one = att.splits_for(&shape(1, 5, 32, 32, 12, 64));
    let eight = att.splits_for(&shape(8, 5, 32, 32, 12, 64));
    assert!(one > 1 && one <= attention::max_splits(), "{one}");
    assert_eq!(eight, 1);
    assert_eq!(
        att.splits_for(&shape(1, 1, 2, 2, 1, 64)),
        1,
        "one tile: no split"
    );
}
