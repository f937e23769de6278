//! The library's module graph has no cycles (ARCHITECTURE.md § Dependency rule): every `crate::…`
//! and `super::…` path outside comments and `#[cfg(test)]` code is an edge from the file that
//! names it to the deepest module it names; a module naming its own ancestor or descendant
//! (`mod.rs` re-exports, `super::` helpers of a parent) is not counted. No GPU.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// Module path ("model::lora") → source text, for every file under `src/` but `main.rs`.
fn modules(src: &Path) -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    for e in walkdir::WalkDir::new(src) {
        let e = e.unwrap();
        let p = e.path();
        if p.extension().and_then(|x| x.to_str()) != Some("rs") {
            continue;
        }
        let rel = p.strip_prefix(src).unwrap().with_extension("");
        let mut parts: Vec<String> = rel
            .components()
            .map(|c| c.as_os_str().to_string_lossy().into_owned())
            .collect();
        let last = parts.last().cloned().unwrap_or_default();
        if last == "main" {
            continue;
        }
        if last == "mod" || last == "lib" {
            parts.pop();
        }
        out.insert(parts.join("::"), std::fs::read_to_string(p).unwrap());
    }
    out
}

/// The source less comments and everything from the first `#[cfg(test)]` on.
fn code(text: &str) -> String {
    let text = text.split("#[cfg(test)]").next().unwrap_or("");
    let comment = regex::Regex::new(r"//[^\n]*").unwrap();
    comment.replace_all(text, "").into_owned()
}

fn edges(mods: &BTreeMap<String, String>) -> BTreeMap<String, BTreeSet<String>> {
    let path =
        regex::Regex::new(r"\b(crate|super)((?:::[A-Za-z_][A-Za-z0-9_]*)*)(?:::\{([^}]*)\})?")
            .unwrap();
    let mut out = BTreeMap::new();
    for (m, text) in mods {
        let me: Vec<&str> = m.split("::").filter(|s| !s.is_empty()).collect();
        let mut to = BTreeSet::new();
        for c in path.captures_iter(&code(text)) {
            let mut base: Vec<&str> = if &c[1] == "crate" {
                vec![]
            } else {
                // `super` is the parent of the module (of `a` for a/mod.rs, of `a::b` for a/b.rs)
                me[..me.len().saturating_sub(1)].to_vec()
            };
            base.extend(c[2].split("::").filter(|s| !s.is_empty()));
            let mut targets = vec![base.clone()];
            if let Some(group) = c.get(3) {
                for item in group.as_str().split(',') {
                    let first = item.trim().split("::").next().unwrap_or("").trim();
                    if !first.is_empty() {
                        let mut t = base.clone();
                        t.push(first);
                        targets.push(t);
                    }
                }
            }
            for t in targets {
                // the deepest module the path names
                let hit = (1..=t.len())
                    .rev()
                    .map(|n| t[..n].join("::"))
                    .find(|n| mods.contains_key(n));
                if let Some(h) = hit {
                    let related = h == *m
                        || m.starts_with(&format!("{h}::"))
                        || h.starts_with(&format!("{m}::"))
                        || m.is_empty();
                    if !related {
                        to.insert(h);
                    }
                }
            }
        }
        out.insert(m.clone(), to);
    }
    out
}

/// A cycle through `start`, if any, as the modules on it.
fn cycle_from(g: &BTreeMap<String, BTreeSet<String>>, start: &str) -> Option<Vec<String>> {
    let mut stack = vec![(start.to_string(), vec![start.to_string()])];
    let mut seen = BTreeSet::new();
    while let Some((v, trail)) = stack.pop() {
        for w in &g[&v] {
            if w == start {
                return Some(trail.clone());
            }
            if seen.insert(w.clone()) {
                let mut t = trail.clone();
                t.push(w.clone());
                stack.push((w.clone(), t));
            }
        }
    }
    None
}

/// The cycles of the crate whose sources are under `src` (its `crate::` paths are its own).
fn cycles_of(src: &Path) -> (BTreeMap<String, BTreeSet<String>>, Vec<Vec<String>>) {
    let g = edges(&modules(src));
    let cycles = g.keys().filter_map(|m| cycle_from(&g, m)).collect();
    (g, cycles)
}

#[test]
fn the_library_has_no_module_cycles() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    // travpro-core (gpu, ops, model, engine, overlay): its own crate, so `crate::` is its own
    let (g, cycles) = cycles_of(&root.join("core/src"));
    assert!(g.contains_key("model::lora") && g.contains_key("engine"));
    // the detector sees the edges it must see
    for to in ["model::lora", "model::weights", "model::tensor"] {
        assert!(g["model::load"].contains(to), "{:?}", g["model::load"]);
    }
    assert!(cycles.is_empty(), "travpro-core module cycles: {cycles:?}");
    // the travpro crate (pipeline, metrics) over it
    let (g, cycles) = cycles_of(&root.join("src"));
    assert!(g.contains_key("pipeline::engine") && g.contains_key("pipeline"));
    assert!(
        g["pipeline::engine"].contains("pipeline::evaluate"),
        "{:?}",
        g["pipeline::engine"]
    );
    assert!(cycles.is_empty(), "travpro module cycles: {cycles:?}");
}

#[test]
fn the_detector_finds_a_cycle() {
    let mut mods = BTreeMap::new();
    mods.insert("".to_string(), "pub mod a;".to_string());
    mods.insert("a".to_string(), "pub mod x; pub mod y;".to_string());
    mods.insert(
        "a::x".to_string(),
        "use super::y::Y; // crate::z".to_string(),
    );
    mods.insert(
        "a::y".to_string(),
        "use crate::a::{x::X, self};".to_string(),
    );
    let g = edges(&mods);
    assert_eq!(g["a::x"], BTreeSet::from(["a::y".to_string()]));
    assert_eq!(g["a::y"], BTreeSet::from(["a::x".to_string()]));
    assert!(cycle_from(&g, "a::x").is_some());
    mods.insert("a::y".to_string(), "// use super::x;".to_string());
    assert!(cycle_from(&edges(&mods), "a::x").is_none());
}
