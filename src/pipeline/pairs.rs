//! Pair files (JSONL, one pair a line) and region masks.
//!
//! `{"pos": REGION, "neg": REGION, "relation": "soil>puddle"}` (`relation` optional), REGION one of
//! `{"image": P}` (whole image), `{"image": P, "mask": PNG, "label": L}` (pixels of a label map
//! equal to L; 8- or 16-bit PNG, palette indices for palette PNGs), `{"image": P, "mask": PNG}`
//! (non-zero pixels of a binary mask), `{"image": P, "point": [x, y]}` (one pixel, x right, y
//! down, in the original image). Paths are relative to the JSONL file.

use anyhow::{anyhow, bail, Context, Result};
use serde_json::Value;
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq)]
pub enum RegionKind {
    Whole,
    /// `label: None` = non-zero pixels of a binary mask.
    Mask {
        path: PathBuf,
        label: Option<u64>,
    },
    Point {
        x: u64,
        y: u64,
    },
}

#[derive(Clone, Debug, PartialEq)]
pub struct Region {
    pub image: PathBuf,
    pub kind: RegionKind,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Pair {
    /// 1-based line number in its file
    pub line: usize,
    pub pos: Region,
    pub neg: Region,
    pub relation: Option<String>,
}

/// A line that could not be used, with its number and why.
#[derive(Clone, Debug, PartialEq)]
pub struct LineError {
    pub file: PathBuf,
    pub line: usize,
    pub message: String,
}

impl std::fmt::Display for LineError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}: {}", self.file.display(), self.line, self.message)
    }
}

/// Where paths resolve: relative to the JSONL file, and (with `--root`) only inside `root`.
#[derive(Clone, Debug)]
pub struct Resolver {
    base: PathBuf,
    root: Option<PathBuf>,
}

/// `a/./b/../c` → `a/c`, without touching the file system.
fn lexical(p: &Path) -> PathBuf {
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            std::path::Component::CurDir => {}
            std::path::Component::ParentDir => {
                if !out.pop() {
                    out.push("..");
                }
            }
            other => out.push(other),
        }
    }
    out
}

impl Resolver {
    pub fn new(jsonl: &Path, root: Option<&Path>) -> Result<Resolver> {
        let root = match root {
            Some(r) => Some(
                r.canonicalize()
                    .with_context(|| format!("--root {}", r.display()))?,
            ),
            None => None,
        };
        Ok(Resolver {
            base: jsonl.parent().map(Path::to_path_buf).unwrap_or_default(),
            root,
        })
    }

    fn resolve(&self, p: &str) -> Result<PathBuf> {
        let q = Path::new(p);
        let full = if q.is_absolute() {
            q.to_path_buf()
        } else {
            self.base.join(q)
        };
        if let Some(root) = &self.root {
            // symlinks are followed when the file exists; `..` is resolved either way
            let real = full.canonicalize().unwrap_or_else(|_| {
                let abs = std::env::current_dir()
                    .map(|d| d.join(&full))
                    .unwrap_or_else(|_| full.clone());
                lexical(&abs)
            });
            if !real.starts_with(root) {
                bail!("{p:?} is outside the allowed root {}", root.display());
            }
        }
        Ok(full)
    }
}

fn string_field<'a>(v: &'a Value, key: &str) -> Result<&'a str> {
    match v.get(key) {
        Some(Value::String(s)) => Ok(s),
        Some(other) => bail!("\"{key}\" must be a string, found {other}"),
        None => bail!("missing \"{key}\""),
    }
}

