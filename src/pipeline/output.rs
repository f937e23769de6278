//! Writing the maps: `.npy` arrays (f32, C order, through `npyz`) and the `.png` overlay a person
//! reads at a glance. Every file is written atomically (temporary file + rename).

use crate::model::Maps;
use crate::util::write_atomic;
use anyhow::{bail, Result};
use image::RgbImage;
use std::path::Path;

// the overlay renderer (colours, legend, upsampling) is travpro-core's, shared with the web build
pub use travpro_core::overlay::*;

/// What `score --save` writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct SaveSet {
    pub preference: bool,
    pub nonground: bool,
    pub png: bool,
    pub features: bool,
    /// π and d on the ground grid (`--camera`): `.bev.preference.npy`, `.bev.nonground.npy`
    pub bev: bool,
    /// the OccupancyGrid cost (`--camera`): `.costmap.npy` (int8) and `.costmap.png`
    pub costmap: bool,
}

impl SaveSet {
    pub fn parse(list: &str) -> Result<SaveSet> {
        let mut s = SaveSet::default();
        for item in list.split(',').map(str::trim).filter(|x| !x.is_empty()) {
            match item {
                "preference" => s.preference = true,
                "nonground" => s.nonground = true,
                "png" => s.png = true,
                "features" => s.features = true,
                "bev" => s.bev = true,
                "costmap" => s.costmap = true,
                other => bail!(
                    "--save: unknown output {other:?} (preference, nonground, png, features, bev, costmap)"
                ),
            }
        }
        if s == SaveSet::default() {
            bail!("--save: nothing to save");
        }
        Ok(s)
    }
}

impl std::str::FromStr for SaveSet {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<SaveSet> {
        SaveSet::parse(s)
    }
}

/// An f32 `.npy` file's bytes.
pub fn npy_bytes(shape: &[usize], data: &[f32]) -> Result<Vec<u8>> {
    typed_npy_bytes(shape, data)
}

/// An int8 `.npy` file's bytes (the costmap: OccupancyGrid's data).
pub fn npy_bytes_i8(shape: &[usize], data: &[i8]) -> Result<Vec<u8>> {
    typed_npy_bytes(shape, data)
}

fn typed_npy_bytes<T: npyz::AutoSerialize + Copy>(shape: &[usize], data: &[T]) -> Result<Vec<u8>> {
    use npyz::WriterBuilder;
    let mut buf = Vec::new();
    {
        let shape: Vec<u64> = shape.iter().map(|&s| s as u64).collect();
        let mut w = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&shape)
            .writer(&mut buf)
            .begin_nd()?;
        w.extend(data.iter().copied())?;
        w.finish()?;
    }
    Ok(buf)
}

pub fn write_npy(path: &Path, shape: &[usize], data: &[f32]) -> Result<()> {
    write_atomic(path, &npy_bytes(shape, data)?)
}

/// Writes an RGB PNG with the overlay mark ([`super::inputs::OVERLAY_MARK`]), so directory walks
/// never take an overlay for an input photo.
pub fn write_png(path: &Path, img: &RgbImage) -> Result<()> {
    write_atomic(path, &png_bytes(img)?)
}

/// The PNG file [`write_png`] writes, in memory (`--mcap-out` puts it in a bag).
pub fn png_bytes(img: &RgbImage) -> Result<Vec<u8>> {
    marked_png(img.width(), img.height(), png::ColorType::Rgb, img.as_raw())
}

/// An 8-bit gray PNG with the overlay mark: the studio's region masks (0 outside, 255 inside),
/// which walks then skip as travpro's own files.
pub fn mask_png_bytes(width: u32, height: u32, values: &[u8]) -> Result<Vec<u8>> {
    marked_png(width, height, png::ColorType::Grayscale, values)
}

fn marked_png(width: u32, height: u32, color: png::ColorType, data: &[u8]) -> Result<Vec<u8>> {
    let mut buf = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut buf, width, height);
        enc.set_color(color);
        enc.set_depth(png::BitDepth::Eight);
        let (k, v) = super::inputs::OVERLAY_MARK;
        enc.add_text_chunk(k.to_string(), format!("{v} {}", env!("CARGO_PKG_VERSION")))?;
        let mut w = enc.write_header()?;
        w.write_image_data(data)?;
        w.finish()?;
    }
    Ok(buf)
}

impl SaveSet {
    /// The file suffixes this set writes.
    pub fn kinds(&self) -> Vec<&'static str> {
        let mut k = Vec::new();
        if self.preference {
            k.push(".preference.npy");
        }
        if self.nonground {
            k.push(".nonground.npy");
        }
        if self.features {
            k.push(".features.npy");
        }
        if self.png {
            k.push(".png");
        }
        if self.bev {
            k.extend([".bev.preference.npy", ".bev.nonground.npy"]);
        }
        if self.costmap {
            k.extend([".costmap.npy", ".costmap.png"]);
        }
        k
    }

    /// Whether a ground projection (`--camera`) is needed.
    pub fn needs_camera(&self) -> bool {
        self.bev || self.costmap
    }
}

