//! The maps on the ground: every cell of a grid in the base frame projected into the camera
//! (flat ground at `ground_z`), π and d read where it lands, and one cost per cell in
//! `nav_msgs/OccupancyGrid`'s terms (−1 unknown, 100 lethal, 1..=99 graded by d).
//!
//! A [`Projection`] is built once per camera and frame size: each seen cell's point in the frame
//! and, per output grid, its four bilinear taps; applying it to a frame's maps is a gather.
//! Layout as OccupancyGrid: row r is y, column c is x, row 0 at y_min.

pub mod camera;
pub mod picture;

pub use camera::{Camera, CameraInfo, CostRule, Distortion, Grid, Intrinsics, Pose};

use crate::pipeline::output::Scale;
use anyhow::{bail, Result};
use std::collections::hash_map::{Entry, HashMap};
use std::sync::{Arc, Mutex};

/// OccupancyGrid's unknown.
pub const UNKNOWN: i8 = -1;
/// OccupancyGrid's lethal (π at or above the rule's threshold).
pub const LETHAL: i8 = 100;

/// A point in the optical frame (z forward, x right, y down) → calibration pixels, as OpenCV
/// does it (`cv2.projectPoints` for none / plumb_bob / rational_polynomial,
/// `cv2.fisheye.projectPoints` for equidistant). The point must have z > 0.
pub fn project(k: &Intrinsics, p: [f64; 3]) -> [f64; 2] {
    let (x, y) = (p[0] / p[2], p[1] / p[2]);
    let (xd, yd) = match &k.distortion {
        Distortion::None => (x, y),
        Distortion::PlumbBob([k1, k2, p1, p2, k3]) => {
            brown_conrady(x, y, [*k1, *k2, *k3, 0.0, 0.0, 0.0], *p1, *p2)
        }
        Distortion::RationalPolynomial([k1, k2, p1, p2, k3, k4, k5, k6]) => {
            brown_conrady(x, y, [*k1, *k2, *k3, *k4, *k5, *k6], *p1, *p2)
        }
        Distortion::Equidistant([k1, k2, k3, k4]) => {
            // cv2.fisheye: θ = atan(r), θd = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)
            let r = (x * x + y * y).sqrt();
            let theta = r.atan();
            let t2 = theta * theta;
            let theta_d = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))));
            let s = if r > 1e-8 { theta_d / r } else { 1.0 };
            (x * s, y * s)
        }
    };
    [k.fx * xd + k.cx, k.fy * yd + k.cy]
}

/// OpenCV's radial (rational) and tangential distortion of a normalised point.
fn brown_conrady(x: f64, y: f64, k: [f64; 6], p1: f64, p2: f64) -> (f64, f64) {
    let r2 = x * x + y * y;
    let (r4, r6) = (r2 * r2, r2 * r2 * r2);
    let radial =
        (1.0 + k[0] * r2 + k[1] * r4 + k[2] * r6) / (1.0 + k[3] * r2 + k[4] * r4 + k[5] * r6);
    (
        x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
        y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
    )
}

/// One cell's place in the output grid's maps: the four taps and weights of
/// `pipeline::output::upsample`'s bilinear at a point.
#[derive(Clone, Copy, Debug)]
struct Tap {
    cell: u32,
    /// (y0, x0), (y0, x1), (y1, x0), (y1, x1) as flat indices
    at: [u32; 4],
    fx: f32,
    fy: f32,
}

/// The taps for one output grid size.
struct Taps {
    grid: (usize, usize),
    taps: Vec<Tap>,
}

/// The grid's cells as seen by one camera at one frame size.
pub struct Projection {
    camera: Camera,
    frame: (u32, u32),
    /// each seen cell and its continuous frame coordinates (u′, v′)
    seen: Vec<(u32, [f32; 2])>,
    taps: Mutex<Option<Taps>>,
}

