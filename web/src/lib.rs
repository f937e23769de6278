//! travpro in the browser: [`Session`] is the web Engine's logic over travpro-core (models and
//! sites from bytes, RGBA frames as `ImageData` holds them, the overlay as RGBA), plain Rust that
//! also runs natively (tests/web_session.rs holds it to the CLI); `bindings` (wasm32 only) is
//! the thin wasm-bindgen layer `web/js/travpro.js` wraps into the JS API.

#[cfg(target_arch = "wasm32")]
mod bindings;
mod session;

pub use session::{check_rgba, Session};