/// `stem` + `kind`: `maps/a` + `.png` → `maps/a.png`.
pub fn with_kind(stem: &Path, kind: &str) -> std::path::PathBuf {
    let mut s = stem.as_os_str().to_owned();
    s.push(kind);
    std::path::PathBuf::from(s)
}

/// Writes the requested outputs of the image's own grid next to `stem` (`stem.preference.npy`,
/// …); the ground grid's (`bev`, `costmap`) are `pipeline::bev::write_files`'.
pub fn write_all(
    stem: &Path,
    save: SaveSet,
    original: &RgbImage,
    maps: &Maps,
    channels: usize,
    overlay: &OverlayOptions,
) -> Result<()> {
    if let Some(parent) = stem.parent() {
        std::fs::create_dir_all(parent)
            .map_err(|e| anyhow::anyhow!("{}: cannot create directory: {e}", parent.display()))?;
    }
    let name = |kind: &str| with_kind(stem, kind);
    let grid = [maps.grid_h, maps.grid_w];
    if save.preference {
        write_npy(&name(".preference.npy"), &grid, &maps.preference)?;
    }
    if save.nonground {
        write_npy(&name(".nonground.npy"), &grid, &maps.nonground)?;
    }
    if save.features {
        let f = maps.features.as_deref().unwrap_or(&[]);
        write_npy(
            &name(".features.npy"),
            &[maps.grid_h, maps.grid_w, channels],
            f,
        )?;
    }
    if save.png {
        write_png(&name(".png"), &overlay_with(original, maps, overlay))?;
    }
    Ok(())
}

/// The header of a v1.0 little-endian f32 C-order `.npy` file, padded to 64 bytes as numpy does.
pub fn npy_header_f32(shape: &[usize]) -> Vec<u8> {
    let dims = match shape.len() {
        0 => "()".to_string(),
        1 => format!("({},)", shape[0]),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut dict = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {dims}, }}");
    let unpadded = 10 + dict.len() + 1;
    dict.push_str(&" ".repeat(unpadded.div_ceil(64) * 64 - unpadded));
    dict.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out
}

/// An f32 `.npy` written a chunk at a time into a temporary file next to `path` and renamed into
/// place by [`NpyStream::finish`] once every element has arrived, so memory stays at one chunk
/// and a failed run leaves no partial file (the temporary file is removed on drop).
pub struct NpyStream {
    path: std::path::PathBuf,
    tmp: std::path::PathBuf,
    file: Option<std::io::BufWriter<std::fs::File>>,
    expected: usize,
    written: usize,
}

impl NpyStream {
    pub fn create(path: &Path, shape: &[usize]) -> Result<NpyStream> {
        use std::io::Write;
        let dir = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
        let f = std::fs::File::create(&tmp)
            .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", path.display()))?;
        let mut s = NpyStream {
            path: path.to_path_buf(),
            tmp,
            file: Some(std::io::BufWriter::with_capacity(1 << 20, f)),
            expected: shape.iter().product(),
            written: 0,
        };
        if let Some(w) = s.file.as_mut() {
            w.write_all(&npy_header_f32(shape))
                .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", s.path.display()))?;
        }
        Ok(s)
    }

    pub fn write(&mut self, data: &[f32]) -> Result<()> {
        use std::io::Write;
        if self.written + data.len() > self.expected {
            bail!(
                "{}: {} elements written, more than the shape's {}",
                self.path.display(),
                self.written + data.len(),
                self.expected
            );
        }
        let w = self.file.as_mut().expect("NpyStream used after finish");
        // .npy '<f4' is little-endian: the byte order of every target wgpu runs on
        w.write_all(bytemuck::cast_slice(data))
            .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", self.path.display()))?;
        self.written += data.len();
        Ok(())
    }

    /// Flushes and renames the file into place; an error if fewer elements than the shape holds
    /// were written.
    pub fn finish(mut self) -> Result<()> {
        if self.written != self.expected {
            bail!(
                "{}: {} of {} elements written",
                self.path.display(),
                self.written,
                self.expected
            );
        }
        let w = self.file.take().expect("NpyStream finished twice");
        let res = w
            .into_inner()
            .map_err(|e| anyhow::anyhow!("cannot write {}: {}", self.path.display(), e.error()))
            .and_then(|f| {
                f.sync_data().ok();
                drop(f);
                std::fs::rename(&self.tmp, &self.path)
                    .map_err(|e| anyhow::anyhow!("renaming into {}: {e}", self.path.display()))
            });
        if res.is_err() {
            let _ = std::fs::remove_file(&self.tmp);
        }
        res
    }
}

impl Drop for NpyStream {
    fn drop(&mut self) {
        if self.file.take().is_some() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}
