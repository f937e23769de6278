//! Any bytes as heads.safetensors (tensors and the grid/image metadata) for a small backbone.
#![no_main]
use libfuzzer_sys::fuzz_target;
use travpro::model::BackboneConfig;

fuzz_target!(|data: &[u8]| {
    let backbone = BackboneConfig::from_hf_json(
        r#"{"hidden_size": 96, "num_attention_heads": 2, "num_hidden_layers": 2}"#,
    )
    .expect("a valid config");
    let dir = std::env::temp_dir().join(format!("travpro-fuzz-heads-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    let p = dir.join("heads.safetensors");
    if std::fs::write(&p, data).is_ok() {
        if let Ok((h, _)) = travpro::model::load::read_heads(&p, &backbone) {
            let _ = h.grid_h * h.grid_w;
        }
    }
});
