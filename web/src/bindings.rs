//! The wasm-bindgen layer (wasm32 only): [`create_engine`] and [`RawEngine`]'s methods return
//! promises; `web/js/travpro.js` wraps them into the documented `Engine` (argument checks, one
//! call at a time per engine, `free`, `ImageData`). Every failure is a rejected promise with an
//! `Error` whose message is the Rust error's chain.

use crate::Session;
use js_sys::{Array, Float32Array, Object, Promise, Reflect, Uint8ClampedArray};
use std::cell::RefCell;
use std::rc::Rc;
use travpro_core::gpu::Gpu;
use wasm_bindgen::prelude::*;
use wasm_bindgen_futures::future_to_promise;

fn js_error(e: anyhow::Error) -> JsValue {
    JsError::new(&format!("{e:#}")).into()
}

fn set(o: &Object, key: &str, v: impl Into<JsValue>) {
    // setting a plain data property on a fresh Object cannot fail
    let _ = Reflect::set(o, &JsValue::from_str(key), &v.into());
}

/// Opens the browser's WebGPU adapter and loads `model` (packed model bytes; none: the
/// embedded demo model) at `precision` ("f32", "f16", "auto").
#[wasm_bindgen(js_name = createEngine)]
pub async fn create_engine(
    model: Option<Vec<u8>>,
    precision: String,
) -> Result<RawEngine, JsValue> {
    let gpu = Gpu::new_web().await.map_err(js_error)?;
    let session = Session::new(gpu, model.as_deref(), &precision).map_err(js_error)?;
    Ok(RawEngine {
        session: Rc::new(RefCell::new(session)),
    })
}

#[wasm_bindgen]
pub struct RawEngine {
    session: Rc<RefCell<Session>>,
}

impl RawEngine {
    /// Runs `f` on the session in a promise; a second call while one is running is refused
    /// (travpro.js queues calls, so this is a guard, not the normal path).
    fn run<F, Fut>(&self, f: F) -> Promise
    where
        F: FnOnce(Rc<RefCell<Session>>) -> Fut + 'static,
        Fut: std::future::Future<Output = Result<JsValue, JsValue>> + 'static,
    {
        let session = self.session.clone();
        future_to_promise(async move {
            if session.try_borrow_mut().is_err() {
                return Err(js_error(anyhow::anyhow!(
                    "this Engine is busy: await the previous call first"
                )));
            }
            f(session).await
        })
    }
}

// the session is borrowed across the GPU's await on purpose: one call at a time per engine
// (travpro.js queues them; `run` refuses an overlapping one before it borrows)
#[allow(clippy::await_holding_refcell_ref)]
#[wasm_bindgen]
impl RawEngine {
    #[wasm_bindgen(getter)]
    pub fn adapter(&self) -> String {
        self.session.borrow().adapter().to_string()
    }

    #[wasm_bindgen(getter)]
    pub fn rows(&self) -> usize {
        self.session.borrow().grid().0
    }

    #[wasm_bindgen(getter)]
    pub fn cols(&self) -> usize {
        self.session.borrow().grid().1
    }

    /// Resolves to `{ rows, cols, preference: Float32Array, nonground: Float32Array }`.
    pub fn score(&self, rgba: Vec<u8>, width: u32, height: u32) -> Promise {
        self.run(move |s| async move {
            let mut s = s.borrow_mut();
            let maps = s.score(&rgba, width, height).await.map_err(js_error)?;
            let o = Object::new();
            set(&o, "rows", maps.grid_h as u32);
            set(&o, "cols", maps.grid_w as u32);
            set(&o, "preference", Float32Array::from(&maps.preference[..]));
            set(&o, "nonground", Float32Array::from(&maps.nonground[..]));
            Ok(o.into())
        })
    }

    /// Resolves to `{ width, height, data: Uint8ClampedArray }` (RGBA8, `ImageData`'s layout).
    pub fn overlay(&self, rgba: Vec<u8>, width: u32, height: u32, legend: bool) -> Promise {
        self.run(move |s| async move {
            let mut s = s.borrow_mut();
            let (px, w, h) = s
                .overlay(&rgba, width, height, legend)
                .await
                .map_err(js_error)?;
            let o = Object::new();
            set(&o, "width", w);
            set(&o, "height", h);
            set(&o, "data", Uint8ClampedArray::from(&px[..]));
            Ok(o.into())
        })
    }

    #[wasm_bindgen(js_name = setSite)]
    pub fn set_site(&self, bytes: Vec<u8>) -> Result<(), JsValue> {
        let mut s = self.session.try_borrow_mut().map_err(|_| {
            js_error(anyhow::anyhow!(
                "this Engine is busy: await the previous call first"
            ))
        })?;
        s.set_site(&bytes).map_err(js_error)
    }

    #[wasm_bindgen(js_name = clearSite)]
    pub fn clear_site(&self) -> Result<(), JsValue> {
        let mut s = self.session.try_borrow_mut().map_err(|_| {
            js_error(anyhow::anyhow!(
                "this Engine is busy: await the previous call first"
            ))
        })?;
        s.clear_site().map_err(js_error)
    }

    /// Every kernel this engine's device compiled: `[{ name, wgsl, entry, constants }]` (the
    /// browser test compiles each with its own device and reads Tint's messages).
    pub fn kernels(&self) -> Array {
        let s = self.session.borrow();
        s.engine()
            .student()
            .gpu()
            .compiled_kernels()
            .into_iter()
            .map(|k| {
                let o = Object::new();
                set(&o, "name", k.name);
                set(&o, "wgsl", k.wgsl);
                set(&o, "entry", k.entry);
                let c = Object::new();
                for (n, v) in k.constants {
                    set(&c, &n, v);
                }
                set(&o, "constants", c);
                JsValue::from(o)
            })
            .collect()
    }
}
