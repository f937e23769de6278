//! Shapes shared by the op tests and `benches/kernels.rs` (which includes this module): the
//! ViT-B/16 @ 512² shapes the student runs, and the teacher / k-means shapes of one default
//! 8192-token chunk at K = 256, C = 2560 (Qwen3-VL's width).

use super::op::Tol;
use travpro::ops::rope;

/// Attention in f32: f32 rounding of a softmax-weighted sum of values of magnitude ≤ 2. The
/// absolute error stays near 1e-6; relative to the output's std (≈ 0.07 at 1029 tokens:
/// averaging over many keys shrinks the spread) it grows with the token count, so the bound is
/// on both.
pub const SOFTMAX_SUM: Tol = Tol::rel_abs(
    1e-4,
    1e-5,
    "f32 softmax-weighted sums of |v| ≤ 2: 1e-4 of the std and 1e-5 absolute",
);

/// f32 sums over 2560–3072 terms (the ViT-B MLP's down projection at k = 3072, the teacher
/// readout at C = 2560 over a whole 8192-token chunk) against an f64 reference: the f32 rounding
/// of a k-term sum grows as √k relative to the sum's spread (GEMM on lavapipe: 6.4e-6 at k = 768,
/// 1.1e-5 at k = 3072), so √(3072/1000) ≈ 1.75 × [`super::op::F32_SUM`]'s bound for ≲ 10³ terms,
/// rounded up.
pub const F32_LONG_SUM: Tol = Tol::rel(
    1.8e-5,
    "f32 sums over ≤ 3072 terms: √k growth, 1.75 × F32_SUM",
);

/// An f16 GEMM against the unrounded f32 reference: the f16 quantisation of x and w (about 2⁻¹¹
/// relative per factor), a few σ of its sum over k.
pub const F16_QUANTISATION: Tol = Tol::rel(
    5e-3,
    "f16 rounding of x and w against the unrounded reference",
);

/// An attention launch: the token layout and the number of key ranges.
#[derive(Clone, Copy, Debug)]
pub struct Att {
    pub shape: rope::Shape,
    pub splits: usize,
}

/// `batch` sequences of `prefix` CLS/register tokens and an `hp`×`wp` patch grid, `heads` heads
/// of `head_dim`, the key range in `splits` ranges.
pub const fn att(
    batch: usize,
    prefix: usize,
    (hp, wp): (usize, usize),
    heads: usize,
    head_dim: usize,
    splits: usize,
) -> Att {
    Att {
        shape: rope::Shape {
            batch,
            tokens: prefix + hp * wp,
            prefix,
            hp,
            wp,
            heads,
            head_dim,
        },
        splits,
    }
}

/// ViT-B/16 at 512²: CLS + 4 registers + 32×32 patches = 1029 tokens, 12 heads × 64.
pub const VITB_TOKENS: usize = 1029;

/// The ViT-B attention at `batch` with `splits` key ranges.
pub const fn vitb_attention(batch: usize, heads: usize, splits: usize) -> Att {
    att(batch, 5, (32, 32), heads, 64, splits)
}

/// The ViT-B/16 GEMMs per block: (name, n, k); m = 1029 · batch.
pub const VITB_GEMMS: [(&str, usize, usize); 4] = [
    ("qkv", 2304, 768),
    ("o_proj", 768, 768),
    ("mlp_up", 3072, 768),
    ("mlp_down", 768, 3072),
];

/// The teacher readout and the k-means assignment of one default chunk: (tokens, K, C).
pub const CHUNK_NKC: (usize, usize, usize) = (8192, 256, 2560);
