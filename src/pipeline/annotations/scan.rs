//! Finding a source's images (walked, sorted, the half `select` keeps, before any file is read)
//! and reading them: a semantic image's label map is decoded once, its class pixels counted and
//! its non-ground mask written on the spot; an image-label image is opened for its header only.

use super::spec::{Half, Kind, Semantic, Source, Spec, Unlabelled, Values};
use crate::pipeline::inputs;
use crate::pipeline::pairs::{decode_mask, MaskImage};
use anyhow::{anyhow, bail, Context, Result};
use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

/// One image of a source: its path and (semantic) its label map's, both relative to the root,
/// `/`-separated; or (image labels) its label, the name of its folder.
#[derive(Clone, Debug)]
pub struct Listed {
    pub image: String,
    pub label: String,
}

/// `a/b/c.png` → ("a/b", "c", "png"): folder, stem, extension.
fn split(rel: &str) -> (&str, &str) {
    let (dir, file) = rel.rsplit_once('/').unwrap_or(("", rel));
    let stem = file.rsplit_once('.').map_or(file, |(s, _)| s);
    (dir, stem)
}

/// Every file below `root/images` with one of `exts`, as paths relative to the root, sorted by
/// path components; `skip` (the output folder) is never entered, travpro's own PNGs are left out.
fn walk(root: &Path, images: &str, exts: &[String], skip: &Path) -> Result<Vec<String>> {
    let top = root.join(images);
    if !top.is_dir() {
        bail!("{}: no such folder (`images` = {images:?})", top.display());
    }
    let mut found: Vec<PathBuf> = Vec::new();
    for entry in crate::pipeline::inputs::walk_sorted(&top, skip.canonicalize().ok()) {
        let e = entry.map_err(|e| anyhow!("walking {}: {e}", top.display()))?;
        let ext_ok = e
            .path()
            .extension()
            .and_then(|x| x.to_str())
            .is_some_and(|x| exts.contains(&x.to_ascii_lowercase()));
        if e.file_type().is_file() && ext_ok {
            found.push(
                e.path()
                    .strip_prefix(&top)
                    .unwrap_or(e.path())
                    .to_path_buf(),
            );
        }
    }
    found.sort();
    use rayon::prelude::*;
    let keep: Vec<bool> = found
        .par_iter()
        .map(|p| !inputs::is_travpro_output(&top.join(p)))
        .collect();
    Ok(found
        .into_iter()
        .zip(keep)
        .filter(|(_, k)| *k)
        .map(|(p, _)| {
            let below: Vec<String> = p
                .components()
                .map(|c| c.as_os_str().to_string_lossy().into_owned())
                .collect();
            let mut parts: Vec<String> = images
                .split('/')
                .filter(|s| !s.is_empty())
                .map(String::from)
                .collect();
            parts.extend(below);
            parts.join("/")
        })
        .collect())
}

fn select_half(v: Vec<Listed>, half: Half) -> Vec<Listed> {
    v.into_iter()
        .enumerate()
        .filter(|(i, _)| half.keeps(*i))
        .map(|(_, l)| l)
        .collect()
}

/// A semantic source's images with their label maps: files whose stem ends with `image_suffix`,
/// less every file that is the label map of another listed file (label maps beside the images).
fn list_semantic(spec: &Spec, src: &Source, sem: &Semantic, skip: &Path) -> Result<Vec<Listed>> {
    let prefix_len = src.images.len() + usize::from(!src.images.is_empty());
    let mut listed = Vec::new();
    for rel in walk(&spec.root, &src.images, &src.extensions, skip)? {
        let below = &rel[prefix_len..];
        let (dir, stem) = split(below);
        let Some(stem) = stem.strip_suffix(sem.image_suffix.as_str()) else {
            continue;
        };
        let label = sem.label.apply(dir, stem);
        listed.push(Listed { image: rel, label });
    }
    let labels: BTreeSet<&str> = listed.iter().map(|l| l.label.as_str()).collect();
    let images: BTreeSet<String> = listed
        .iter()
        .filter(|l| labels.contains(l.image.as_str()))
        .map(|l| l.image.clone())
        .collect();
    listed.retain(|l| !images.contains(&l.image));
    Ok(listed)
}

/// An image-label source's images, each labelled with the name of the folder it is in.
fn list_image_labels(spec: &Spec, src: &Source, skip: &Path) -> Result<Vec<Listed>> {
    let top_name = spec
        .root
        .join(&src.images)
        .canonicalize()
        .ok()
        .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .unwrap_or_default();
    Ok(walk(&spec.root, &src.images, &src.extensions, skip)?
        .into_iter()
        .map(|image| {
            let label = match image.rsplit_once('/') {
                Some((dir, _)) => dir.rsplit('/').next().unwrap_or(dir).to_string(),
                None => top_name.clone(),
            };
            Listed { image, label }
        })
        .collect())
}

/// A source's images, the half its `select` keeps, in path order.
pub fn list(spec: &Spec, src: &Source, skip: &Path) -> Result<Vec<Listed>> {
    let all = match &src.kind {
        Kind::Semantic(sem) => list_semantic(spec, src, sem, skip)?,
        Kind::ImageLabels => list_image_labels(spec, src, skip)?,
    };
    Ok(select_half(all, src.select))
}

