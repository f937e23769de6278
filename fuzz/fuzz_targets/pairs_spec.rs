//! Any text as a `travpro pairs` spec: TOML → `spec::parse` (keys, bounds, classes or colours,
//! label templates, relations) → each source's relations expanded and checked
//! (`annotations::expand`) over a fixed label list, its label-value lookup built, a template
//! applied; and the text as one relation rule.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;
use travpro::pipeline::annotations::{expand, relations, scan, spec};

const LABELS: &[&str] = &[
    "dry_asphalt_smooth",
    "wet_asphalt_smooth",
    "water_asphalt_smooth",
    "dry_gravel",
    "ice",
    "fresh_snow",
    "a",
    "a_b_c_d",
];

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let _ = relations::parse_rule(text);
    let Ok(spec) = spec::parse(text, Path::new("/tmp/fuzz/pairs.toml")) else {
        return;
    };
    let labels: Vec<String> = LABELS.iter().map(|s| s.to_string()).collect();
    for src in &spec.sources {
        let _ = expand(src, &labels, spec.per_class_pair);
        if let spec::Kind::Semantic(sem) = &src.kind {
            let _ = scan::Lookup::new(sem, spec.unlabelled);
            let _ = sem.label.apply("a/b", "c_windshield_vis");
        }
        let _ = scan::mask_path(&src.name, "x/y.jpg");
    }
});
