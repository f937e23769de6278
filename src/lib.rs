//! travpro: TravPro terrain-preference inference on any GPU through wgpu and WGSL compute shaders.
//!
//! Layers (arrows only downward; see ARCHITECTURE.md):
//! [`gpu`] → [`ops`] → [`model`] → [`pipeline`] → the `travpro` binary.

pub mod gpu;
pub mod ops;
pub mod seed;
