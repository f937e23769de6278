//! The native part of the `travpro` Python package (`travpro._travpro`): the library's
//! [`travpro::Engine`], [`travpro::model::Teacher`] and [`travpro::metrics`] over numpy arrays.
//!
//! Arrays are checked here (dtype, shape) and a wrong one raises `ValueError` before any GPU
//! work; engine errors raise `travpro.TravproError` with the engine's message. The GIL is released
//! while the GPU works (`Python::detach`), so threads with one Engine each run concurrently; an
//! Engine used from two threads serialises on its lock.

use numpy::ndarray::{ArrayD, IxDyn};
use numpy::{
    dtype, IntoPyArray, PyArrayDescrMethods, PyArrayDyn, PyArrayMethods, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyBytes, PyList};
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Mutex;
use travpro::model::{Bank, Maps, PrecisionChoice};
use travpro::ops::frame::{Frame, PixelFormat, MAX_SIDE};
use travpro::{Engine as RsEngine, EngineOptions};

mod bev;

pyo3::create_exception!(
    travpro,
    TravproError,
    PyRuntimeError,
    "An error from the travpro engine (model or site file, GPU); the message is the engine's."
);

pyo3::create_exception!(
    travpro,
    DeviceLostError,
    TravproError,
    "The GPU device is lost (driver reset, GPU removed): this Engine fails from now on and must be \
     rebuilt, or the process restarted; told apart from a bad frame or file."
);

/// `DeviceLostError` when `e` wraps [`travpro::gpu::DeviceLost`] (as the C API's
/// `TRAVPRO_ERR_DEVICE_LOST`), else `TravproError`; the message is the engine's.
fn engine_err(e: anyhow::Error) -> PyErr {
    let msg = format!("{e:#}");
    if travpro::gpu::is_device_lost(&e) {
        DeviceLostError::new_err(msg)
    } else {
        TravproError::new_err(msg)
    }
}

fn poisoned<T>(_: T) -> PyErr {
    TravproError::new_err("the engine's lock is poisoned (a panic in an earlier call)")
}

/// The array behind `obj`, or a TypeError naming `what`.
fn untyped<'a, 'py>(
    obj: &'a Bound<'py, PyAny>,
    what: &str,
) -> PyResult<&'a Bound<'py, PyUntypedArray>> {
    obj.cast::<PyUntypedArray>().map_err(|_| {
        PyTypeError::new_err(format!(
            "{what} must be a numpy.ndarray, not {}",
            obj.get_type()
                .name()
                .map(|n| n.to_string())
                .unwrap_or_else(|_| "?".into())
        ))
    })
}

fn dtype_name(a: &Bound<'_, PyUntypedArray>) -> String {
    a.dtype().to_string()
}

fn shape_str(shape: &[usize]) -> String {
    format!(
        "[{}]",
        shape
            .iter()
            .map(|s| s.to_string())
            .collect::<Vec<_>>()
            .join(", ")
    )
}

/// A frame's pixels: borrowed from the array when its rows are packed pixels (any row stride),
/// else a packed copy.
struct FrameData<'py> {
    /// keeps the array borrowed (read-only) while `ptr` is in use
    _guard: numpy::PyReadonlyArrayDyn<'py, u8>,
    copy: Option<Vec<u8>>,
    ptr: *const u8,
    len: usize,
    width: u32,
    height: u32,
    stride: u32,
    format: PixelFormat,
}

// SAFETY: without the GIL only `ptr`, `len` and `copy` are read (`FrameData::frame`); `ptr`
// points into the array that `_guard` keeps alive and borrowed read-only (or into `copy`). The
// guard itself is only touched (dropped) with the GIL held, after `Python::detach` returns.
unsafe impl Send for FrameData<'_> {}
unsafe impl Sync for FrameData<'_> {}

impl FrameData<'_> {
    fn frame(&self) -> Frame<'_> {
        let pixels = match &self.copy {
            Some(c) => &c[..],
            // SAFETY: `len` bytes at `ptr` lie in the borrowed array (checked in `frame_data`)
            None => unsafe { std::slice::from_raw_parts(self.ptr, self.len) },
        };
        Frame {
            pixels,
            width: self.width,
            height: self.height,
            stride: self.stride,
            format: self.format,
        }
    }
}

/// A frame's channel order, as the `order` argument names it. The Engine unpacks RGB8, BGR8 and
/// RGBA8 on the GPU; BGRA8 and mono8 (ROS `sensor_msgs/Image` encodings) have no GPU format and
/// are expanded here on the CPU, to BGR8 (alpha dropped) and to RGB8 (gray repeated, as
/// `travpro score` reads a mono8 bag image), so their maps equal the CLI's for the same pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Order {
    Rgb,
    Bgr,
    Rgba,
    Bgra,
    Mono,
}

impl Order {
    const NAMES: &'static str = "\"rgb\", \"bgr\", \"rgba\", \"bgra\" or \"mono\"";

