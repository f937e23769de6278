//! No code: see Cargo.toml. The library depends on this crate only to fix the features of shared
//! dependencies across `cargo build`, `cargo test` and maturin.
