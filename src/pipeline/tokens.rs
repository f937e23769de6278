//! Token files for `travpro teacher`: a safetensors file (the tensor `tokens`, or its only tensor)
//! or a `.npy`, shaped [h, w, C] or [N, h, w, C], in f32, f16 or bf16 (safetensors) / f32, f16,
//! f64 (npy). Files are memory-mapped and converted to f32 a chunk of tokens at a time, so
//! reading never holds more than one chunk in f32 whatever the file size. Ground masks
//! (`.npy` bool or uint8, [h, w] or [N, h, w]) are read whole: they hold one byte per token.

use anyhow::{anyhow, bail, Context, Result};
use std::path::{Path, PathBuf};

/// Element type of a token file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dtype {
    F32,
    F16,
    BF16,
    F64,
}

impl Dtype {
    pub fn size(self) -> usize {
        match self {
            Dtype::F32 => 4,
            Dtype::F16 | Dtype::BF16 => 2,
            Dtype::F64 => 8,
        }
    }
}

/// A memory-mapped token file.
pub struct TokenFile {
    pub path: PathBuf,
    /// the tensor's name in messages (`tokens`, the single tensor's name, or `array` for .npy)
    pub tensor: String,
    /// [h, w, C] or [N, h, w, C]
    pub shape: Vec<usize>,
    pub dtype: Dtype,
    map: memmap2::Mmap,
    offset: usize,
}

/// A parsed `.npy` header: dtype string, shape, and where the data starts.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyHeader {
    pub descr: String,
    pub fortran_order: bool,
    pub shape: Vec<usize>,
    pub data_offset: usize,
}

/// Parses the header of a `.npy` file (format versions 1, 2 and 3).
pub fn parse_npy_header(bytes: &[u8]) -> Result<NpyHeader> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        bail!("not a .npy file (no \\x93NUMPY magic)");
    }
    let major = bytes[6];
    let (len, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                bail!("truncated .npy header");
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        v => bail!(".npy format version {v} is not supported (1, 2, 3)"),
    };
    let header = bytes
        .get(start..start + len)
        .ok_or_else(|| anyhow!("truncated .npy header"))?;
    let h = std::str::from_utf8(header).map_err(|_| anyhow!(".npy header is not text"))?;
    let value_after = |key: &str| -> Result<&str> {
        let i = h
            .find(&format!("'{key}'"))
            .ok_or_else(|| anyhow!(".npy header has no {key:?}: {h}"))?;
        let rest = &h[i + key.len() + 2..];
        let colon = rest
            .find(':')
            .ok_or_else(|| anyhow!(".npy header: no value for {key:?}"))?;
        Ok(rest[colon + 1..].trim_start())
    };
    let d = value_after("descr")?;
    let quote = d.chars().next().filter(|c| *c == '\'' || *c == '"');
    let descr = match quote {
        Some(q) => {
            let end = d[1..]
                .find(q)
                .ok_or_else(|| anyhow!(".npy header: unterminated descr"))?;
            d[1..1 + end].to_string()
        }
        None => bail!(".npy header: descr {d:?} is not a simple dtype string (structured arrays are not supported)"),
    };
    let fortran_order = value_after("fortran_order")?.starts_with("True");
    let s = value_after("shape")?;
    if !s.starts_with('(') {
        bail!(".npy header: shape is not a tuple: {s}");
    }
    let end = s
        .find(')')
        .ok_or_else(|| anyhow!(".npy header: unterminated shape"))?;
    let mut shape = Vec::new();
    for part in s[1..end]
        .split(',')
        .map(str::trim)
        .filter(|p| !p.is_empty())
    {
        let part = part.trim_end_matches('L');
        if shape.len() == crate::model::bounds::MAX_NPY_DIMS {
            bail!(
                ".npy header: shape has more than {} dimensions",
                crate::model::bounds::MAX_NPY_DIMS
            );
        }
        shape.push(
            part.parse::<usize>()
                .map_err(|_| anyhow!(".npy header: bad dimension {part:?} in shape"))?,
        );
    }
    Ok(NpyHeader {
        descr,
        fortran_order,
        shape,
        data_offset: start + len,
    })
}

fn npy_float(descr: &str) -> Result<Dtype> {
    Ok(match descr {
        "<f4" => Dtype::F32,
        "<f2" => Dtype::F16,
        "<f8" => Dtype::F64,
        other => bail!(
            "dtype {other:?} is not supported for tokens in .npy (little-endian f32 '<f4', f16 '<f2', \
             f64 '<f8'; bf16 tokens go in safetensors)"
        ),
    })
}

