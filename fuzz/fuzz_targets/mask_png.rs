//! Any bytes as a mask PNG (raw labels, palettes, 1–16 bit).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let p = std::path::Path::new("fuzz.png");
    if let Ok(m) = travpro::pipeline::pairs::decode_mask(data, p) {
        let _ = m.select(None, p);
        let _ = m.select(Some(1), p);
    }
});
