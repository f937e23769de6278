//! travpro-core: what runs on any GPU, native or in a browser (WebGPU): the GPU context, the
//! ops and their WGSL kernels, the model graph (student, teacher, bank, sites), the Engine's
//! frame path and the overlay renderer. No files needed (models and sites load from bytes), no
//! threads it cannot start, no C code; read-back is one async function at the bottom
//! ([`gpu::Gpu::read_mapped_async`]) that native callers block on.
//!
//! Layers (arrows only downward; see ARCHITECTURE.md): [`gpu`] → [`ops`] → [`model`] →
//! [`engine`] / [`overlay`]. The `travpro` crate (pipeline, CLI, studio), `capi/`, `python/`
//! and `web/` build on it.

pub mod engine;
pub mod gpu;
pub mod model;
pub mod ops;
pub mod overlay;
pub mod seed;
pub mod util;

pub use engine::{Engine, EngineOptions, SiteId};
pub use model::Maps;
pub use ops::frame::{Frame, PixelFormat};

/// The demo model shipped in `weights/`: the mini pipeline's student (`examples/mini/run.sh`, a tiny
/// DINOv3 trained on the procedural mini dataset at 128 × 224; not the paper's model). It makes the
/// guide's first commands work on a fresh clone; `tools/make_demo.sh` made it (2026-12-22).
pub const DEMO_MODEL: &[u8] = include_bytes!("../../weights/demo.safetensors");
