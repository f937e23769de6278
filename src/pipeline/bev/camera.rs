//! The camera file (`--camera camera.toml`): intrinsics, the camera's pose in the base frame,
//! the grid and the cost rule. TOML read with serde (`deny_unknown_fields`: an unknown key is an
//! error that names it); the intrinsics may instead come from a ROS `camera_calibration_parsers`
//! YAML (`camera_info = "cam.yaml"`) or, for bags, from a `sensor_msgs/CameraInfo` message
//! ([`CameraInfo`]). Everything is checked here, before any frame is read.

use crate::pipeline::output::Scale;
use anyhow::{anyhow, bail, Context, Result};
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// At most this many grid cells (rows · cols).
pub const MAX_CELLS: usize = 1 << 24;
/// A quaternion whose norm is further than this from 1 is an error, not a rotation.
const UNIT_TOLERANCE: f64 = 1e-3;

/// OpenCV's lens models, with their coefficients.
#[derive(Clone, Debug, PartialEq)]
pub enum Distortion {
    None,
    /// k1 k2 p1 p2 k3 (`cv2.projectPoints`)
    PlumbBob([f64; 5]),
    /// k1 k2 p1 p2 k3 k4 k5 k6 (`cv2.projectPoints` with 8 coefficients)
    RationalPolynomial([f64; 8]),
    /// k1 k2 k3 k4 (`cv2.fisheye.projectPoints`)
    Equidistant([f64; 4]),
}

impl Distortion {
    /// The model `name` (ROS's names) with coefficients `d`; a wrong count is an error naming both.
    pub fn new(name: &str, d: &[f64]) -> Result<Distortion> {
        fn take<const N: usize>(name: &str, d: &[f64], what: &str) -> Result<[f64; N]> {
            <[f64; N]>::try_from(d).map_err(|_| {
                anyhow!(
                    "distortion_model {name:?} needs {N} coefficients ({what}), got {}",
                    d.len()
                )
            })
        }
        if let Some(v) = d.iter().find(|v| !v.is_finite()) {
            bail!("distortion coefficient {v} is not a finite number");
        }
        Ok(match name {
            "none" => {
                if d.iter().any(|&v| v != 0.0) {
                    bail!("distortion_model \"none\" takes no coefficients (or only zeros), got {d:?}");
                }
                Distortion::None
            }
            "plumb_bob" => Distortion::PlumbBob(take(name, d, "k1 k2 p1 p2 k3")?),
            "rational_polynomial" => {
                Distortion::RationalPolynomial(take(name, d, "k1 k2 p1 p2 k3 k4 k5 k6")?)
            }
            "equidistant" => Distortion::Equidistant(take(name, d, "k1 k2 k3 k4")?),
            other => bail!(
                "distortion_model {other:?}: expected none, plumb_bob, rational_polynomial or equidistant"
            ),
        })
    }
}

/// A pinhole camera at its calibration size: focal lengths and principal point in pixels
/// (pixel centres at integers), and its lens model.
#[derive(Clone, Debug, PartialEq)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub distortion: Distortion,
}

impl Intrinsics {
    /// From a row-major 3×3 K: fx, fy > 0, no skew, bottom row 0 0 1, not singular.
    pub fn new(
        width: u32,
        height: u32,
        k: &[f64; 9],
        distortion: Distortion,
    ) -> Result<Intrinsics> {
        if width == 0 || height == 0 || width > 1 << 16 || height > 1 << 16 {
            bail!("calibration size {width}×{height}: need 1 to 65536 pixels a side");
        }
        if k.iter().any(|v| !v.is_finite()) {
            bail!("k = {k:?}: every entry must be a finite number");
        }
        let det = k[0] * (k[4] * k[8] - k[5] * k[7]) - k[1] * (k[3] * k[8] - k[5] * k[6])
            + k[2] * (k[3] * k[7] - k[4] * k[6]);
        if det.abs() < 1e-12 {
            bail!("k = {k:?} is singular");
        }
        if k[0] <= 0.0 || k[4] <= 0.0 {
            bail!(
                "k: focal lengths fx = {}, fy = {} must be positive",
                k[0],
                k[4]
            );
        }
        if k[1] != 0.0 || k[3] != 0.0 || (k[6], k[7], k[8]) != (0.0, 0.0, 1.0) {
            bail!("k = {k:?}: expected [fx, 0, cx, 0, fy, cy, 0, 0, 1] (no skew)");
        }
        Ok(Intrinsics {
            width,
            height,
            fx: k[0],
            fy: k[4],
            cx: k[2],
            cy: k[5],
            distortion,
        })
    }

