//! Small shared helpers.

use anyhow::{Context, Result};
use std::io::Write;
use std::path::Path;

/// A file's bytes, read-only: memory-mapped natively (a multi-GB checkpoint is not copied);
/// read into memory on wasm32, where a browser has no files (the call fails there: the web
/// build loads models and sites from bytes).
pub fn map_file(path: &Path) -> Result<impl std::ops::Deref<Target = [u8]>> {
    #[cfg(not(target_arch = "wasm32"))]
    {
        let file =
            std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
        // SAFETY: the map is read-only; a concurrent truncation of the file is the only hazard,
        // as with any mmap reader (callers drop it before they return)
        unsafe { memmap2::Mmap::map(&file) }.with_context(|| format!("reading {}", path.display()))
    }
    #[cfg(target_arch = "wasm32")]
    {
        std::fs::read(path).with_context(|| format!("reading {}", path.display()))
    }
}

/// Writes `bytes` to `path` atomically: a temporary file in the same directory, then a rename,
/// so a killed process never leaves a truncated file behind.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    if !dir.is_dir() {
        anyhow::bail!(
            "cannot write {}: the directory {} does not exist",
            path.display(),
            dir.display()
        );
    }
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    let res = (|| {
        // errors name the file asked for; the temporary file is an implementation detail
        let mut f = std::fs::File::create(&tmp)
            .with_context(|| format!("cannot write {}", path.display()))?;
        f.write_all(bytes)
            .with_context(|| format!("cannot write {}", path.display()))?;
        f.sync_data().ok();
        std::fs::rename(&tmp, path).with_context(|| format!("renaming into {}", path.display()))
    })();
    if res.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    res
}