fn st_dtype(name: &str, d: safetensors::Dtype) -> Result<Dtype> {
    Ok(match d {
        safetensors::Dtype::F32 => Dtype::F32,
        safetensors::Dtype::F16 => Dtype::F16,
        safetensors::Dtype::BF16 => Dtype::BF16,
        safetensors::Dtype::F64 => Dtype::F64,
        other => bail!("tensor {name}: dtype {other:?} is not supported (f32, f16, bf16)"),
    })
}

fn map_file(path: &Path) -> Result<memmap2::Mmap> {
    let file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let len = file
        .metadata()
        .with_context(|| format!("reading {}", path.display()))?
        .len();
    if len == 0 {
        bail!("{}: empty file", path.display());
    }
    // SAFETY: read-only map; a concurrent truncation of the file is the only hazard, as with any
    // mmap reader.
    unsafe { memmap2::Mmap::map(&file) }.with_context(|| format!("mapping {}", path.display()))
}

impl TokenFile {
    /// Maps a token file and checks its header, shape and dtype (the data is read on demand).
    pub fn open(path: &Path) -> Result<TokenFile> {
        let what = path.display().to_string();
        let map = map_file(path)?;
        #[cfg(unix)]
        let _ = map.advise(memmap2::Advice::Sequential);
        let is_npy = map.starts_with(b"\x93NUMPY");
        let (tensor, shape, dtype, offset, nbytes) = if is_npy {
            let h = parse_npy_header(&map).with_context(|| what.clone())?;
            if h.fortran_order {
                bail!("{what}: Fortran-order .npy is not supported (save with C order)");
            }
            let dtype = npy_float(&h.descr).with_context(|| what.clone())?;
            let mut dims = h.shape.clone();
            dims.push(dtype.size());
            let nbytes = crate::model::bounds::checked_product(&what, &dims)?;
            ("array".to_string(), h.shape, dtype, h.data_offset, nbytes)
        } else {
            let st = safetensors::SafeTensors::deserialize(&map)
                .map_err(|e| anyhow!("{what}: neither a .npy nor a valid safetensors file: {e}"))?;
            let names = st.names();
            let name = if names.contains(&"tokens") {
                "tokens".to_string()
            } else if names.len() == 1 {
                names[0].to_string()
            } else {
                let mut ns: Vec<&str> = names.clone();
                ns.sort_unstable();
                bail!(
                    "{what}: no tensor named tokens among {} tensors ({}); name the token tensor `tokens`",
                    ns.len(),
                    ns.join(", ")
                );
            };
            let view = st
                .tensor(&name)
                .map_err(|e| anyhow!("{what}: tensor {name}: {e}"))?;
            let dtype = st_dtype(&name, view.dtype()).with_context(|| what.clone())?;
            let offset = view.data().as_ptr() as usize - map.as_ptr() as usize;
            (
                name,
                view.shape().to_vec(),
                dtype,
                offset,
                view.data().len(),
            )
        };
        if !(shape.len() == 3 || shape.len() == 4) || shape.contains(&0) {
            bail!(
                "{what}: tensor {tensor}: shape {shape:?}, expected [h, w, C] or [N, h, w, C] (no zero sizes)"
            );
        }
        let c = shape[shape.len() - 1];
        crate::model::bounds::check_range(
            &format!("{what}: tensor {tensor}: C (last dimension)"),
            c,
            1,
            crate::model::bounds::MAX_TOKEN_C,
        )?;
        // checked: a shape whose product passes 2⁶⁴ is an error, not a wrapped size
        let mut dims = shape.clone();
        dims.push(dtype.size());
        let need =
            crate::model::bounds::checked_product(&format!("{what}: tensor {tensor}"), &dims)?;
        if need != nbytes || offset.checked_add(nbytes).is_none_or(|end| end > map.len()) {
            bail!(
                "{what}: tensor {tensor}: shape {shape:?} needs {need} bytes of {dtype:?} but the file holds {}",
                map.len().saturating_sub(offset)
            );
        }
        Ok(TokenFile {
            path: path.to_path_buf(),
            tensor,
            shape,
            dtype,
            map,
            offset,
        })
    }