    fn parse(order: &str) -> PyResult<Order> {
        match order.to_ascii_lowercase().as_str() {
            "rgb" => Ok(Order::Rgb),
            "bgr" => Ok(Order::Bgr),
            "rgba" => Ok(Order::Rgba),
            "bgra" => Ok(Order::Bgra),
            "mono" => Ok(Order::Mono),
            _ => Err(PyValueError::new_err(format!(
                "order must be {}, not {order:?}",
                Order::NAMES
            ))),
        }
    }

    fn name(self) -> &'static str {
        match self {
            Order::Rgb => "rgb",
            Order::Bgr => "bgr",
            Order::Rgba => "rgba",
            Order::Bgra => "bgra",
            Order::Mono => "mono",
        }
    }

    /// Channels per pixel in the array.
    fn channels(self) -> usize {
        match self {
            Order::Rgb | Order::Bgr => 3,
            Order::Rgba | Order::Bgra => 4,
            Order::Mono => 1,
        }
    }

    /// The GPU's format of the pixels handed to the Engine.
    fn format(self) -> PixelFormat {
        match self {
            Order::Rgb | Order::Mono => PixelFormat::Rgb8,
            Order::Bgr | Order::Bgra => PixelFormat::Bgr8,
            Order::Rgba => PixelFormat::Rgba8,
        }
    }

    /// The 3 bytes [`Order::format`] takes for one pixel of the array, for the CPU expansion.
    fn expand(self, p: &[u8]) -> [u8; 3] {
        match self {
            Order::Mono => [p[0]; 3],
            _ => [p[0], p[1], p[2]],
        }
    }

    fn on_gpu(self) -> bool {
        !matches!(self, Order::Bgra | Order::Mono)
    }
}

/// Checks a frame array ([H, W, 3|4] uint8, channels matching `order`; [H, W] or [H, W, 1] for
/// mono) and makes its pixels available without the GIL.
fn frame_data<'py>(obj: &Bound<'py, PyAny>, order: Order, what: &str) -> PyResult<FrameData<'py>> {
    let py = obj.py();
    let a = untyped(obj, what)?;
    if !a.dtype().is_equiv_to(&dtype::<u8>(py)) {
        return Err(PyValueError::new_err(format!(
            "{what} must be uint8, not {}",
            dtype_name(a)
        )));
    }
    let shape = a.shape().to_vec();
    let ch = order.channels();
    let shape_ok = match (order, shape.len()) {
        (Order::Mono, 2) => true,
        (_, 3) => shape[2] == ch,
        _ => false,
    };
    if !shape_ok {
        let want = match order {
            Order::Mono => "[H, W] or [H, W, 1]".to_string(),
            _ => format!("[H, W, {ch}]"),
        };
        return Err(PyValueError::new_err(format!(
            "{what} must have shape {want} for order {:?}, not {}",
            order.name(),
            shape_str(&shape)
        )));
    }
    let (h, w) = (shape[0], shape[1]);
    if h == 0 || w == 0 || h > MAX_SIDE as usize || w > MAX_SIDE as usize {
        return Err(PyValueError::new_err(format!(
            "{what} is {w}×{h} pixels: 1 to {MAX_SIDE} a side"
        )));
    }
    let arr = obj.cast::<PyArrayDyn<u8>>()?.clone();
    let ro = arr.readonly();
    let strides = a.strides().to_vec();
    let row = w * ch;
    let pixel_stride = if shape.len() == 3 { strides[2] } else { 1 };
    let packed_rows = pixel_stride == 1 && strides[1] == ch as isize;
    let row_stride = if h == 1 { row as isize } else { strides[0] };
    let direct = order.on_gpu()
        && packed_rows
        && row_stride >= row as isize
        && row_stride <= u32::MAX as isize;
    let format = order.format();
    let (copy, ptr, len, stride) = if direct {
        let len = (h - 1) * row_stride as usize + row;
        (None, ro.data() as *const u8, len, row_stride as u32)
    } else {
        // any other layout (column steps, reversed axes, Fortran order) or a CPU-expanded
        // order: a packed copy in the GPU's format
        let view = ro.as_array();
        let c_order = view.as_standard_layout();
        let src = c_order.as_slice().expect("standard layout is contiguous");
        let v: Vec<u8> = if order.on_gpu() {
            src.to_vec()
        } else {
            src.chunks_exact(ch).flat_map(|p| order.expand(p)).collect()
        };
        let out_row = w * format.bytes_per_pixel();
        let p = v.as_ptr();
        (Some(v), p, h * out_row, out_row as u32)
    };
    Ok(FrameData {
        _guard: ro,
        copy,
        ptr,
        len,
        width: w as u32,
        height: h as u32,
        stride,
        format,
    })
}

fn grid_array<'py>(py: Python<'py>, shape: &[usize], v: Vec<f32>) -> PyResult<Bound<'py, PyAny>> {
    let a = ArrayD::from_shape_vec(IxDyn(shape), v)
        .map_err(|e| TravproError::new_err(format!("maps of the wrong size: {e}")))?;
    Ok(a.into_pyarray(py).into_any())
}

