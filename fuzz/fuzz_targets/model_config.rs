//! Any text as a packed model's `travpro` metadata (the model configuration): config validation,
//! the expected-tensor list, and the CPU-side plan sizing that `Student::new` runs before upload.
#![no_main]
use libfuzzer_sys::fuzz_target;
use travpro::model::{sizes, weights, ModelConfig};

fuzz_target!(|data: &[u8]| {
    let (batch, json) = match data.split_first() {
        Some((b, rest)) => (*b as usize + 1, rest),
        None => return,
    };
    if let Ok(c) = serde_json::from_slice::<ModelConfig>(json) {
        if c.validate().is_ok() {
            let _ = weights::expected_tensors(&c);
            let _ = (c.tokens(), c.cells());
            if let Ok(s) = sizes::plan_sizes(&c, batch, 4) {
                let _ = s.largest_activation();
            }
            let _ = sizes::check_fits(&c, 2, 1 << 27);
        }
    }
});
