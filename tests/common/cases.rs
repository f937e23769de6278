//! Shapes shared by the op tests and `benches/kernels.rs` (which includes this module): the
//! ViT-B/16 @ 512² shapes the student runs, and the teacher / k-means shapes of one default
//! 8192-token chunk at K = 256, C = 2560 (Qwen3-VL's width).

use travpro::ops::rope;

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