/// A frame's maps on the ground, [rows, cols] as OccupancyGrid lays them out.
#[derive(Clone, Debug, PartialEq)]
pub struct Bev {
    pub rows: usize,
    pub cols: usize,
    /// π (NaN: unknown)
    pub nonground: Vec<f32>,
    /// d, or d′ with a site (NaN: unknown)
    pub preference: Vec<f32>,
    /// OccupancyGrid data: −1 unknown, 100 lethal, 1..=99 from d
    pub cost: Vec<i8>,
}

impl Projection {
    /// Projects every cell's centre for frames of `width` × `height` pixels (the calibration's
    /// aspect or not: u and v scale apart).
    pub fn new(camera: &Camera, width: u32, height: u32) -> Result<Projection> {
        if width == 0 || height == 0 {
            bail!("frame of {width}×{height} pixels: nothing to project into");
        }
        let g = &camera.grid;
        let k = &camera.intrinsics;
        let to_camera = camera.pose.inverse();
        let (sx, sy) = (
            width as f64 / k.width as f64,
            height as f64 / k.height as f64,
        );
        let mut seen = Vec::new();
        for r in 0..g.rows {
            for c in 0..g.cols {
                let p = to_camera.apply(g.centre(r, c));
                let range = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                if p[2] <= 0.0 || range > g.max_range {
                    continue;
                }
                let [u, v] = project(k, p);
                let (u, v) = ((u + 0.5) * sx - 0.5, (v + 0.5) * sy - 0.5);
                let inside = |a: f64, n: u32| (0.0..n as f64).contains(&(a + 0.5));
                if inside(u, width) && inside(v, height) {
                    seen.push(((r * g.cols + c) as u32, [u as f32, v as f32]));
                }
            }
        }
        Ok(Projection {
            camera: camera.clone(),
            frame: (width, height),
            seen,
            taps: Mutex::new(None),
        })
    }

    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// The frame size it was built for.
    pub fn frame(&self) -> (u32, u32) {
        self.frame
    }

    /// How many cells the camera sees.
    pub fn seen_cells(&self) -> usize {
        self.seen.len()
    }

    /// The warning for a camera that sees no cell of the grid (then every cell is unknown).
    pub fn warning(&self) -> Option<String> {
        let g = &self.camera.grid;
        self.seen.is_empty().then(|| {
            format!(
                "the camera sees no cell of the {} × {} grid (x from {} m, y from {} m, range {} m): \
                 every cell is unknown; check translation, rotation and the grid",
                g.rows, g.cols, g.x0, g.y0, g.max_range
            )
        })
    }

    /// Each cell's (u′, v′) in the frame's pixels (pixel centres at integers), NaN where unseen:
    /// [rows, cols, 2].
    pub fn pixels(&self) -> Vec<f32> {
        let g = &self.camera.grid;
        let mut out = vec![f32::NAN; g.rows * g.cols * 2];
        for &(cell, [u, v]) in &self.seen {
            out[cell as usize * 2] = u;
            out[cell as usize * 2 + 1] = v;
        }
        out
    }

    fn taps_for(&self, gh: usize, gw: usize) -> Vec<Tap> {
        let (w, h) = self.frame;
        // pipeline::output::upsample's source coordinate, at a point instead of a pixel
        let src = |a: f32, len: usize, out_len: u32| -> (usize, usize, f32) {
            let s = ((a + 0.5) * len as f32 / out_len as f32 - 0.5).max(0.0);
            let i0 = (s.floor() as usize).min(len - 1);
            (i0, (i0 + 1).min(len - 1), s - i0 as f32)
        };
        self.seen
            .iter()
            .map(|&(cell, [u, v])| {
                let (y0, y1, fy) = src(v, gh, h);
                let (x0, x1, fx) = src(u, gw, w);
                let at = [y0 * gw + x0, y0 * gw + x1, y1 * gw + x0, y1 * gw + x1].map(|i| i as u32);
                Tap { cell, at, fx, fy }
            })
            .collect()
    }