type MapPair<'py> = (Bound<'py, PyAny>, Bound<'py, PyAny>);

fn maps_out<'py>(py: Python<'py>, m: Maps) -> PyResult<MapPair<'py>> {
    let g = [m.grid_h, m.grid_w];
    Ok((
        grid_array(py, &g, m.nonground)?,
        grid_array(py, &g, m.preference)?,
    ))
}

struct Inner {
    engine: RsEngine,
    /// site file → (its stamp when read, id), so switching back and forth does not load a file
    /// twice, while a file rewritten in place (a studio re-fit) is read again
    sites: HashMap<PathBuf, (FileStamp, usize)>,
}

/// A file's modification time and size: what tells a rewritten site file from the one cached.
type FileStamp = (std::time::SystemTime, u64);

fn file_stamp(p: &std::path::Path) -> Option<FileStamp> {
    let m = std::fs::metadata(p).ok()?;
    Some((m.modified().ok()?, m.len()))
}

/// A model on the GPU: camera frames in, maps out.
///
/// Engine(model=None, site=None, precision="f32", gpu=None)
///
/// model: a packed model file (`travpro convert`), or None for the embedded demo model
/// (the mini pipeline's student, trained on procedural terrain; not the paper's model).
/// site: a site adapter file (d′ = d + wᵀφ + b), or None.
/// precision: "f32" (what `travpro score` computes), "f16" (needs SHADER_F16) or "auto".
/// gpu: the adapter index `travpro info` prints, or None for the environment's choice
/// (WGPU_BACKEND, WGPU_ADAPTER_NAME).
///
/// Frames are numpy uint8 arrays [H, W, 3] ("rgb", "bgr"), [H, W, 4] ("rgba", "bgra"; alpha
/// ignored) or [H, W] / [H, W, 1] ("mono"), of any size (resized on the GPU) and any strides
/// (a ROS image's `step`); "bgra" and "mono" are expanded on the CPU first (see `Order`). Maps
/// are float32 [grid_h, grid_w]. The GIL is released while the GPU works; one Engine serves one
/// call at a time.
#[pyclass(frozen, module = "travpro")]
struct Engine {
    inner: Mutex<Inner>,
    grid: (usize, usize),
    input_size: (u32, u32),
    adapter: String,
}

fn activate(inner: &mut Inner, path: Option<PathBuf>) -> anyhow::Result<()> {
    let id = match path {
        None => None,
        Some(p) => {
            // no stamp (no such file): load_site reports it with the engine's message
            let stamp = file_stamp(&p);
            Some(match (inner.sites.get(&p), stamp) {
                (Some(&(cached, id)), Some(now)) if cached == now => id,
                _ => {
                    let id = inner.engine.load_site(&p)?;
                    if let Some(now) = stamp {
                        inner.sites.insert(p, (now, id));
                    }
                    id
                }
            })
        }
    };
    inner.engine.set_site(id)
}

impl Engine {
    fn lock(&self) -> PyResult<std::sync::MutexGuard<'_, Inner>> {
        self.inner.lock().map_err(poisoned)
    }

    /// Scores frames synchronously without the GIL.
    fn run(&self, py: Python<'_>, frames: &[FrameData], features: bool) -> PyResult<Vec<Maps>> {
        py.detach(|| {
            let fs: Vec<Frame> = frames.iter().map(FrameData::frame).collect();
            let mut inner = self.inner.lock().map_err(poisoned)?;
            inner
                .engine
                .infer_batch_with(&fs, features)
                .map_err(engine_err)
        })
    }
}

#[pymethods]
impl Engine {
    #[new]
    #[pyo3(signature = (model=None, site=None, precision="f32", gpu=None))]
    fn new(
        py: Python<'_>,
        model: Option<PathBuf>,
        site: Option<PathBuf>,
        precision: &str,
        gpu: Option<usize>,
    ) -> PyResult<Engine> {
        let precision = PrecisionChoice::parse(precision)
            .map_err(|e| PyValueError::new_err(format!("precision: {e:#}")))?;
        let options = EngineOptions {
            precision,
            gpu,
            ..EngineOptions::default()
        };
        let inner = py.detach(|| -> anyhow::Result<Inner> {
            let engine = RsEngine::from_file(model.as_deref(), options)?;
            let mut inner = Inner {
                engine,
                sites: HashMap::new(),
            };
            activate(&mut inner, site)?;
            Ok(inner)
        });
        let inner = inner.map_err(engine_err)?;
        let grid = inner.engine.grid();
        let input_size = inner.engine.input_size();
        let adapter = inner.engine.student().gpu().info.name.clone();
        Ok(Engine {
            inner: Mutex::new(inner),
            grid,
            input_size,
            adapter,
        })
    }

    /// The output grid (grid_h, grid_w).
    #[getter]
    fn grid(&self) -> (usize, usize) {
        self.grid
    }

    /// The model's input size (width, height); frames of another size are resized on the GPU.
    #[getter]
    fn input_size(&self) -> (u32, u32) {
        self.input_size
    }

