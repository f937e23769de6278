//! A counter-based hash that turns (tensor name, element index) into a reproducible number, so
//! large synthetic weights (the full-size parity test, benchmarks) need no files: the fixture
//! generator (`tools/make_fixtures.py`) computes the same values with numpy.
//!
//! `u(name, i) = (splitmix64(fnv1a64(name) ^ i·φ64) >> 40) / 2²⁴` ∈ [0, 1), exact in f32.

const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;

pub fn fnv1a64(s: &str) -> u64 {
    fnv1a64_bytes(s.as_bytes())
}

/// FNV-1a (64-bit) of raw bytes.
pub fn fnv1a64_bytes(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(GOLDEN);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Uniform in [0, 1) for element `i` of the tensor called `name`.
pub fn unit(name: &str, i: u64) -> f32 {
    let h = fnv1a64(name);
    (splitmix64(h ^ i.wrapping_mul(GOLDEN)) >> 40) as f32 / 16_777_216.0
}

/// `len` values uniform in [offset − scale, offset + scale).
pub fn tensor(name: &str, len: usize, scale: f32, offset: f32) -> Vec<f32> {
    let h = fnv1a64(name);
    (0..len as u64)
        .map(|i| {
            let u = (splitmix64(h ^ i.wrapping_mul(GOLDEN)) >> 40) as f32 / 16_777_216.0;
            (2.0 * u - 1.0) * scale + offset
        })
        .collect()
}

/// A small deterministic generator for tests (xorshift64*).
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(splitmix64(seed) | 1)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    /// Uniform in [-1, 1).
    pub fn uniform(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / 16_777_216.0) * 2.0 - 1.0
    }
    pub fn vec(&mut self, len: usize, scale: f32) -> Vec<f32> {
        (0..len).map(|_| self.uniform() * scale).collect()
    }
}

/// SplitMix64 (Steele, Lea & Flood 2014, the generator `java.util.SplittableRandom` uses): a
/// stream of 64-bit numbers from one 64-bit key, each `mix(key + i·φ64)`. `travpro pairs` derives
/// one stream per (seed, source, class pair) from a hash of their names, so what a class pair
/// draws depends on nothing else (relation order, threads, other class pairs).
#[derive(Clone, Debug)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(key: u64) -> SplitMix64 {
        SplitMix64(key)
    }

    pub fn next_u64(&mut self) -> u64 {
        let z = splitmix64(self.0);
        self.0 = self.0.wrapping_add(GOLDEN);
        z
    }

    /// Uniform in 0..n (n ≥ 1), unbiased: draws beyond the largest multiple of n are redrawn.
    pub fn below(&mut self, n: u64) -> u64 {
        assert!(n > 0, "below(0)");
        let zone = (u64::MAX / n) * n;
        loop {
            let x = self.next_u64();
            if x < zone {
                return x % n;
            }
        }
    }
}
