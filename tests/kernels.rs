//! Every kernel travpro builds (`ops::catalog`, what `travpro kernels --dump` writes): the set is
//! the checked-in list `tests/kernels.txt`, the keys are unique, each module parses, validates
//! and, with its override constants applied, writes SPIR-V in naga; and each kernel's uniform
//! `struct Params` (reflected by naga) has the size, member names, offsets and scalar types of
//! the Rust struct the op declares with `uniform!`. The builder refuses undecided sections,
//! unused defines and leftover placeholders.

mod common;

use std::collections::BTreeSet;
use travpro::ops::linear::{self, Epilogue, Precision, Tile};
use travpro::ops::{self, Access, KernelSource};

fn parse(key: &str, src: &str) -> (naga::Module, naga::valid::ModuleInfo) {
    let module = naga::front::wgsl::parse_str(src)
        .unwrap_or_else(|e| panic!("{key} does not parse:\n{}", e.emit_to_string(src)));
    let info = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    )
    .validate(&module)
    .unwrap_or_else(|e| panic!("{key} does not validate:\n{}", e.emit_to_string(src)));
    (module, info)
}

#[test]
fn catalog_matches_the_checked_in_list() {
    let keys: Vec<String> = ops::catalog().iter().map(|k| k.key()).collect();
    assert!(keys.len() > 50, "{} kernels", keys.len());
    let unique: BTreeSet<&String> = keys.iter().collect();
    assert_eq!(unique.len(), keys.len(), "duplicate kernel keys");
    let listed = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/kernels.txt"),
    )
    .unwrap();
    let listed: BTreeSet<&str> = listed.lines().filter(|l| !l.is_empty()).collect();
    let have: BTreeSet<&str> = keys.iter().map(|k| k.as_str()).collect();
    let missing: Vec<_> = listed.difference(&have).collect();
    let extra: Vec<_> = have.difference(&listed).collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "tests/kernels.txt: listed but not built {missing:?}; built but not listed {extra:?}"
    );
}

#[test]
fn every_kernel_validates_and_writes_spirv() {
    for k in ops::catalog() {
        let key = k.key();
        let (module, info) = common::naga_module(&k);
        naga::back::spv::write_vec(&module, &info, &naga::back::spv::Options::default(), None)
            .unwrap_or_else(|e| panic!("{key}: SPIR-V: {e}"));
        assert!(
            module
                .entry_points
                .iter()
                .any(|e| e.name == k.entry_point()),
            "{key}: no entry point {}",
            k.entry_point()
        );
    }
}

fn scalar_name(module: &naga::Module, ty: naga::Handle<naga::Type>) -> Option<&'static str> {
    match module.types[ty].inner {
        naga::TypeInner::Scalar(s) => Some(match (s.kind, s.width) {
            (naga::ScalarKind::Uint, 4) => "u32",
            (naga::ScalarKind::Sint, 4) => "i32",
            (naga::ScalarKind::Float, 4) => "f32",
            _ => "other",
        }),
        _ => None,
    }
}

#[test]
fn every_uniform_matches_its_rust_struct() {
    for k in ops::catalog() {
        let key = k.key();
        let src = k.full_wgsl().unwrap();
        let (module, _) = parse(&key, &src);
        let rust = k.uniform();
        let uniform = module
            .global_variables
            .iter()
            .find(|(_, g)| {
                g.space == naga::AddressSpace::Uniform
                    && g.binding
                        == Some(naga::ResourceBinding {
                            group: 0,
                            binding: 0,
                        })
            })
            .unwrap_or_else(|| panic!("{key}: no uniform at binding 0"))
            .1;
        let naga::TypeInner::Struct { members, span } = &module.types[uniform.ty].inner else {
            panic!("{key}: the uniform is not a struct");
        };
        assert_eq!(
            *span as usize, rust.size,
            "{key}: WGSL Params is {span} bytes, Rust {} {}",
            rust.name, rust.size
        );
        let wgsl: Vec<_> = members
            .iter()
            .filter(|m| !m.name.as_deref().unwrap_or("_").starts_with('_'))
            .collect();
        let fields: Vec<_> = rust
            .fields
            .iter()
            .filter(|f| !f.name.starts_with('_'))
            .collect();
        let names = |w: &[&naga::StructMember]| -> Vec<String> {
            w.iter().map(|m| m.name.clone().unwrap()).collect()
        };
        assert_eq!(
            names(&wgsl),
            fields
                .iter()
                .map(|f| f.name.to_string())
                .collect::<Vec<_>>(),
            "{key}: member names (padding aside) of WGSL Params vs Rust {}",
            rust.name
        );
        for (m, f) in wgsl.iter().zip(&fields) {
            assert_eq!(m.offset as usize, f.offset, "{key}: offset of {}", f.name);
            let size = module.types[m.ty].inner.size(module.to_ctx()) as usize;
            assert_eq!(size, f.size, "{key}: size of {}", f.name);
            if let Some(s) = scalar_name(&module, m.ty) {
                assert_eq!(s, f.ty, "{key}: type of {}", f.name);
            }
        }
    }
}

/// The GEMM can be read: the dumped 64×64 f32 kernel is a loop over K tiles, not unrolled text.
#[test]
fn dump_writes_every_kernel() {
    let dir = tempfile::tempdir().unwrap();
    let out = common::travpro(&["kernels", "--dump", dir.path().to_str().unwrap()]);
    assert!(out.status.success(), "{}", common::text(&out));
    let files: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert_eq!(files.len(), ops::catalog().len());
    let key = linear::source(Tile::T64x64, Precision::F32, Epilogue::Bias, true).key();
    let gemm = std::fs::read_to_string(dir.path().join(format!("{key}.wgsl"))).unwrap();
    assert!(gemm.contains("for (var t = 0u; t < tiles; t++)"), "{gemm}");
    assert!(gemm.contains("override EPI"), "{gemm}");
    assert!(!gemm.contains("{{"), "{gemm}");
}

const TEMPLATE: &str = "struct Params { m: u32, n: u32, k: u32, rows_per_group: u32, \
    group_stride: u32, group_offset: u32, _pad0: u32, _pad1: u32, }\n\
    const A: u32 = {{A}}u;\n//#one\nconst B: u32 = 1u;\n//#two\nconst B: u32 = 2u;\n//#end\n";

fn tiny() -> KernelSource {
    KernelSource::new::<linear::Params>("tiny", TEMPLATE, "main", &[Access::Read])
}

#[test]
fn builder_refuses_what_it_cannot_fill() {
    let ok = tiny().define("A", 3).either("one", "two", false);
    let src = ok.wgsl().unwrap();
    assert!(src.contains("const A: u32 = 3u;") && src.contains("const B: u32 = 2u;"));
    assert!(!src.contains("1u;"), "{src}");
    assert_eq!(ok.key(), "tiny.main.A=3.two");
    let err = |k: KernelSource| format!("{:#}", k.wgsl().unwrap_err());
    assert!(err(tiny().either("one", "two", true)).contains("{{A}}"));
    assert!(err(tiny().define("A", 1).section("one", true)).contains("//#two"));
    assert!(err(tiny()
        .define("A", 1)
        .either("one", "two", true)
        .define("Z", 1))
    .contains("{{Z}}"));
    assert!(err(tiny()
        .define("A", 1)
        .either("one", "two", true)
        .section("three", true))
    .contains("//#three"));
}