    /// The GPU adapter's name.
    #[getter]
    fn adapter(&self) -> String {
        self.adapter.clone()
    }

    /// infer(frame, order="rgb") -> (pi, d)
    ///
    /// Scores one frame: pi (non-ground probability) and d (preference; d′ with a site), float32
    /// [grid_h, grid_w].
    #[pyo3(signature = (frame, order="rgb"))]
    fn infer<'py>(
        &self,
        py: Python<'py>,
        frame: &Bound<'py, PyAny>,
        order: &str,
    ) -> PyResult<MapPair<'py>> {
        let f = frame_data(frame, Order::parse(order)?, "frame")?;
        let mut maps = self.run(py, std::slice::from_ref(&f), false)?;
        let m = maps
            .pop()
            .ok_or_else(|| TravproError::new_err("no maps came back"))?;
        maps_out(py, m)
    }

    /// infer_batch(frames, order="rgb") -> list[(pi, d)]
    ///
    /// Several frames (a sequence of arrays of any sizes, or one [N, H, W, C] array), scored in
    /// as few GPU submits as the model's batch allows.
    #[pyo3(signature = (frames, order="rgb"))]
    fn infer_batch<'py>(
        &self,
        py: Python<'py>,
        frames: &Bound<'py, PyAny>,
        order: &str,
    ) -> PyResult<Vec<MapPair<'py>>> {
        let order = Order::parse(order)?;
        let items: Vec<Bound<'py, PyAny>> = if let Ok(a) = frames.cast::<PyUntypedArray>() {
            if a.ndim() != 4 {
                return Err(PyValueError::new_err(format!(
                    "frames as one array must have shape [N, H, W, C], not {}",
                    shape_str(a.shape())
                )));
            }
            frames.try_iter()?.collect::<PyResult<_>>()?
        } else if frames.cast::<PyList>().is_ok() || frames.hasattr("__len__")? {
            frames.try_iter()?.collect::<PyResult<_>>()?
        } else {
            return Err(PyTypeError::new_err(
                "frames must be a sequence of numpy arrays or one [N, H, W, C] array",
            ));
        };
        let data = items
            .iter()
            .enumerate()
            .map(|(i, f)| frame_data(f, order, &format!("frames[{i}]")))
            .collect::<PyResult<Vec<_>>>()?;
        let maps = self.run(py, &data, false)?;
        maps.into_iter().map(|m| maps_out(py, m)).collect()
    }

    /// features(frame, order="rgb") -> phi
    ///
    /// The head features φ of one frame, float32 [grid_h, grid_w, C′] (what the site adapter
    /// reads; `travpro score --save features`).
    #[pyo3(signature = (frame, order="rgb"))]
    fn features<'py>(
        &self,
        py: Python<'py>,
        frame: &Bound<'py, PyAny>,
        order: &str,
    ) -> PyResult<Bound<'py, PyAny>> {
        let f = frame_data(frame, Order::parse(order)?, "frame")?;
        let mut maps = self.run(py, std::slice::from_ref(&f), true)?;
        let m = maps
            .pop()
            .ok_or_else(|| TravproError::new_err("no maps came back"))?;
        let phi = m
            .features
            .ok_or_else(|| TravproError::new_err("the engine returned no features"))?;
        let c = phi.len() / (m.grid_h * m.grid_w).max(1);
        grid_array(py, &[m.grid_h, m.grid_w, c], phi)
    }

    /// push(frame, order="rgb") -> (pi, d) | None
    ///
    /// Streaming (double buffered): submits the frame and returns the maps of the frame pushed
    /// before it (None for the first), so frame i + 1 is on the GPU before frame i is read back.
    /// The pixels are copied to the GPU before push returns: the array may be reused at once.
    #[pyo3(signature = (frame, order="rgb"))]
    fn push<'py>(
        &self,
        py: Python<'py>,
        frame: &Bound<'py, PyAny>,
        order: &str,
    ) -> PyResult<Option<MapPair<'py>>> {
        let f = frame_data(frame, Order::parse(order)?, "frame")?;
        let maps = py.detach(|| {
            let mut inner = self.inner.lock().map_err(poisoned)?;
            inner.engine.push(&f.frame()).map_err(engine_err)
        })?;
        maps.map(|m| maps_out(py, m)).transpose()
    }

    /// flush() -> (pi, d) | None
    ///
    /// The maps of the last pushed frame, or None when no frame is in flight.
    fn flush<'py>(&self, py: Python<'py>) -> PyResult<Option<MapPair<'py>>> {
        let maps = py.detach(|| {
            let mut inner = self.inner.lock().map_err(poisoned)?;
            inner.engine.flush().map_err(engine_err)
        })?;
        maps.map(|m| maps_out(py, m)).transpose()
    }

    /// Stream frames pushed and not yet returned (0 or 1).
    #[getter]
    fn in_flight(&self) -> PyResult<usize> {
        Ok(self.lock()?.engine.in_flight())
    }

    /// set_site(path) -> None
    ///
    /// Activates a site adapter file (read once, then cached by path until the file's mtime or
    /// size changes: a file rewritten in place is read again), or none with None, for every frame
    /// submitted after this call. No model reload.
    #[pyo3(signature = (path))]
    fn set_site(&self, py: Python<'_>, path: Option<PathBuf>) -> PyResult<()> {
        py.detach(|| {
            let mut inner = self.inner.lock().map_err(poisoned)?;
            activate(&mut inner, path).map_err(engine_err)
        })
    }

    fn __repr__(&self) -> String {
        format!(
            "travpro.Engine(grid={:?}, input_size={:?}, adapter={:?})",
            self.grid, self.input_size, self.adapter
        )
    }
}

