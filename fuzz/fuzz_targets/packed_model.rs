//! Any bytes as a packed model or a site file: an error, never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = travpro::model::StudentWeights::parse_packed(data, "fuzz");
    let _ = travpro::model::weights::TensorFile::parse(data, "fuzz");
});