/// Parses one REGION object.
pub fn parse_region(v: &Value, paths: &Resolver) -> Result<Region> {
    if !v.is_object() {
        bail!("a region must be an object, found {v}");
    }
    let image = paths.resolve(string_field(v, "image")?)?;
    let has = |k: &str| v.get(k).is_some();
    let kind = match (has("mask"), has("point")) {
        (true, true) => bail!("a region has either \"mask\" or \"point\", not both"),
        (false, true) => {
            let pt = v["point"]
                .as_array()
                .filter(|a| a.len() == 2)
                .ok_or_else(|| anyhow!("\"point\" must be [x, y]"))?;
            let coord = |c: &Value, name: &str| -> Result<u64> {
                let f = c
                    .as_f64()
                    .ok_or_else(|| anyhow!("\"point\" {name} must be a number, found {c}"))?;
                if !(f >= 0.0 && f.is_finite()) {
                    bail!("\"point\" {name} = {f} is outside the image");
                }
                if f >= u32::MAX as f64 {
                    bail!(
                        "\"point\" {name} = {f} is outside travpro's bound 0..{}",
                        u32::MAX
                    );
                }
                Ok(f.floor() as u64)
            };
            RegionKind::Point {
                x: coord(&pt[0], "x")?,
                y: coord(&pt[1], "y")?,
            }
        }
        (true, false) => {
            let path = paths.resolve(string_field(v, "mask")?)?;
            let label = match v.get("label") {
                None | Some(Value::Null) => None,
                Some(l) => {
                    let l = l.as_u64().ok_or_else(|| {
                        anyhow!("\"label\" must be a non-negative integer, found {l}")
                    })?;
                    if l > u16::MAX as u64 {
                        bail!("\"label\" = {l} is outside the bound 0..=65535 (PNG masks hold at most 16-bit values)");
                    }
                    Some(l)
                }
            };
            RegionKind::Mask { path, label }
        }
        (false, false) => {
            if has("label") {
                bail!("\"label\" needs a \"mask\"");
            }
            RegionKind::Whole
        }
    };
    Ok(Region { image, kind })
}

fn read_lines(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    String::from_utf8(bytes).map_err(|e| {
        anyhow!(
            "{}: not UTF-8 text (byte {})",
            path.display(),
            e.utf8_error().valid_up_to()
        )
    })
}

/// Non-empty lines with their 1-based numbers.
fn lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty())
}

/// Reads a pair file. Only an unreadable file is an error; bad lines come back in the second
/// value with their numbers, and the good lines are still used.
pub fn read_pairs(path: &Path) -> Result<(Vec<Pair>, Vec<LineError>)> {
    read_pairs_in(path, None)
}

/// [`read_pairs`], refusing paths outside `root` (`--root`).
pub fn read_pairs_in(path: &Path, root: Option<&Path>) -> Result<(Vec<Pair>, Vec<LineError>)> {
    let base = Resolver::new(path, root)?;
    Ok(parse_pairs(&read_lines(path)?, path, &base))
}

/// Parses the text of a pair file (`file` names it in errors).
pub fn parse_pairs(content: &str, file: &Path, base: &Resolver) -> (Vec<Pair>, Vec<LineError>) {
    let path = file;
    let mut pairs = Vec::new();
    let mut errors = Vec::new();
    for (line, text) in lines(content) {
        let parsed = (|| -> Result<Pair> {
            let v: Value = serde_json::from_str(text).map_err(|e| anyhow!("bad JSON: {e}"))?;
            let pos = parse_region(
                v.get("pos").ok_or_else(|| anyhow!("missing \"pos\""))?,
                base,
            )
            .context("\"pos\"")?;
            let neg = parse_region(
                v.get("neg").ok_or_else(|| anyhow!("missing \"neg\""))?,
                base,
            )
            .context("\"neg\"")?;
            let relation = match v.get("relation") {
                None | Some(Value::Null) => None,
                Some(Value::String(s)) => Some(s.clone()),
                Some(other) => bail!("\"relation\" must be a string, found {other}"),
            };
            Ok(Pair {
                line,
                pos,
                neg,
                relation,
            })
        })();
        match parsed {
            Ok(p) => pairs.push(p),
            Err(e) => errors.push(LineError {
                file: path.to_path_buf(),
                line,
                message: format!("{e:#}"),
            }),
        }
    }
    (pairs, errors)
}

/// One line of a non-ground file: `{"image": P, "mask": PNG}`, non-zero = non-ground.
#[derive(Clone, Debug, PartialEq)]
pub struct NonGround {
    pub line: usize,
    pub image: PathBuf,
    pub mask: PathBuf,
}

pub fn read_nonground(path: &Path) -> Result<(Vec<NonGround>, Vec<LineError>)> {
    read_nonground_in(path, None)
}

/// [`read_nonground`], refusing paths outside `root`.
pub fn read_nonground_in(
    path: &Path,
    root: Option<&Path>,
) -> Result<(Vec<NonGround>, Vec<LineError>)> {
    let base = Resolver::new(path, root)?;
    let content = read_lines(path)?;
    let mut out = Vec::new();
    let mut errors = Vec::new();
    for (line, text) in lines(&content) {
        let parsed = (|| -> Result<NonGround> {
            let v: Value = serde_json::from_str(text).map_err(|e| anyhow!("bad JSON: {e}"))?;
            Ok(NonGround {
                line,
                image: base.resolve(string_field(&v, "image")?)?,
                mask: base.resolve(string_field(&v, "mask")?)?,
            })
        })();
        match parsed {
            Ok(n) => out.push(n),
            Err(e) => errors.push(LineError {
                file: path.to_path_buf(),
                line,
                message: format!("{e:#}"),
            }),
        }
    }
    Ok((out, errors))
}