/// Checks a float32 array of at least `min_ndim` dimensions and returns its shape and its values
/// in C order (copied; any strides).
fn f32_values(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<(Vec<usize>, Vec<f32>)> {
    let py = obj.py();
    let a = untyped(obj, what)?;
    if !a.dtype().is_equiv_to(&dtype::<f32>(py)) {
        return Err(PyValueError::new_err(format!(
            "{what} must be float32, not {}",
            dtype_name(a)
        )));
    }
    let arr = obj.cast::<PyArrayDyn<f32>>()?;
    let ro = arr.readonly();
    // C order whatever the layout (`as_slice` would also take a Fortran array in memory order)
    let v = match ro.as_slice() {
        Ok(s) if a.is_c_contiguous() => s.to_vec(),
        _ => ro.as_array().iter().copied().collect(),
    };
    Ok((a.shape().to_vec(), v))
}

fn bool_values(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<(Vec<usize>, Vec<bool>)> {
    let py = obj.py();
    let a = untyped(obj, what)?;
    if !a.dtype().is_equiv_to(&dtype::<bool>(py)) {
        return Err(PyValueError::new_err(format!(
            "{what} must be bool, not {}",
            dtype_name(a)
        )));
    }
    let arr = obj.cast::<PyArrayDyn<bool>>()?;
    let ro = arr.readonly();
    Ok((a.shape().to_vec(), ro.as_array().iter().copied().collect()))
}

/// The teacher readout through a prototype bank file (`bank.safetensors`).
///
/// Teacher(bank)
///
/// run(tokens) reads d̂ for every token: z = (t − token_mean) / token_std, z /= ‖z‖,
/// α = softmax(Bz / τ), d̂ = (Σ α·scores − map_mean) / map_std.
#[pyclass(frozen, module = "travpro")]
struct Teacher {
    inner: Mutex<travpro::model::Teacher>,
    k: usize,
    c: usize,
}

#[pymethods]
impl Teacher {
    #[new]
    fn new(py: Python<'_>, bank: PathBuf) -> PyResult<Teacher> {
        let t = py
            .detach(|| -> anyhow::Result<travpro::model::Teacher> {
                let b = Bank::read(&bank)?;
                let gpu = travpro::gpu::Gpu::new()?;
                travpro::model::Teacher::new(gpu, &b, travpro::model::teacher::DEFAULT_CHUNK_TOKENS)
            })
            .map_err(engine_err)?;
        let (k, c) = (t.k(), t.c());
        Ok(Teacher {
            inner: Mutex::new(t),
            k,
            c,
        })
    }

    /// K, the number of prototypes.
    #[getter]
    fn k(&self) -> usize {
        self.k
    }

    /// C, the token width.
    #[getter]
    fn c(&self) -> usize {
        self.c
    }

    /// run(tokens, alpha=False) -> dhat | (dhat, alpha)
    ///
    /// tokens: float32 [..., C] (any strides). Returns d̂ float32 [...] and, with alpha=True,
    /// α float32 [..., K].
    #[pyo3(signature = (tokens, alpha=false))]
    fn run<'py>(
        &self,
        py: Python<'py>,
        tokens: &Bound<'py, PyAny>,
        alpha: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let (shape, v) = f32_values(tokens, "tokens")?;
        if shape.is_empty() || *shape.last().unwrap() != self.c {
            return Err(PyValueError::new_err(format!(
                "tokens must have shape [..., {}] (the bank's C), not {}",
                self.c,
                shape_str(&shape)
            )));
        }
        let n = v.len() / self.c;
        let (dhat, a) = py.detach(|| {
            let mut t = self.inner.lock().map_err(poisoned)?;
            t.run(&v, n, alpha).map_err(engine_err)
        })?;
        let lead = &shape[..shape.len() - 1];
        let d = grid_array(py, lead, dhat)?;
        match a {
            Some(a) => {
                let mut ashape = lead.to_vec();
                ashape.push(self.k);
                let a = grid_array(py, &ashape, a)?;
                Ok((d, a).into_pyobject(py)?.into_any())
            }
            None => Ok(d),
        }
    }
}

/// auroc(scores, labels) -> float
///
/// Exact AUROC (Mann–Whitney U, ties counted half) of float32 scores against bool labels of the
/// same shape (True: positive, e.g. non-ground). ValueError when either class is empty.
#[pyfunction]
fn auroc(py: Python<'_>, scores: &Bound<'_, PyAny>, labels: &Bound<'_, PyAny>) -> PyResult<f64> {
    let (ss, s) = f32_values(scores, "scores")?;
    let (ls, l) = bool_values(labels, "labels")?;
    if ss != ls {
        return Err(PyValueError::new_err(format!(
            "scores {} and labels {} differ in shape",
            shape_str(&ss),
            shape_str(&ls)
        )));
    }
    py.detach(|| travpro::metrics::auroc(&s, &l))
        .map_err(|e| PyValueError::new_err(format!("{e:#}")))
}

/// coverage(mask, grid) -> c
///
/// A pixel mask (bool [H, W]) pooled to the grid (grid_h, grid_w) by adaptive average pooling:
/// float64 [grid_h, grid_w], each cell the fraction of its pixels inside the mask.
#[pyfunction]
fn coverage<'py>(
    py: Python<'py>,
    mask: &Bound<'py, PyAny>,
    grid: (usize, usize),
) -> PyResult<Bound<'py, PyAny>> {
    let (shape, m) = bool_values(mask, "mask")?;
    if shape.len() != 2 || shape[0] == 0 || shape[1] == 0 {
        return Err(PyValueError::new_err(format!(
            "mask must have shape [H, W], not {}",
            shape_str(&shape)
        )));
    }
    let (gh, gw) = grid;
    if gh == 0 || gw == 0 || gh > shape[0] || gw > shape[1] {
        return Err(PyValueError::new_err(format!(
            "grid {grid:?} must be 1 ≤ grid ≤ the mask's {}",
            shape_str(&shape)
        )));
    }
    let c = travpro::metrics::coverage(&m, shape[0], shape[1], gh, gw);
    let a = ArrayD::from_shape_vec(IxDyn(&[gh, gw]), c)
        .map_err(|e| TravproError::new_err(e.to_string()))?;
    Ok(a.into_pyarray(py).into_any())
}