    /// π and d (d′ with a site) of one frame, row-major [gh, gw], on the ground, with the cost.
    pub fn apply(&self, pi: &[f32], d: &[f32], gh: usize, gw: usize) -> Result<Bev> {
        if gh == 0 || gw == 0 || pi.len() != gh * gw || d.len() != gh * gw {
            bail!(
                "maps of {} and {} values for a {gh} × {gw} grid",
                pi.len(),
                d.len()
            );
        }
        let mut cache = self.taps.lock().unwrap_or_else(|e| e.into_inner());
        if cache.as_ref().is_none_or(|t| t.grid != (gh, gw)) {
            *cache = Some(Taps {
                grid: (gh, gw),
                taps: self.taps_for(gh, gw),
            });
        }
        let taps = &cache.as_ref().expect("just set").taps;
        let g = &self.camera.grid;
        let n = g.rows * g.cols;
        let mut bev = Bev {
            rows: g.rows,
            cols: g.cols,
            nonground: vec![f32::NAN; n],
            preference: vec![f32::NAN; n],
            cost: vec![UNKNOWN; n],
        };
        for t in taps {
            let read = |m: &[f32]| {
                let [a, b, c, e] = t.at.map(|i| m[i as usize]);
                let top = a * (1.0 - t.fx) + b * t.fx;
                let bot = c * (1.0 - t.fx) + e * t.fx;
                top * (1.0 - t.fy) + bot * t.fy
            };
            bev.nonground[t.cell as usize] = read(pi);
            bev.preference[t.cell as usize] = read(d);
        }
        bev.cost = costs(&bev.nonground, &bev.preference, &self.camera.cost);
        Ok(bev)
    }
}

/// The cost of every cell: unknown (NaN) −1, π ≥ nonground 100, else
/// 1 + round(98 · clamp((HI − d)/(HI − LO), 0, 1)), round half away from zero.
pub fn costs(pi: &[f32], d: &[f32], rule: &CostRule) -> Vec<i8> {
    let known = |i: usize| pi[i].is_finite() && d[i].is_finite();
    let (lo, hi) = match rule.scale {
        Scale::Fixed(lo, hi) => (lo, hi),
        Scale::PerImage => (0..d.len())
            .filter(|&i| known(i))
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), i| {
                (a.min(d[i]), b.max(d[i]))
            }),
    };
    (0..d.len())
        .map(|i| {
            if !known(i) {
                UNKNOWN
            } else if pi[i] >= rule.nonground {
                LETHAL
            } else {
                let t = if hi > lo {
                    ((hi as f64 - d[i] as f64) / (hi as f64 - lo as f64)).clamp(0.0, 1.0)
                } else {
                    0.5 // one value over the whole frame: no cell is better than another
                };
                1 + (98.0 * t).round() as i8
            }
        })
        .collect()
}

/// A camera view (`None`: the file's) and a frame size.
type ViewSize = (Option<usize>, u32, u32);

/// The projections of a run (`score --camera`): one per frame size and camera view (the file's,
/// or a bag frame's with its own CameraInfo or `/tf_static`), built on first use and shared.
pub struct Grounds {
    camera: Camera,
    cache: Mutex<HashMap<ViewSize, Arc<Projection>>>,
}

impl Grounds {
    pub fn new(camera: Camera) -> Grounds {
        Grounds {
            camera,
            cache: Mutex::default(),
        }
    }

    /// The camera file's camera.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// The projection for frames of `width` × `height` seen by `view` (its number and camera;
    /// `None`: the file's camera). A camera that sees no cell is warned about once, on stderr.
    pub fn projection(
        &self,
        view: Option<(usize, &Camera)>,
        width: u32,
        height: u32,
    ) -> Result<Arc<Projection>> {
        let key = (view.map(|v| v.0), width, height);
        if let Some(p) = self
            .cache
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(&key)
        {
            return Ok(p.clone());
        }
        let camera = view.map_or(&self.camera, |v| v.1);
        let p = Arc::new(Projection::new(camera, width, height)?);
        let mut cache = self.cache.lock().unwrap_or_else(|e| e.into_inner());
        match cache.entry(key) {
            Entry::Occupied(e) => Ok(e.get().clone()),
            Entry::Vacant(e) => {
                if let Some(w) = p.warning() {
                    eprintln!("travpro: warning: frames of {width}×{height}: {w}");
                }
                Ok(e.insert(p).clone())
            }
        }
    }
}