/// `<name>/nonground/<image path with its extension replaced by .png>`.
pub fn mask_path(name: &str, image: &str) -> String {
    let (dir, stem) = split(image);
    if dir.is_empty() {
        format!("{name}/nonground/{stem}.png")
    } else {
        format!("{name}/nonground/{dir}/{stem}.png")
    }
}

/// An image's size from its header (PNG or JPEG, whatever the extension says); the error does
/// not repeat the path.
pub fn image_size(path: &Path) -> Result<(usize, usize)> {
    let r = image::ImageReader::open(path)
        .and_then(|r| r.with_guessed_format())
        .map_err(|e| anyhow!("cannot open: {e}"))?;
    let (w, h) = r
        .into_dimensions()
        .map_err(|e| anyhow!("not a readable image: {e}"))?;
    Ok((w as usize, h as usize))
}

/// How pixels become classes: a value's class index (`classes.len()` = unlabelled).
pub struct Lookup {
    n: usize,
    ids: Option<Vec<u16>>,
    colors: HashMap<[u8; 3], u16>,
    /// per class index (unlabelled last): 255 in the non-ground mask
    nonground: Vec<bool>,
}

impl Lookup {
    pub fn new(sem: &Semantic, unlabelled: Unlabelled) -> Lookup {
        let n = sem.classes.len();
        let mut ids = None;
        let mut colors = HashMap::new();
        for (i, c) in sem.classes.iter().enumerate() {
            match &c.values {
                Values::Ids(v) => {
                    let t = ids.get_or_insert_with(|| vec![n as u16; 1 << 16]);
                    for &x in v {
                        t[x as usize] = i as u16;
                    }
                }
                Values::Colors(v) => {
                    for &x in v {
                        colors.insert(x, i as u16);
                    }
                }
            }
        }
        let mut nonground = sem.nonground.clone();
        nonground.push(unlabelled == Unlabelled::Nonground);
        Lookup {
            n,
            ids,
            colors,
            nonground,
        }
    }

    /// Every pixel's class index.
    fn classes(&self, m: &MaskImage, label: &str) -> Result<Vec<u16>> {
        if let Some(t) = &self.ids {
            if !m.single_channel {
                bail!("label map {label}: a colour PNG, but this source's classes are label values (give `colors` for RGB label maps)");
            }
            return Ok(m.values.iter().map(|&v| t[v as usize]).collect());
        }
        let of = |c: &[u8; 3]| self.colors.get(c).copied().unwrap_or(self.n as u16);
        if let Some(rgb) = &m.rgb {
            let mut last = ([0u8; 3], of(&[0, 0, 0]));
            return Ok(rgb
                .iter()
                .map(|c| {
                    if *c != last.0 {
                        last = (*c, of(c));
                    }
                    last.1
                })
                .collect());
        }
        if let Some(pal) = &m.palette {
            let by_index: Vec<u16> = pal.iter().map(of).collect();
            return Ok(m.values.iter().map(|&v| by_index[v as usize]).collect());
        }
        bail!("label map {label}: this source's classes are colours, but the PNG is gray or 16-bit colour (an 8-bit RGB or palette PNG is needed)")
    }
}

/// What one semantic image gave: its pixel count and per class (unlabelled last) its pixels.
#[derive(Clone, Debug)]
pub struct Counts {
    pub pixels: u64,
    pub per_class: Vec<u64>,
}

/// An 8-bit gray PNG (255 = non-ground) carrying travpro's marks.
pub fn mask_png(width: usize, height: usize, data: &[u8]) -> Result<Vec<u8>> {
    let mut buf = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut buf, width as u32, height as u32);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Fast);
        let (k, v) = inputs::OVERLAY_MARK;
        enc.add_text_chunk(k.to_string(), format!("{v} {}", env!("CARGO_PKG_VERSION")))?;
        let (k, v) = inputs::NONGROUND_MASK_MARK;
        enc.add_text_chunk(k.to_string(), v.to_string())?;
        let mut w = enc.write_header()?;
        w.write_image_data(data)?;
        w.finish()?;
    }
    Ok(buf)
}

/// Reads one semantic image: header, label map (decoded once), class counts, and its mask
/// written to `mask` (absolute). An error is about the image and names other files by their
/// paths relative to the root.
pub fn scan_semantic(root: &Path, item: &Listed, lookup: &Lookup, mask: &Path) -> Result<Counts> {
    let (w, h) = image_size(&root.join(&item.image))?;
    let label = &item.label;
    let bytes = match std::fs::read(root.join(label)) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => bail!("no label map {label}"),
        Err(e) => bail!("label map {label}: cannot read: {e}"),
    };
    let m = decode_mask(&bytes, Path::new(label))?;
    if (m.width, m.height) != (w, h) {
        bail!(
            "label map {label} is {}x{}, the image is {w}x{h}",
            m.width,
            m.height
        );
    }
    let classes = lookup.classes(&m, label)?;
    drop(m);
    let mut per_class = vec![0u64; lookup.n + 1];
    let mut out = vec![0u8; w * h];
    for (o, &c) in out.iter_mut().zip(&classes) {
        per_class[c as usize] += 1;
        if lookup.nonground[c as usize] {
            *o = 255;
        }
    }
    if let Some(dir) = mask.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    crate::util::write_atomic(mask, &mask_png(w, h, &out)?)?;
    Ok(Counts {
        pixels: (w * h) as u64,
        per_class,
    })
}