/// region_score(d, mask) -> float | None
///
/// The coverage-weighted mean Σ c·d / Σ c of a map d (float32 [grid_h, grid_w]) over a pixel
/// mask (bool [H, W], any size ≥ the grid), as `travpro eval` scores a region; None when the
/// mask selects no pixel.
#[pyfunction]
fn region_score(d: &Bound<'_, PyAny>, mask: &Bound<'_, PyAny>) -> PyResult<Option<f64>> {
    let (ds, dv) = f32_values(d, "d")?;
    if ds.len() != 2 {
        return Err(PyValueError::new_err(format!(
            "d must have shape [grid_h, grid_w], not {}",
            shape_str(&ds)
        )));
    }
    let c = coverage(d.py(), mask, (ds[0], ds[1]))?;
    let c: Vec<f64> = c
        .cast::<PyArrayDyn<f64>>()?
        .readonly()
        .as_array()
        .iter()
        .copied()
        .collect();
    Ok(travpro::metrics::region_score(&c, &dv))
}

/// pairwise_accuracy(pos, neg) -> float
///
/// The fraction of pairs whose preferred region scores strictly higher (ties are wrong), from
/// region scores pos[i], neg[i] (float arrays of one shape, e.g. from region_score).
#[pyfunction]
fn pairwise_accuracy(pos: &Bound<'_, PyAny>, neg: &Bound<'_, PyAny>) -> PyResult<f64> {
    let f64s = |obj: &Bound<'_, PyAny>, what: &str| -> PyResult<(Vec<usize>, Vec<f64>)> {
        let a = untyped(obj, what)?;
        let kind = a.dtype().kind();
        if kind != b'f' {
            return Err(PyValueError::new_err(format!(
                "{what} must be a float array, not {}",
                dtype_name(a)
            )));
        }
        let shape = a.shape().to_vec();
        // float16/32/64 → float64 is exact
        let as64 = obj.call_method1("astype", ("float64",))?;
        let arr = as64.cast::<PyArrayDyn<f64>>()?;
        let v: Vec<f64> = arr.readonly().as_array().iter().copied().collect();
        Ok((shape, v))
    };
    let (ps, p) = f64s(pos, "pos")?;
    let (ns, n) = f64s(neg, "neg")?;
    if ps != ns {
        return Err(PyValueError::new_err(format!(
            "pos {} and neg {} differ in shape",
            shape_str(&ps),
            shape_str(&ns)
        )));
    }
    if p.is_empty() {
        return Err(PyValueError::new_err("no pairs"));
    }
    if p.iter().chain(&n).any(|v| v.is_nan()) {
        return Err(PyValueError::new_err(
            "a region score is NaN (skip empty regions)",
        ));
    }
    let correct = p
        .iter()
        .zip(&n)
        .filter(|(&a, &b)| travpro::metrics::pair_correct(a, b))
        .count();
    Ok(correct as f64 / p.len() as f64)
}

