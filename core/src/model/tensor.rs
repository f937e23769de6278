//! Host tensors: reading safetensors files (f32/f16/bf16 → f32) and the layer-index rule of
//! tensor names. Depends on nothing else in the model layer.

use anyhow::{anyhow, bail, Context, Result};
use safetensors::{Dtype, SafeTensors};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// A host tensor in f32.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl Tensor {
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Tensor {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        Tensor { shape, data }
    }
}

/// Named tensors and string metadata of one safetensors file.
pub struct TensorFile {
    pub tensors: BTreeMap<String, Tensor>,
    pub metadata: HashMap<String, String>,
}

fn to_f32(name: &str, dtype: Dtype, bytes: &[u8]) -> Result<Vec<f32>> {
    Ok(match dtype {
        Dtype::F32 => bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        Dtype::F16 => bytes
            .chunks_exact(2)
            .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        Dtype::BF16 => bytes
            .chunks_exact(2)
            .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        other => bail!("tensor {name}: dtype {other:?} is not supported (f32, f16, bf16)"),
    })
}

impl TensorFile {
    /// Parses a safetensors file held in memory.
    pub fn parse(bytes: &[u8], what: &str) -> Result<TensorFile> {
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| anyhow!("{what}: not a valid safetensors file: {e}"))?;
        let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| anyhow!("{what}: {e}"))?;
        let mut tensors = BTreeMap::new();
        for (name, view) in st.iter() {
            let data = to_f32(name, view.dtype(), view.data()).with_context(|| what.to_string())?;
            tensors.insert(name.to_string(), Tensor::new(view.shape().to_vec(), data));
        }
        Ok(TensorFile {
            tensors,
            metadata: meta.metadata().clone().unwrap_or_default(),
        })
    }

    /// Reads (memory-maps) and parses a safetensors file.
    pub fn read(path: &Path) -> Result<TensorFile> {
        let map = crate::util::map_file(path)?;
        TensorFile::parse(&map, &path.display().to_string())
    }
}

/// Byte offset of `layer.<digits>.` in a name, at its start or after a dot.
pub(crate) fn find_layer(name: &str) -> Option<usize> {
    let mut start = 0;
    while let Some(i) = name[start..].find("layer.") {
        let pos = start + i;
        let after = &name[pos + 6..];
        let digits = after.bytes().take_while(|b| b.is_ascii_digit()).count();
        if (pos == 0 || name.as_bytes()[pos - 1] == b'.')
            && digits > 0
            && after.as_bytes().get(digits) == Some(&b'.')
        {
            return Some(pos);
        }
        start = pos + 6;
    }
    None
}

/// `safetensors::serialize` with a reproducible header: safetensors writes the metadata map in
/// `HashMap` order, which differs from process to process, so the same model converted twice gave
/// different bytes. The header is written again with every object's keys sorted (the data and
/// its offsets, relative to the data section, are untouched; padded with spaces to 8 bytes, as
/// safetensors pads).
pub fn serialize<'a>(
    views: Vec<(String, safetensors::tensor::TensorView<'a>)>,
    metadata: HashMap<String, String>,
) -> Result<Vec<u8>> {
    let out = safetensors::serialize(views, Some(metadata))?;
    let n = u64::from_le_bytes(out[..8].try_into()?) as usize;
    let header: BTreeMap<String, serde_json::Value> = serde_json::from_slice(&out[8..8 + n])?;
    let sorted: BTreeMap<&String, BTreeMap<&String, &serde_json::Value>> = header
        .iter()
        .map(|(k, v)| {
            (
                k,
                v.as_object()
                    .map(|o| o.iter().collect())
                    .unwrap_or_default(),
            )
        })
        .collect();
    let mut json = serde_json::to_vec(&sorted)?;
    json.resize(json.len().div_ceil(8) * 8, b' ');
    let mut file = Vec::with_capacity(8 + json.len() + out.len() - 8 - n);
    file.extend_from_slice(&(json.len() as u64).to_le_bytes());
    file.extend_from_slice(&json);
    file.extend_from_slice(&out[8 + n..]);
    Ok(file)
}
