//! travpro: TravPro terrain-preference inference on any GPU through wgpu and WGSL compute shaders.
//!
//! Layers (arrows only downward; see ARCHITECTURE.md):
//! [`gpu`] → [`ops`] → [`model`] → [`pipeline`] → the `travpro` binary and the C ABI (the
//! workspace member `capi/`, libtravpro.so).

pub mod gpu;
pub mod metrics;
pub mod model;
pub mod ops;
pub mod pipeline;
pub mod seed;
pub mod util;

pub use model::Maps;
pub use ops::frame::{Frame, PixelFormat};
pub use pipeline::engine::{Engine, EngineOptions, SiteId};

/// The untrained demo model shipped in `weights/` (its maps mean nothing; it makes the README's
/// first command work on a fresh clone).
pub const DEMO_MODEL: &[u8] = include_bytes!("../weights/demo.safetensors");