/// jobs(inputs, output, shard=None) -> list[(input, stem)]
///
/// The images `travpro score INPUTS -o OUTPUT [--shard K/N]` would score, with the output stem
/// of each (outputs are stem + ".preference.npy", ".nonground.npy", ".png", ".features.npy"):
/// directories walked recursively for .png/.jpg/.jpeg in name order, the same stable FNV-1a split
/// by output path for shard=(K, N).
#[pyfunction]
#[pyo3(signature = (inputs, output, shard=None))]
fn jobs(
    inputs: Vec<PathBuf>,
    output: PathBuf,
    shard: Option<(u64, u64)>,
) -> PyResult<Vec<(PathBuf, PathBuf)>> {
    use travpro::pipeline::inputs;
    let shard = match shard {
        Some((k, n)) => Some(
            format!("{k}/{n}")
                .parse::<inputs::Shard>()
                .map_err(|e| PyValueError::new_err(format!("{e:#}")))?,
        ),
        None => None,
    };
    let (found, problems) = inputs::collect(&inputs, &output).map_err(engine_err)?;
    if let Some(p) = problems.first() {
        return Err(TravproError::new_err(p.clone()));
    }
    let selected = match shard {
        Some(sh) => found.into_iter().filter(|j| sh.keeps(j, &output)).collect(),
        None => found,
    };
    Ok(selected
        .into_iter()
        .map(|j| (j.input, j.output_stem))
        .collect())
}

/// read_image(path) -> uint8 [H, W, 3]
///
/// Decodes a PNG or JPEG file to RGB as `travpro score` does (the same decoder and size limits),
/// so its maps equal the CLI's.
#[pyfunction]
fn read_image<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyAny>> {
    let img = py
        .detach(|| travpro::pipeline::preprocess::decode_rgb(&path))
        .map_err(engine_err)?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let a = numpy::ndarray::Array3::from_shape_vec((h, w, 3), img.into_raw())
        .map_err(|e| TravproError::new_err(e.to_string()))?;
    Ok(a.into_pyarray(py).into_any())
}

/// A frame's pixels as packed 8-bit RGB (the picture the overlay is drawn on).
fn rgb_image(f: &FrameData) -> PyResult<image::RgbImage> {
    let fr = f.frame();
    let bpp = fr.format.bytes_per_pixel();
    let mut rgb = Vec::with_capacity(fr.width as usize * fr.height as usize * 3);
    for y in 0..fr.height as usize {
        let row = &fr.pixels[y * fr.stride as usize..][..fr.width as usize * bpp];
        match fr.format {
            PixelFormat::Rgb8 => rgb.extend_from_slice(row),
            PixelFormat::Rgba8 => row
                .chunks_exact(4)
                .for_each(|p| rgb.extend_from_slice(&p[..3])),
            PixelFormat::Bgr8 => row
                .chunks_exact(3)
                .for_each(|p| rgb.extend_from_slice(&[p[2], p[1], p[0]])),
        }
    }
    image::RgbImage::from_raw(fr.width, fr.height, rgb)
        .ok_or_else(|| TravproError::new_err("image buffer of the wrong size"))
}

/// π and d as float32 [grid_h, grid_w] of one shape: (shape, π, d).
fn map_pair(
    pi: &Bound<'_, PyAny>,
    d: &Bound<'_, PyAny>,
) -> PyResult<(Vec<usize>, Vec<f32>, Vec<f32>)> {
    let (ps, pv) = f32_values(pi, "pi")?;
    let (ds, dv) = f32_values(d, "d")?;
    if ps.len() != 2 || ps != ds {
        return Err(PyValueError::new_err(format!(
            "pi {} and d {} must be one [grid_h, grid_w] shape",
            shape_str(&ps),
            shape_str(&ds)
        )));
    }
    Ok((ps, pv, dv))
}

/// decode_image(data) -> uint8 [H, W, 3]
///
/// Decodes PNG or JPEG bytes in memory (bytes, bytearray or a 1-D uint8 array, e.g. a ROS
/// `CompressedImage`'s data) to RGB with the decoder and limits of `travpro score` and bags, so
/// the maps equal the CLI's for the same file. Bad data raises TravproError with the reason.
#[pyfunction]
fn decode_image<'py>(py: Python<'py>, data: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
    let img = if let Ok(b) = data.cast::<PyBytes>() {
        let bytes = b.as_bytes();
        py.detach(|| travpro::pipeline::preprocess::decode_bytes(bytes))
    } else if let Ok(b) = data.cast::<PyByteArray>() {
        let bytes = b.to_vec();
        py.detach(|| travpro::pipeline::preprocess::decode_bytes(&bytes))
    } else if let Ok(a) = data.cast::<PyUntypedArray>() {
        if !a.dtype().is_equiv_to(&dtype::<u8>(py)) || a.ndim() != 1 {
            return Err(PyValueError::new_err(format!(
                "data as an array must be 1-D uint8, not {} {}",
                dtype_name(a),
                shape_str(a.shape())
            )));
        }
        let ro = data.cast::<PyArrayDyn<u8>>()?.readonly();
        let bytes = ro.as_array().iter().copied().collect::<Vec<u8>>();
        py.detach(|| travpro::pipeline::preprocess::decode_bytes(&bytes))
    } else {
        return Err(PyTypeError::new_err(
            "data must be bytes, bytearray or a 1-D uint8 numpy array",
        ));
    };
    let img = img.map_err(engine_err)?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let a = numpy::ndarray::Array3::from_shape_vec((h, w, 3), img.into_raw())
        .map_err(|e| TravproError::new_err(e.to_string()))?;
    Ok(a.into_pyarray(py).into_any())
}