/// A mask PNG's raw samples: `values[y·width + x]` is the gray value, palette index, or (for
/// colour masks) the largest channel. No scaling: an 8-bit label 3 reads 3.
pub struct MaskImage {
    pub width: usize,
    pub height: usize,
    pub values: Vec<u16>,
    /// true when the values are labels (gray or palette), false for colour images
    pub single_channel: bool,
}

pub fn read_mask(path: &Path) -> Result<MaskImage> {
    let bytes =
        std::fs::read(path).with_context(|| format!("mask {}: cannot open", path.display()))?;
    decode_mask(&bytes, path)
}

/// [`read_mask`] on bytes in memory (`path` names it in errors).
pub fn decode_mask(bytes: &[u8], path: &Path) -> Result<MaskImage> {
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::IDENTITY);
    let mut reader = dec
        .read_info()
        .map_err(|e| anyhow!("mask {}: not a readable PNG: {e}", path.display()))?;
    let info = reader.info();
    let (width, height) = (info.width as usize, info.height as usize);
    let (color, depth) = reader.output_color_type();
    let channels = color.samples();
    let bits = depth as u8 as usize;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| anyhow!("mask {}: image too large", path.display()))?;
    if size > 1 << 30 {
        bail!("mask {}: {}x{} is too large", path.display(), width, height);
    }
    let mut buf = vec![0u8; size];
    let frame = reader
        .next_frame(&mut buf)
        .map_err(|e| anyhow!("mask {}: cannot decode: {e}", path.display()))?;
    let line = frame.line_size;
    let mut values = vec![0u16; width * height];
    let sample = |row: &[u8], i: usize| -> u16 {
        match bits {
            16 => u16::from_be_bytes([row[2 * i], row[2 * i + 1]]),
            8 => row[i] as u16,
            b => {
                let per = 8 / b;
                let byte = row[i / per];
                let shift = 8 - b * (i % per + 1);
                ((byte >> shift) & ((1u8 << b) - 1)) as u16
            }
        }
    };
    let color_channels = match color {
        png::ColorType::Grayscale | png::ColorType::Indexed => 1,
        png::ColorType::GrayscaleAlpha => 1, // alpha ignored
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 3,
    };
    for y in 0..height {
        let row = &buf[y * line..(y + 1) * line];
        for x in 0..width {
            let mut v = 0u16;
            for c in 0..color_channels {
                v = v.max(sample(row, x * channels + c));
            }
            values[y * width + x] = v;
        }
    }
    Ok(MaskImage {
        width,
        height,
        values,
        single_channel: color_channels == 1,
    })
}

impl MaskImage {
    /// Pixels equal to `label` (a label map), or non-zero (a binary mask).
    pub fn select(&self, label: Option<u64>, path: &Path) -> Result<Vec<bool>> {
        match label {
            Some(l) => {
                if !self.single_channel {
                    bail!(
                        "mask {}: a label map must be a gray or palette PNG",
                        path.display()
                    );
                }
                Ok(self.values.iter().map(|&v| v as u64 == l).collect())
            }
            None => Ok(self.values.iter().map(|&v| v != 0).collect()),
        }
    }
}

/// The region's pixel mask at the image's size (`width`×`height`).
pub fn region_mask(region: &Region, width: usize, height: usize) -> Result<Vec<bool>> {
    match &region.kind {
        RegionKind::Whole => Ok(vec![true; width * height]),
        RegionKind::Point { x, y } => {
            let (x, y) = (*x as usize, *y as usize);
            if x >= width || y >= height {
                bail!(
                    "point [{x}, {y}] is outside the {width}x{height} image {}",
                    region.image.display()
                );
            }
            let mut m = vec![false; width * height];
            m[y * width + x] = true;
            Ok(m)
        }
        RegionKind::Mask { path, label } => {
            let mask = read_mask(path)?;
            if (mask.width, mask.height) != (width, height) {
                bail!(
                    "mask {} is {}x{}, its image {} is {}x{} (a mask must have the image's size)",
                    path.display(),
                    mask.width,
                    mask.height,
                    region.image.display(),
                    width,
                    height
                );
            }
            mask.select(*label, path)
        }
    }
}