    /// C, the token width (last dimension).
    pub fn channels(&self) -> usize {
        self.shape[self.shape.len() - 1]
    }

    /// The shape without C: the output map's shape.
    pub fn grid_shape(&self) -> &[usize] {
        &self.shape[..self.shape.len() - 1]
    }

    pub fn n_tokens(&self) -> usize {
        self.grid_shape().iter().product()
    }

    /// Bytes of token data in the file.
    pub fn data_bytes(&self) -> u64 {
        (self.n_tokens() * self.channels() * self.dtype.size()) as u64
    }

    /// Replaces `out` with tokens `start..start + count` in f32.
    pub fn read_tokens(&self, start: usize, count: usize, out: &mut Vec<f32>) -> Result<()> {
        let c = self.channels();
        if start
            .checked_add(count)
            .is_none_or(|end| end > self.n_tokens())
        {
            bail!(
                "{}: tokens {start}..{} out of range ({} tokens)",
                self.path.display(),
                start.saturating_add(count),
                self.n_tokens()
            );
        }
        let size = self.dtype.size();
        let b0 = self.offset + start * c * size;
        let bytes = &self.map[b0..b0 + count * c * size];
        out.clear();
        out.reserve(count * c);
        match self.dtype {
            Dtype::F32 => out.extend(
                bytes
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            ),
            Dtype::F16 => out.extend(
                bytes
                    .chunks_exact(2)
                    .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32()),
            ),
            Dtype::BF16 => out.extend(
                bytes
                    .chunks_exact(2)
                    .map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32()),
            ),
            Dtype::F64 => out.extend(bytes.chunks_exact(8).map(|b| {
                f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32
            })),
        }
        // The converted chunk is all we keep: let the kernel drop the file's pages we read, so
        // the resident set stays at a chunk whatever the file size (the pages are clean and
        // file-backed; touching them again reads the file again).
        #[cfg(unix)]
        {
            // SAFETY: a read-only shared file mapping: MADV_DONTNEED only evicts clean pages,
            // and no reference into this range outlives this function.
            let _ = unsafe {
                self.map.unchecked_advise_range(
                    memmap2::UncheckedAdvice::DontNeed,
                    b0,
                    count * c * size,
                )
            };
        }
        Ok(())
    }
}

/// A ground mask: `true` for ground tokens, with the mask file's shape.
pub struct Mask {
    pub shape: Vec<usize>,
    pub ground: Vec<bool>,
}

/// Reads a `.npy` ground mask (bool `|b1` or uint8 `|u1`; nonzero = ground).
pub fn read_mask(path: &Path) -> Result<Mask> {
    let what = path.display().to_string();
    let bytes = std::fs::read(path).with_context(|| format!("reading ground mask {what}"))?;
    let h = parse_npy_header(&bytes).with_context(|| format!("ground mask {what}"))?;
    if h.descr != "|b1" && h.descr != "|u1" {
        bail!(
            "ground mask {what}: dtype {:?}, expected bool ('|b1') or uint8 ('|u1')",
            h.descr
        );
    }
    if h.fortran_order && h.shape.len() > 1 {
        bail!("ground mask {what}: Fortran-order .npy is not supported");
    }
    let n = crate::model::bounds::checked_product(&format!("ground mask {what}"), &h.shape)?;
    let end = h.data_offset.saturating_add(n);
    let data = bytes.get(h.data_offset..end).ok_or_else(|| {
        anyhow!(
            "ground mask {what}: shape {:?} but the file is truncated",
            h.shape
        )
    })?;
    Ok(Mask {
        shape: h.shape,
        ground: data.iter().map(|&b| b != 0).collect(),
    })
}

impl Mask {
    /// The mask per token of a grid `grid` ([h, w] or [N, h, w]): equal shapes, or an [h, w]
    /// mask shared by every frame of an [N, h, w] grid.
    pub fn for_grid(&self, grid: &[usize], what: &str) -> Result<Vec<bool>> {
        if self.shape == grid {
            return Ok(self.ground.clone());
        }
        if grid.len() == 3 && self.shape == grid[1..] {
            return Ok((0..grid[0])
                .flat_map(|_| self.ground.iter().copied())
                .collect());
        }
        bail!(
            "ground mask {what}: shape {:?}, expected {grid:?}{} (the tokens' shape without C)",
            self.shape,
            if grid.len() == 3 {
                format!(" or {:?}", &grid[1..])
            } else {
                String::new()
            }
        )
    }
}