/// overlay_png(image, pi, d, order="rgb") -> bytes
///
/// The overlay PNG `travpro score --save png` writes for this image and these maps, in memory:
/// the same pixels (per-image scale, legend) and the same PNG writer (with travpro's mark).
/// image: a frame in any order `Engine.infer` takes.
#[pyfunction]
#[pyo3(signature = (image, pi, d, order="rgb"))]
fn overlay_png<'py>(
    py: Python<'py>,
    image: &Bound<'py, PyAny>,
    pi: &Bound<'py, PyAny>,
    d: &Bound<'py, PyAny>,
    order: &str,
) -> PyResult<Bound<'py, PyBytes>> {
    use travpro::pipeline::output::{overlay_with, png_bytes, OverlayOptions};
    let original = rgb_image(&frame_data(image, Order::parse(order)?, "image")?)?;
    let (ps, pv, dv) = map_pair(pi, d)?;
    let maps = Maps {
        grid_h: ps[0],
        grid_w: ps[1],
        nonground: pv,
        preference: dv,
        features: None,
    };
    let png = py
        .detach(|| png_bytes(&overlay_with(&original, &maps, &OverlayOptions::default())))
        .map_err(engine_err)?;
    Ok(PyBytes::new(py, &png))
}

/// write_outputs(stem, image, pi, d, features=None, save="preference,nonground,png") -> None
///
/// Writes what `travpro score --save SAVE` writes for one image, with the same writer: stem +
/// ".preference.npy" (d), ".nonground.npy" (π), ".features.npy" (φ, needs `features`), ".png"
/// (the overlay on `image`, uint8 [H, W, 3] RGB). Files are written atomically; directories are
/// created.
#[pyfunction]
#[pyo3(signature = (stem, image, pi, d, features=None, save="preference,nonground,png"))]
fn write_outputs(
    py: Python<'_>,
    stem: PathBuf,
    image: &Bound<'_, PyAny>,
    pi: &Bound<'_, PyAny>,
    d: &Bound<'_, PyAny>,
    features: Option<&Bound<'_, PyAny>>,
    save: &str,
) -> PyResult<()> {
    use travpro::pipeline::output::{write_all, OverlayOptions, SaveSet};
    let save = SaveSet::parse(save).map_err(|e| PyValueError::new_err(format!("{e:#}")))?;
    let original = rgb_image(&frame_data(image, Order::Rgb, "image")?)?;
    let (ps, pv, dv) = map_pair(pi, d)?;
    let (feat, channels) = match features {
        Some(x) => {
            let (fs, fv) = f32_values(x, "features")?;
            if fs.len() != 3 || fs[..2] != ps[..] {
                return Err(PyValueError::new_err(format!(
                    "features {} must be [grid_h, grid_w, C′] with the grid of pi {}",
                    shape_str(&fs),
                    shape_str(&ps)
                )));
            }
            (Some(fv), fs[2])
        }
        None if save.features => {
            return Err(PyValueError::new_err(
                "save includes features but no features were given",
            ))
        }
        None => (None, 0),
    };
    let maps = Maps {
        grid_h: ps[0],
        grid_w: ps[1],
        nonground: pv,
        preference: dv,
        features: feat,
    };
    // the overlay as `score` draws it by default (per-image scale, legend)
    let overlay = OverlayOptions::default();
    py.detach(|| write_all(&stem, save, &original, &maps, channels, &overlay))
        .map_err(engine_err)
}

#[pymodule]
fn _travpro(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Engine>()?;
    m.add_class::<Teacher>()?;
    m.add_class::<bev::Projection>()?;
    m.add("TravproError", m.py().get_type::<TravproError>())?;
    m.add("DeviceLostError", m.py().get_type::<DeviceLostError>())?;
    m.add_function(wrap_pyfunction!(auroc, m)?)?;
    m.add_function(wrap_pyfunction!(coverage, m)?)?;
    m.add_function(wrap_pyfunction!(region_score, m)?)?;
    m.add_function(wrap_pyfunction!(pairwise_accuracy, m)?)?;
    m.add_function(wrap_pyfunction!(jobs, m)?)?;
    m.add_function(wrap_pyfunction!(read_image, m)?)?;
    m.add_function(wrap_pyfunction!(write_outputs, m)?)?;
    m.add_function(wrap_pyfunction!(decode_image, m)?)?;
    m.add_function(wrap_pyfunction!(overlay_png, m)?)?;
    Ok(())
}
