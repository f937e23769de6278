//! Any bytes as an .npy file: the token reader's header parser, then a token file over them.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = travpro::pipeline::tokens::parse_npy_header(data);
    // the whole reader: header, shape checks, chunked conversion
    let dir = std::env::temp_dir().join(format!("travpro-fuzz-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    let p = dir.join("t.npy");
    if std::fs::write(&p, data).is_ok() {
        if let Ok(t) = travpro::pipeline::tokens::TokenFile::open(&p) {
            let mut out = Vec::new();
            let n = t.n_tokens().min(64);
            let _ = t.read_tokens(0, n, &mut out);
        }
    }
});
