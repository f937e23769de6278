//! Any bytes as a token file (.npy or safetensors) end to end: the header parser, the shape and
//! data-size checks, and the first chunk's conversion to f32; and as a ground mask.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = travpro::pipeline::tokens::parse_npy_header(data);
    let dir = std::env::temp_dir().join(format!("travpro-fuzz-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    let p = dir.join("t.npy");
    if std::fs::write(&p, data).is_ok() {
        if let Ok(t) = travpro::pipeline::tokens::TokenFile::open(&p) {
            let mut out = Vec::new();
            let n = t.n_tokens().min(64);
            let _ = t.read_tokens(0, n, &mut out);
            assert_eq!(out.len(), n * t.channels());
            // the last chunk too, and one past the end (an error, not a panic)
            let _ = t.read_tokens(t.n_tokens() - n, n, &mut out);
            let _ = t.read_tokens(t.n_tokens(), 1, &mut out);
            let _ = t.read_tokens(usize::MAX, 2, &mut out);
        }
        if let Ok(m) = travpro::pipeline::tokens::read_mask(&p) {
            let _ = m.for_grid(&m.shape.clone(), "fuzz");
        }
    }
});
