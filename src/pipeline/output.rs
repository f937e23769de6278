//! Writing the maps: `.npy` arrays (f32, C order, through `npyz`) and the `.png` overlay a person
//! reads at a glance. Every file is written atomically (temporary file + rename).

use crate::model::Maps;
use crate::util::write_atomic;
use anyhow::{bail, Result};
use image::{Rgb, RgbImage};
use std::path::Path;

/// What `score --save` writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct SaveSet {
    pub preference: bool,
    pub nonground: bool,
    pub png: bool,
    pub features: bool,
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
                other => {
                    bail!("--save: unknown output {other:?} (preference, nonground, png, features)")
                }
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

/// Bilinear (align_corners = false) upsampling of a [gh, gw] map to [h, w].
pub fn upsample(map: &[f32], gh: usize, gw: usize, h: usize, w: usize) -> Vec<f32> {
    let mut out = vec![0f32; h * w];
    let src = |y: usize, len: usize, out_len: usize| -> (usize, usize, f32) {
        let s = ((y as f32 + 0.5) * len as f32 / out_len as f32 - 0.5).max(0.0);
        let i0 = (s.floor() as usize).min(len - 1);
        let i1 = (i0 + 1).min(len - 1);
        (i0, i1, s - i0 as f32)
    };
    for y in 0..h {
        let (y0, y1, fy) = src(y, gh, h);
        for x in 0..w {
            let (x0, x1, fx) = src(x, gw, w);
            let top = map[y0 * gw + x0] * (1.0 - fx) + map[y0 * gw + x1] * fx;
            let bot = map[y1 * gw + x0] * (1.0 - fx) + map[y1 * gw + x1] * fx;
            out[y * w + x] = top * (1.0 - fy) + bot * fy;
        }
    }
    out
}

/// The overlay: preference (min–max scaled per image, since only its order matters) upsampled to
/// the image size in a dark-to-yellow colour map (viridis) blended over the photo; cells with
/// π > 0.5 (non-ground) tinted red.
pub fn overlay(img: &RgbImage, maps: &Maps) -> RgbImage {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let (gh, gw) = (maps.grid_h, maps.grid_w);
    let d = upsample(&maps.preference, gh, gw, h, w);
    let pi = upsample(&maps.nonground, gh, gw, h, w);
    let (lo, hi) = d
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    let span = if hi > lo { hi - lo } else { 1.0 };
    let mut out = RgbImage::new(w as u32, h as u32);
    for (i, (px, o)) in img.pixels().zip(out.pixels_mut()).enumerate() {
        let c = colorous::VIRIDIS.eval_continuous(((d[i] - lo) / span).clamp(0.0, 1.0) as f64);
        let mut rgb = [c.r as f32, c.g as f32, c.b as f32];
        if pi[i] > 0.5 {
            rgb = [230.0, 30.0, 30.0];
        }
        let a = 0.6;
        *o = Rgb([0, 1, 2].map(|k| {
            (a * rgb[k] + (1.0 - a) * px[k] as f32)
                .round()
                .clamp(0.0, 255.0) as u8
        }));
    }
    out
}

pub fn write_png(path: &Path, img: &RgbImage) -> Result<()> {
    let mut buf = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut buf), image::ImageFormat::Png)?;
    write_atomic(path, &buf)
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
        k
    }
}

/// Writes the requested outputs for one image next to `stem` (`stem.preference.npy`, …).
pub fn write_all(
    stem: &Path,
    save: SaveSet,
    original: &RgbImage,
    maps: &Maps,
    channels: usize,
) -> Result<()> {
    if let Some(parent) = stem.parent() {
        std::fs::create_dir_all(parent)
            .map_err(|e| anyhow::anyhow!("{}: cannot create directory: {e}", parent.display()))?;
    }
    let name = |kind: &str| {
        let mut s = stem.as_os_str().to_owned();
        s.push(kind);
        std::path::PathBuf::from(s)
    };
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
        write_png(&name(".png"), &overlay(original, maps))?;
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
            .map_err(|e| anyhow::anyhow!("creating {}: {e}", tmp.display()))?;
        let mut s = NpyStream {
            path: path.to_path_buf(),
            tmp,
            file: Some(std::io::BufWriter::with_capacity(1 << 20, f)),
            expected: shape.iter().product(),
            written: 0,
        };
        if let Some(w) = s.file.as_mut() {
            w.write_all(&npy_header_f32(shape))
                .map_err(|e| anyhow::anyhow!("writing {}: {e}", s.tmp.display()))?;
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
            .map_err(|e| anyhow::anyhow!("writing {}: {e}", self.tmp.display()))?;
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
            .map_err(|e| anyhow::anyhow!("writing {}: {}", self.tmp.display(), e.error()))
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
