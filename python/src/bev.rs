//! `travpro.Projection`: the library's ground projection (`pipeline::bev`) over numpy arrays,
//! the same code `travpro score --camera` runs, so its arrays equal the CLI's bit for bit.

use crate::{engine_err, f32_values, grid_array};
use numpy::ndarray::{ArrayD, IxDyn};
use numpy::IntoPyArray;
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::path::PathBuf;
use travpro::pipeline::bev::{self, Camera, CameraInfo};

/// The maps of one camera on the ground grid of its camera file.
///
/// Projection(camera_toml_path, frame_size, camera_info=None)
///
/// frame_size: (width, height) of the frames the maps come from (any size: the calibration is
/// scaled to it). camera_info: intrinsics in place of the file's, as a sensor_msgs CameraInfo
/// message (anything with width, height, distortion_model, d, k, p) or a dict with those keys;
/// the pose, grid and cost rule stay the file's.
///
/// apply(pi, d) -> (bev_pi, bev_d, cost): float32 [grid_h, grid_w] maps (the Engine's, d′ with a
/// site) in; float32 [rows, cols] π and d on the ground (NaN unknown) and the int8 costmap
/// (OccupancyGrid data: −1 unknown, 100 lethal, 1..=99 from d) out. Row r is y, column c is x,
/// row 0 at y_min; `origin` is cell (0, 0)'s corner (x_min, y_min, ground_z) in `base_frame`.
#[pyclass(frozen, module = "travpro")]
pub struct Projection {
    inner: bev::Projection,
    /// rows, cols of the ground grid
    #[pyo3(get)]
    shape: (usize, usize),
    /// metres per cell
    #[pyo3(get)]
    resolution: f64,
    /// (x_min, y_min, ground_z) in base_frame
    #[pyo3(get)]
    origin: (f64, f64, f64),
    #[pyo3(get)]
    base_frame: String,
    /// (width, height)
    #[pyo3(get)]
    frame_size: (u32, u32),
}

/// A field of a CameraInfo message or dict.
fn field<'py>(info: &Bound<'py, PyAny>, name: &str) -> PyResult<Bound<'py, PyAny>> {
    if let Ok(d) = info.cast::<PyDict>() {
        return d
            .get_item(name)?
            .ok_or_else(|| PyValueError::new_err(format!("camera_info has no {name:?}")));
    }
    info.getattr(name)
        .map_err(|_| PyTypeError::new_err(format!("camera_info has no attribute {name:?}")))
}

fn floats(info: &Bound<'_, PyAny>, name: &str) -> PyResult<Vec<f64>> {
    let v = field(info, name)?;
    v.try_iter()
        .and_then(|it| it.map(|x| x?.extract::<f64>()).collect())
        .map_err(|_| PyValueError::new_err(format!("camera_info.{name} must be numbers")))
}

fn camera_info(info: &Bound<'_, PyAny>) -> PyResult<CameraInfo> {
    let fixed = |name: &str, n: usize| -> PyResult<Vec<f64>> {
        let v = floats(info, name)?;
        if v.len() != n {
            return Err(PyValueError::new_err(format!(
                "camera_info.{name} has {} numbers, not {n}",
                v.len()
            )));
        }
        Ok(v)
    };
    Ok(CameraInfo {
        width: field(info, "width")?.extract()?,
        height: field(info, "height")?.extract()?,
        distortion_model: field(info, "distortion_model")?.extract()?,
        d: floats(info, "d")?,
        k: fixed("k", 9)?.try_into().expect("9"),
        p: fixed("p", 12)?.try_into().expect("12"),
    })
}

#[pymethods]
impl Projection {
    #[new]
    #[pyo3(signature = (camera_toml_path, frame_size, camera_info=None))]
    fn new(
        camera_toml_path: PathBuf,
        frame_size: (u32, u32),
        camera_info: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Projection> {
        let mut camera = Camera::read(&camera_toml_path).map_err(engine_err)?;
        if let Some(info) = camera_info {
            camera = camera
                .with_info(&self::camera_info(info)?)
                .map_err(|e| engine_err(e.context("camera_info")))?;
        }
        let inner =
            bev::Projection::new(&camera, frame_size.0, frame_size.1).map_err(engine_err)?;
        let g = &camera.grid;
        Ok(Projection {
            shape: (g.rows, g.cols),
            resolution: g.resolution,
            origin: (g.x0, g.y0, g.ground_z),
            base_frame: camera.base_frame.clone(),
            frame_size,
            inner,
        })
    }

    /// π and d (float32 [grid_h, grid_w]) on the ground: (bev_pi, bev_d, cost).
    fn apply<'py>(
        &self,
        py: Python<'py>,
        pi: &Bound<'py, PyAny>,
        d: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>)> {
        let (ps, pv) = f32_values(pi, "pi")?;
        let (ds, dv) = f32_values(d, "d")?;
        if ps.len() != 2 || ps != ds {
            return Err(PyValueError::new_err(format!(
                "pi and d must be float32 [grid_h, grid_w] of one shape, not {ps:?} and {ds:?}"
            )));
        }
        let b = py
            .detach(|| self.inner.apply(&pv, &dv, ps[0], ps[1]))
            .map_err(engine_err)?;
        let shape = [b.rows, b.cols];
        let cost = ArrayD::from_shape_vec(IxDyn(&shape), b.cost)
            .map_err(|e| engine_err(anyhow::anyhow!("costmap of the wrong size: {e}")))?;
        Ok((
            grid_array(py, &shape, b.nonground)?,
            grid_array(py, &shape, b.preference)?,
            cost.into_pyarray(py).into_any(),
        ))
    }

    /// Each cell's point in the frame (u′, v′), pixel centres at integers: float32
    /// [rows, cols, 2], NaN where the camera does not see the cell.
    fn pixels<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let (r, c) = self.shape;
        grid_array(py, &[r, c, 2], self.inner.pixels())
    }

    /// How many cells the camera sees.
    #[getter]
    fn seen_cells(&self) -> usize {
        self.inner.seen_cells()
    }

    /// Why every cell is unknown (the camera sees none of the grid), else None.
    #[getter]
    fn warning(&self) -> Option<String> {
        self.inner.warning()
    }

    fn __repr__(&self) -> String {
        format!(
            "travpro.Projection(shape={:?}, resolution={}, base_frame={:?}, frame_size={:?}, seen_cells={})",
            self.shape,
            self.resolution,
            self.base_frame,
            self.frame_size,
            self.inner.seen_cells()
        )
    }
}
