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

/// The demo model shipped in `weights/`: the mini pipeline's student (`examples/mini/run.sh`, a tiny
/// DINOv3 trained on the procedural mini dataset at 128 × 224; not the paper's model). It makes the
/// README's first command work on a fresh clone; `tools/make_demo.sh` reproduces it.
pub const DEMO_MODEL: &[u8] = include_bytes!("../weights/demo.safetensors");