    /// From a CameraInfo (a YAML file's or a message's): K and D, or with `rectified`, P's left
    /// 3×3 and no distortion (ROS's image_rect convention).
    pub fn from_info(info: &CameraInfo, rectified: bool) -> Result<Intrinsics> {
        if rectified {
            let p = &info.p;
            let k = [p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]];
            return Intrinsics::new(info.width, info.height, &k, Distortion::None)
                .context("projection_matrix P (rectified = true)");
        }
        let d = Distortion::new(&info.distortion_model, &info.d)?;
        Intrinsics::new(info.width, info.height, &info.k, d)
    }
}

/// What a `sensor_msgs/CameraInfo` (or its YAML file) says about the lens.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraInfo {
    pub width: u32,
    pub height: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub p: [f64; 12],
}

/// A rigid transform: the pose of a child frame in its parent (p_parent = R · p_child + t).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
}

impl Pose {
    pub const IDENTITY: Pose = Pose {
        rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        translation: [0.0; 3],
    };

    /// From a translation and a quaternion x y z w (normalised; |q| far from 1 is an error).
    pub fn new(translation: [f64; 3], q: [f64; 4]) -> Result<Pose> {
        if translation.iter().chain(&q).any(|v| !v.is_finite()) {
            bail!("translation {translation:?}, rotation {q:?}: not finite numbers");
        }
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        if (n - 1.0).abs() > UNIT_TOLERANCE {
            bail!("rotation {q:?} (x y z w): |q| = {n:.6}, not a unit quaternion");
        }
        let [x, y, z, w] = q.map(|v| v / n);
        let rotation = [
            [
                1.0 - 2.0 * (y * y + z * z),
                2.0 * (x * y - z * w),
                2.0 * (x * z + y * w),
            ],
            [
                2.0 * (x * y + z * w),
                1.0 - 2.0 * (x * x + z * z),
                2.0 * (y * z - x * w),
            ],
            [
                2.0 * (x * z - y * w),
                2.0 * (y * z + x * w),
                1.0 - 2.0 * (x * x + y * y),
            ],
        ];
        Ok(Pose {
            rotation,
            translation,
        })
    }

    /// `self ∘ child`: the child's pose in self's parent.
    pub fn then(&self, child: &Pose) -> Pose {
        let (r, c) = (&self.rotation, &child.rotation);
        let mut rotation = [[0.0; 3]; 3];
        for (i, row) in rotation.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = (0..3).map(|k| r[i][k] * c[k][j]).sum();
            }
        }
        Pose {
            rotation,
            translation: self.apply(child.translation),
        }
    }

    pub fn inverse(&self) -> Pose {
        let r = &self.rotation;
        let rotation = [0, 1, 2].map(|i| [0, 1, 2].map(|j| r[j][i]));
        let t = self.translation;
        let translation = [0, 1, 2].map(|i| -(0..3).map(|k| rotation[i][k] * t[k]).sum::<f64>());
        Pose {
            rotation,
            translation,
        }
    }

    /// A child-frame point in the parent frame.
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        [0, 1, 2].map(|i| (0..3).map(|k| r[i][k] * p[k]).sum::<f64>() + self.translation[i])
    }
}

