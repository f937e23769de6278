//! The ground projection through the C ABI (`travpro_bev_*`): the library's
//! `pipeline::bev::Projection`, the code `travpro score --camera` runs, so its arrays equal the
//! CLI's `.bev.*.npy` and `.costmap.npy` bit for bit.

use crate::{arg, guard, path_arg, Failure, TRAVPRO_ERR_ARGUMENT, TRAVPRO_ERR_CAPACITY};
use std::ffi::{c_char, c_int, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use travpro::pipeline::bev::{Camera, CameraInfo, Projection};

/// A camera's projection onto its ground grid, for one frame size. Opaque.
pub struct TravproBev {
    projection: Projection,
    base_frame: CString,
}

/// Intrinsics in place of the camera file's, as `sensor_msgs/msg/CameraInfo` carries them.
#[repr(C)]
pub struct TravproCameraInfo {
    pub width: u32,
    pub height: u32,
    /// "none", "plumb_bob", "rational_polynomial" or "equidistant" (NUL-terminated)
    pub distortion_model: *const c_char,
    /// `d_len` coefficients
    pub d: *const f64,
    pub d_len: usize,
    /// row-major 3×3
    pub k: [f64; 9],
    /// row-major 3×4 (used when the file says `rectified = true`)
    pub p: [f64; 12],
}

/// The ground grid's OccupancyGrid `info`: `rows` (height, along y) × `cols` (width, along x)
/// cells of `resolution` metres, cell (0, 0)'s corner at `origin` (x, y, z) in the base frame.
#[repr(C)]
pub struct TravproBevInfo {
    pub rows: u32,
    pub cols: u32,
    pub resolution: f64,
    pub origin: [f64; 3],
    /// how many cells the camera sees (0: every cell is unknown)
    pub seen_cells: u32,
}

fn bev_ref<'a>(h: *const TravproBev) -> Result<&'a TravproBev, Failure> {
    if h.is_null() {
        return Err(arg("bev handle is null"));
    }
    // SAFETY: a non-null handle comes from travpro_bev_new and is not yet freed
    Ok(unsafe { &*h })
}

fn info_of(i: &TravproCameraInfo) -> Result<CameraInfo, Failure> {
    if i.distortion_model.is_null() {
        return Err(arg("camera_info.distortion_model is null"));
    }
    // SAFETY: the caller passes a NUL-terminated string (checked non-null)
    let model = unsafe { CStr::from_ptr(i.distortion_model) }
        .to_str()
        .map_err(|_| arg("camera_info.distortion_model is not UTF-8"))?;
    let d = match (i.d.is_null(), i.d_len) {
        (_, 0) => vec![],
        (true, _) => return Err(arg("camera_info.d is null with d_len > 0")),
        (false, n) if n > 64 => {
            return Err(arg(&format!("camera_info.d_len = {n}: at most 64")));
        }
        // SAFETY: the caller passes d_len readable doubles at d
        (false, n) => unsafe { std::slice::from_raw_parts(i.d, n) }.to_vec(),
    };
    Ok(CameraInfo {
        width: i.width,
        height: i.height,
        distortion_model: model.to_string(),
        d,
        k: i.k,
        p: i.p,
    })
}

/// Reads the camera file `camera_toml` (the grid, the camera's pose in the base frame, the cost
/// rule; intrinsics unless `camera_info` is non-null) and projects the grid for frames of
/// `frame_width` × `frame_height` pixels. Writes the handle to `out`.
///
/// # Safety
/// `camera_toml` is a NUL-terminated string; `camera_info` is null or points to a valid struct
/// (its `distortion_model` a NUL-terminated string, `d` holding `d_len` doubles); `out` points to
/// writable storage.
#[no_mangle]
pub unsafe extern "C" fn travpro_bev_new(
    camera_toml: *const c_char,
    camera_info: *const TravproCameraInfo,
    frame_width: u32,
    frame_height: u32,
    out: *mut *mut TravproBev,
) -> c_int {
    guard(|| {
        if out.is_null() {
            return Err(arg("out is null"));
        }
        // SAFETY: checked non-null
        unsafe { *out = std::ptr::null_mut() };
        let path = path_arg(camera_toml, "camera_toml")?;
        let bad = |e: anyhow::Error| (TRAVPRO_ERR_ARGUMENT, format!("{e:#}"));
        let mut camera = Camera::read(&path).map_err(bad)?;
        if !camera_info.is_null() {
            // SAFETY: non-null, valid per the contract
            let info = info_of(unsafe { &*camera_info })?;
            camera = camera
                .with_info(&info)
                .map_err(|e| bad(e.context("camera_info")))?;
        }
        let projection = Projection::new(&camera, frame_width, frame_height).map_err(bad)?;
        let base_frame = CString::new(camera.base_frame.clone()).unwrap_or_default();
        let h = Box::into_raw(Box::new(TravproBev {
            projection,
            base_frame,
        }));
        // SAFETY: checked non-null
        unsafe { *out = h };
        Ok(())
    })
}

/// The grid's size, cell size and origin (OccupancyGrid's `info`).
///
/// # Safety
/// `handle` comes from `travpro_bev_new`; `info` points to writable storage.
#[no_mangle]
pub unsafe extern "C" fn travpro_bev_info(
    handle: *const TravproBev,
    info: *mut TravproBevInfo,
) -> c_int {
    guard(|| {
        let b = bev_ref(handle)?;
        if info.is_null() {
            return Err(arg("info is null"));
        }
        let g = &b.projection.camera().grid;
        // SAFETY: checked non-null
        unsafe {
            *info = TravproBevInfo {
                rows: g.rows as u32,
                cols: g.cols as u32,
                resolution: g.resolution,
                origin: [g.x0, g.y0, g.ground_z],
                seen_cells: b.projection.seen_cells() as u32,
            };
        }
        Ok(())
    })
}

/// The grid's frame (`base_frame` of the camera file), NUL-terminated, valid while the handle is.
///
/// # Safety
/// `handle` is null or comes from `travpro_bev_new`.
#[no_mangle]
pub unsafe extern "C" fn travpro_bev_base_frame(handle: *const TravproBev) -> *const c_char {
    match bev_ref(handle) {
        Ok(b) => b.base_frame.as_ptr(),
        Err(_) => c"".as_ptr(),
    }
}

/// Puts one frame's maps (`pi`, `d`: row-major `grid_h · grid_w` floats, as
/// `travpro_engine_infer` writes them) on the ground: π and d to `out_pi`, `out_d` (NaN unknown)
/// and the OccupancyGrid data to `out_cost` (−1 unknown, 100 lethal, 1..=99), each `rows · cols`
/// values in OccupancyGrid's order (row r is y, column c is x); `capacity` values available in
/// each (`TRAVPRO_ERR_CAPACITY` if fewer). `out_pi` and `out_d` may be null (cost only).
///
/// # Safety
/// `handle` comes from `travpro_bev_new`; `pi`, `d` hold `grid_h · grid_w` floats; `out_pi`,
/// `out_d` are null or hold `capacity` writable floats, `out_cost` `capacity` writable bytes.
#[no_mangle]
pub unsafe extern "C" fn travpro_bev_apply(
    handle: *const TravproBev,
    pi: *const f32,
    d: *const f32,
    grid_h: u32,
    grid_w: u32,
    out_pi: *mut f32,
    out_d: *mut f32,
    out_cost: *mut i8,
    capacity: usize,
) -> c_int {
    guard(|| {
        let b = bev_ref(handle)?;
        if pi.is_null() || d.is_null() || out_cost.is_null() {
            return Err(arg("pi, d or out_cost is null"));
        }
        let (gh, gw) = (grid_h as usize, grid_w as usize);
        if gh == 0 || gw == 0 || gh * gw > 1 << 24 {
            return Err(arg(&format!("grid {gh} × {gw}: 1 to 2^24 cells")));
        }
        let g = &b.projection.camera().grid;
        let cells = g.rows * g.cols;
        if capacity < cells {
            return Err((
                TRAVPRO_ERR_CAPACITY,
                format!("capacity {capacity} < the ground grid's {cells} cells"),
            ));
        }
        // SAFETY: the caller passes grid_h · grid_w floats at pi and d
        let (pi, d) = unsafe {
            (
                std::slice::from_raw_parts(pi, gh * gw),
                std::slice::from_raw_parts(d, gh * gw),
            )
        };
        let bev = b
            .projection
            .apply(pi, d, gh, gw)
            .map_err(|e| arg(&format!("{e:#}")))?;
        // SAFETY: each output holds `capacity` ≥ cells values (or is null where allowed)
        unsafe {
            std::ptr::copy_nonoverlapping(bev.cost.as_ptr(), out_cost, cells);
            if !out_pi.is_null() {
                std::ptr::copy_nonoverlapping(bev.nonground.as_ptr(), out_pi, cells);
            }
            if !out_d.is_null() {
                std::ptr::copy_nonoverlapping(bev.preference.as_ptr(), out_d, cells);
            }
        }
        Ok(())
    })
}

/// Frees a projection.
///
/// # Safety
/// `handle` is null or comes from `travpro_bev_new` and is not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn travpro_bev_free(handle: *mut TravproBev) {
    if !handle.is_null() {
        // SAFETY: the handle came from Box::into_raw and is freed once
        let _ = catch_unwind(AssertUnwindSafe(|| drop(unsafe { Box::from_raw(handle) })));
    }
}
