//! Any text as a pair file (JSONL), with and without --root.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;
use travpro::pipeline::pairs::{parse_pairs, Resolver};

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        let file = Path::new("/tmp/fuzz/pairs.jsonl");
        if let Ok(r) = Resolver::new(file, None) {
            let _ = parse_pairs(text, file, &r);
        }
        if let Ok(r) = Resolver::new(file, Some(Path::new("/tmp"))) {
            let _ = parse_pairs(text, file, &r);
        }
    }
});