/// The grid in the base frame: `rows` cells along y from `y0`, `cols` along x from `x0`.
#[derive(Clone, Debug, PartialEq)]
pub struct Grid {
    pub resolution: f64,
    pub x0: f64,
    pub y0: f64,
    pub rows: usize,
    pub cols: usize,
    pub ground_z: f64,
    pub max_range: f64,
}

impl Grid {
    /// Cell (r, c)'s centre on the ground, in the base frame.
    pub fn centre(&self, r: usize, c: usize) -> [f64; 3] {
        [
            self.x0 + (c as f64 + 0.5) * self.resolution,
            self.y0 + (r as f64 + 0.5) * self.resolution,
            self.ground_z,
        ]
    }
}

/// How a seen cell's cost comes from π and d.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CostRule {
    /// π at or above: lethal (100)
    pub nonground: f32,
    /// d at LO → 99, at HI → 1; per-image: each frame's seen cells' min..max
    pub scale: Scale,
}

/// A checked camera file.
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    pub base_frame: String,
    pub intrinsics: Intrinsics,
    /// the optical frame (z forward, x right, y down) in `base_frame`
    pub pose: Pose,
    /// frames are rectified: a CameraInfo's P is used, not K and D
    pub rectified: bool,
    pub grid: Grid,
    pub cost: CostRule,
}

impl Camera {
    /// The same camera with a CameraInfo's intrinsics (a bag's or a node's) in place of the
    /// file's.
    pub fn with_info(&self, info: &CameraInfo) -> Result<Camera> {
        Ok(Camera {
            intrinsics: Intrinsics::from_info(info, self.rectified)?,
            ..self.clone()
        })
    }

    /// The same camera at another pose in the base frame (a bag's `/tf_static`).
    pub fn with_pose(&self, pose: Pose) -> Camera {
        Camera {
            pose,
            ..self.clone()
        }
    }

    /// Reads and checks `path` (a camera_info YAML it names is read relative to its folder).
    pub fn read(path: &Path) -> Result<Camera> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("{}: cannot read the camera file", path.display()))?;
        Camera::parse(&text, path).with_context(|| format!("{}", path.display()))
    }

    /// Parses the file's `text`; `path` gives the folder a `camera_info` path is relative to.
    pub fn parse(text: &str, path: &Path) -> Result<Camera> {
        let raw: RawCamera = toml::from_str(text).map_err(|e| anyhow!("{e}"))?;
        let intrinsics = match &raw.camera_info {
            Some(yaml) => {
                let given = keys_where([
                    ("width", raw.width.is_some()),
                    ("height", raw.height.is_some()),
                    ("k", raw.k.is_some()),
                    ("distortion_model", raw.distortion_model.is_some()),
                    ("d", raw.d.is_some()),
                ]);
                if !given.is_empty() {
                    bail!(
                        "camera_info = {yaml:?} gives the intrinsics: remove {} (or camera_info)",
                        given.join(", ")
                    );
                }
                let folder = path.parent().unwrap_or(Path::new(""));
                let yaml_path = folder.join(yaml);
                let info = read_camera_info_yaml(&yaml_path)?;
                Intrinsics::from_info(&info, raw.rectified)
                    .with_context(|| yaml_path.display().to_string())?
            }
            None => file_intrinsics(&raw)?,
        };
        Ok(Camera {
            base_frame: frame_name(&raw.base_frame)?,
            intrinsics,
            pose: Pose::new(raw.translation, raw.rotation)?,
            rectified: raw.rectified,
            grid: grid(&raw.grid)?,
            cost: cost(&raw.cost)?,
        })
    }
}

