//! travpro: TravPro terrain-preference inference on any GPU through wgpu and WGSL compute shaders.
//!
//! # Where to start
//!
//! - [`Engine`]: a camera's frames in, the student's maps out. It loads a packed model once
//!   (or the embedded [`DEMO_MODEL`]), takes borrowed 8-bit frames of any size, stride and channel
//!   order, and resizes and normalises them on the GPU in the same submit as the model; `push`/`flush`
//!   double-buffer a stream; sites (d′ = d + wᵀφ + b) switch without a reload.
//! - [`model::Student`]: the student itself on a [`gpu::Gpu`], for callers that bring normalised
//!   CHW tensors (`run`) or raw frames (`run_frames`) and want the maps and φ.
//! - [`model::Teacher`]: the prototype teacher's readout d̂ over a [`model::Bank`], chunk by chunk.
//! - [`pipeline::command`]: each CLI command as a function over a plain option struct (what the
//!   `travpro` binary calls).
//!
//! ```no_run
//! // needs a GPU adapter (lavapipe is enough), hence `no_run` here; tests/engine.rs runs the same
//! use travpro::{Engine, EngineOptions, Frame, PixelFormat};
//! # fn main() -> anyhow::Result<()> {
//! let mut engine = Engine::from_file(None, EngineOptions::default())?; // None: the demo model
//! let (w, h) = (640u32, 480u32);
//! let pixels = vec![128u8; (w * h * 3) as usize];
//! let frame = Frame { pixels: &pixels, width: w, height: h, stride: w * 3, format: PixelFormat::Rgb8 };
//! let maps = engine.infer(&frame)?;
//! assert_eq!(maps.preference.len(), maps.grid_h * maps.grid_w);
//! # Ok(())
//! # }
//! ```
//!
//! The demo model's bytes parse without a GPU:
//!
//! ```
//! let w = travpro::model::StudentWeights::parse_packed(travpro::DEMO_MODEL, "demo").unwrap();
//! assert_eq!((w.config.heads.grid_h, w.config.heads.grid_w), (8, 14));
//! ```
//!
//! Layers (arrows only downward; see ARCHITECTURE.md):
//! [`gpu`] → [`ops`] → [`model`] → [`pipeline`] → the `travpro` binary and the C ABI (the
//! workspace member `capi/`, libtravpro.so). The user guide is the mdBook in `docs/`.

pub mod metrics;
pub mod pipeline;

// the layers that run on any GPU (and in a browser) are the crate travpro-core; their paths
// stay travpro::gpu, travpro::ops, travpro::model, …
pub use travpro_core::{gpu, model, ops, overlay, seed, util, DEMO_MODEL};

pub use model::Maps;
pub use ops::frame::{Frame, PixelFormat};
pub use pipeline::engine::{Engine, EngineExt, EngineOptions, SiteId};
