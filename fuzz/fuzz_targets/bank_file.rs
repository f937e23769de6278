//! Any bytes as a prototype bank file (complete, and partial as `fit-teacher` reads it).
#![no_main]
use libfuzzer_sys::fuzz_target;
use travpro::model::{teacher::Bank, weights::TensorFile};

fuzz_target!(|data: &[u8]| {
    if let Ok(f) = TensorFile::parse(data, "fuzz") {
        for complete in [true, false] {
            if let Ok(b) = Bank::from_tensors(&f.tensors, f.metadata.clone(), "fuzz", complete) {
                let _ = travpro::model::teacher::chunk_bound(1 << 16, b.k, b.c, 1 << 27);
            }
        }
    }
});