/// The keys whose condition holds, in order.
fn keys_where<const N: usize>(keys: [(&'static str, bool); N]) -> Vec<&'static str> {
    keys.into_iter()
        .filter_map(|(k, c)| c.then_some(k))
        .collect()
}

fn frame_name(s: &str) -> Result<String> {
    let s = s.trim().trim_start_matches('/');
    if s.is_empty() {
        bail!("base_frame must name a frame (e.g. \"base_link\")");
    }
    Ok(s.to_string())
}

fn file_intrinsics(raw: &RawCamera) -> Result<Intrinsics> {
    let missing = keys_where([
        ("width", raw.width.is_none()),
        ("height", raw.height.is_none()),
        ("k", raw.k.is_none()),
    ]);
    if !missing.is_empty() {
        bail!(
            "missing {} (or camera_info = \"cam.yaml\")",
            missing.join(", ")
        );
    }
    let model = raw.distortion_model.as_deref().unwrap_or("none");
    // rectified frames have no distortion left: the file's K is the rectified camera's
    let d = if raw.rectified {
        Distortion::None
    } else {
        Distortion::new(model, raw.d.as_deref().unwrap_or(&[]))?
    };
    Intrinsics::new(
        raw.width.expect("checked"),
        raw.height.expect("checked"),
        raw.k.as_ref().expect("checked"),
        d,
    )
}

fn grid(g: &RawGrid) -> Result<Grid> {
    let r = g.resolution;
    if !(r.is_finite() && r > 0.0) {
        bail!("grid.resolution = {r}: must be a positive number of metres");
    }
    let cells = |name: &str, [lo, hi]: [f64; 2]| -> Result<usize> {
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            bail!("grid.{name} = [{lo}, {hi}]: need two finite numbers with LO < HI");
        }
        // an extent that is a whole number of cells up to rounding is that number
        let n = ((hi - lo) / r - 1e-9).ceil();
        if n > MAX_CELLS as f64 {
            bail!("grid.{name}: {n} cells of {r} m: more than {MAX_CELLS}");
        }
        Ok(n.max(1.0) as usize)
    };
    let (cols, rows) = (cells("x", g.x)?, cells("y", g.y)?);
    if rows * cols > MAX_CELLS {
        bail!(
            "grid of {rows} × {cols} = {} cells: more than {MAX_CELLS} (16 M); use a coarser resolution or a smaller extent",
            rows * cols
        );
    }
    if !g.ground_z.is_finite() {
        bail!("grid.ground_z = {}: must be a finite number", g.ground_z);
    }
    if !(g.max_range.is_finite() && g.max_range > 0.0) {
        bail!(
            "grid.max_range = {}: must be a positive number of metres",
            g.max_range
        );
    }
    Ok(Grid {
        resolution: r,
        x0: g.x[0],
        y0: g.y[0],
        rows,
        cols,
        ground_z: g.ground_z,
        max_range: g.max_range,
    })
}

fn cost(c: &RawCost) -> Result<CostRule> {
    if !(c.nonground.is_finite() && (0.0..=1.0).contains(&c.nonground)) {
        bail!("cost.nonground = {}: must be within 0..=1", c.nonground);
    }
    let scale = match &c.scale {
        RawScale::Range([lo, hi]) => format!("fixed:{lo},{hi}").parse::<Scale>(),
        RawScale::Name(s) => s.parse::<Scale>(),
    }
    .map_err(|e| anyhow!("cost.scale: {e:#}"))?;
    Ok(CostRule {
        nonground: c.nonground,
        scale,
    })
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCamera {
    base_frame: String,
    camera_info: Option<PathBuf>,
    width: Option<u32>,
    height: Option<u32>,
    k: Option<[f64; 9]>,
    distortion_model: Option<String>,
    d: Option<Vec<f64>>,
    translation: [f64; 3],
    rotation: [f64; 4],
    #[serde(default)]
    rectified: bool,
    grid: RawGrid,
    cost: RawCost,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawGrid {
    resolution: f64,
    x: [f64; 2],
    y: [f64; 2],
    #[serde(default)]
    ground_z: f64,
    max_range: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCost {
    nonground: f32,
    scale: RawScale,
}

/// `scale = [LO, HI]` or a name `--scale` takes (`"per-image"`, `"fixed:LO,HI"`).
#[derive(Deserialize)]
#[serde(untagged)]
enum RawScale {
    Range([f32; 2]),
    Name(String),
}

/// Reads a ROS `camera_calibration_parsers` YAML (what `camera_calibration` writes): image_width,
/// image_height, camera_matrix, distortion_model, distortion_coefficients, projection_matrix
/// (camera_name and rectification_matrix are read past). Parsed with `yaml-rust2`.
pub fn read_camera_info_yaml(path: &Path) -> Result<CameraInfo> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read camera_info", path.display()))?;
    parse_camera_info_yaml(&text).with_context(|| format!("{}", path.display()))
}

/// [`read_camera_info_yaml`] on text.
pub fn parse_camera_info_yaml(text: &str) -> Result<CameraInfo> {
    use yaml_rust2::{Yaml, YamlLoader};
    let docs = YamlLoader::load_from_str(text).map_err(|e| anyhow!("not YAML: {e}"))?;
    let Some(Yaml::Hash(map)) = docs.first() else {
        bail!("expected a YAML mapping (image_width, image_height, camera_matrix, …)");
    };
    const KEYS: [&str; 8] = [
        "image_width",
        "image_height",
        "camera_name",
        "camera_matrix",
        "distortion_model",
        "distortion_coefficients",
        "rectification_matrix",
        "projection_matrix",
    ];
    for k in map.keys() {
        match k.as_str() {
            Some(k) if KEYS.contains(&k) => {}
            _ => bail!("unknown key {k:?} (expected {})", KEYS.join(", ")),
        }
    }
    let get = |k: &str| map.get(&Yaml::String(k.into()));
    let size = |k: &str| -> Result<u32> {
        match get(k) {
            Some(Yaml::Integer(v)) if (1..=1 << 16).contains(v) => Ok(*v as u32),
            Some(v) => bail!("{k}: {v:?} is not a size in pixels"),
            None => bail!("missing {k}"),
        }
    };
    let matrix = |k: &str, rows: i64, cols: Option<i64>| -> Result<Vec<f64>> {
        let Some(Yaml::Hash(m)) = get(k) else {
            bail!("{k}: expected a mapping with rows, cols and data");
        };
        let int = |f: &str| match m.get(&Yaml::String(f.into())) {
            Some(Yaml::Integer(v)) => Ok(*v),
            other => Err(anyhow!("{k}.{f}: {other:?} is not an integer")),
        };
        let (r, c) = (int("rows")?, int("cols")?);
        if r != rows || cols.is_some_and(|n| n != c) {
            bail!("{k}: {r}×{c}, expected {rows}×{}", cols.unwrap_or(c));
        }
        let Some(Yaml::Array(data)) = m.get(&Yaml::String("data".into())) else {
            bail!("{k}.data: expected a list of numbers");
        };
        let data: Vec<f64> = data
            .iter()
            .map(|v| match v {
                Yaml::Real(_) => v.as_f64().ok_or_else(|| anyhow!("{k}.data: {v:?}")),
                Yaml::Integer(i) => Ok(*i as f64),
                _ => Err(anyhow!("{k}.data: {v:?} is not a number")),
            })
            .collect::<Result<_>>()?;
        if data.len() as i64 != r * c {
            bail!("{k}: {} numbers in data for {r}×{c}", data.len());
        }
        Ok(data)
    };
    let model = match get("distortion_model") {
        Some(Yaml::String(s)) => s.clone(),
        Some(v) => bail!("distortion_model: {v:?} is not a name"),
        None => bail!("missing distortion_model"),
    };
    let k = matrix("camera_matrix", 3, Some(3))?;
    let d = matrix("distortion_coefficients", 1, None)?;
    let p = match get("projection_matrix") {
        Some(_) => matrix("projection_matrix", 3, Some(4))?,
        // without P, the rectified camera is K's (P = K [I | 0])
        None => vec![
            k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0,
        ],
    };
    Ok(CameraInfo {
        width: size("image_width")?,
        height: size("image_height")?,
        distortion_model: model,
        d,
        k: k.try_into().expect("3×3"),
        p: p.try_into().expect("3×4"),
    })
}
