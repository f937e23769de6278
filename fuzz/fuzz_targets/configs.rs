//! Any text as transformers' config.json or PEFT's adapter_config.json.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        if let Ok(c) = travpro::model::BackboneConfig::from_hf_json(text) {
            let _ = c.head_dim();
        }
        if let Ok(l) = travpro::model::lora::LoraConfig::from_json(text) {
            let _ = l.scaling("model.layer.1.attention.q_proj");
        }
    }
});
