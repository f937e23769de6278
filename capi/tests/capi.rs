//! The C ABI: the committed header is what cbindgen generates from this crate (capi/src/lib.rs
//! only), and a C program (capi/tests/c/test_capi.c, built with the system `cc`) linked against
//! libtravpro.so scores a fixture image through it with the same π, d and d′ as the Rust API,
//! bit for bit.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use travpro::gpu::Gpu;
use travpro::pipeline::preprocess;
use travpro::{Engine, EngineOptions, Frame};

/// This crate's directory (capi/).
fn here() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The repository root.
fn root() -> PathBuf {
    here().parent().unwrap().to_path_buf()
}

fn gpu() -> Arc<Gpu> {
    Gpu::new().expect("a GPU adapter is required for the tests (install mesa-vulkan-drivers)")
}

fn fixture(name: &str) -> PathBuf {
    root().join("tests").join("fixtures").join(name)
}

/// stdout then stderr, as text.
fn text(o: &std::process::Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// Fixture A (LoRA merged) as host weights, and packed into `dir/a.safetensors`.
fn packed_a(dir: &Path) -> (PathBuf, travpro::model::StudentWeights) {
    let f = fixture("a_hd48_reg4");
    let w = travpro::model::StudentWeights::from_parts(
        &f.join("backbone"),
        Some(&f.join("lora")),
        &f.join("heads.safetensors"),
    )
    .unwrap();
    let p = dir.join("a.safetensors");
    w.write_packed(&p, safetensors::Dtype::F32).unwrap();
    (p, w)
}

fn generate_header() -> String {
    let config = cbindgen::Config::from_file(here().join("cbindgen.toml")).unwrap();
    let mut out = Vec::new();
    cbindgen::Builder::new()
        .with_crate(here())
        .with_config(config)
        .generate()
        .expect("cbindgen")
        .write(&mut out);
    String::from_utf8(out).unwrap()
}

#[test]
fn header_is_up_to_date() {
    let fresh = generate_header();
    let path = root().join("include/travpro.h");
    if std::env::var_os("TRAVPRO_UPDATE_HEADER").is_some() {
        // in CI the rewrite would make this test vacuous (.ci/lint.sh refuses the variable too)
        assert!(
            std::env::var_os("CI").is_none(),
            "TRAVPRO_UPDATE_HEADER is set in CI: the header would be rewritten, not checked"
        );
        std::fs::write(&path, &fresh).unwrap();
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == fresh,
        "include/travpro.h is stale: run TRAVPRO_UPDATE_HEADER=1 cargo test --release --test capi"
    );
}

/// The directory of a fresh libtravpro.so: cargo builds a cdylib-only crate for no test target
/// (rust-lang/cargo#8311), so this asks cargo to build it, in this test's profile and target
/// directory (cargo holds no lock while tests run; up to date, it is a no-op).
fn lib_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    // <target>/<profile>/deps/capi-<hash>
    let profile_dir = exe.parent().unwrap().parent().unwrap().to_path_buf();
    let target_dir = profile_dir.parent().unwrap();
    let mut cmd = Command::new(env!("CARGO"));
    cmd.current_dir(root())
        // `-p travpro` too: its default features (studio) then unify as in the root build, so
        // the library is the one already built rather than a second, feature-less copy
        .args([
            "build",
            "-p",
            "travpro",
            "-p",
            "travpro-capi",
            "--lib",
            "--target-dir",
        ])
        .arg(target_dir);
    match profile_dir.file_name().and_then(|n| n.to_str()) {
        Some("debug") => {}
        Some(p) => {
            cmd.args(["--profile", p]);
        }
        None => panic!("{}: not a cargo profile directory", profile_dir.display()),
    }
    let o = cmd.output().expect("running cargo");
    assert!(
        o.status.success(),
        "cargo build -p travpro-capi: {}",
        text(&o)
    );
    assert!(
        profile_dir.join("libtravpro.so").exists(),
        "{}: no libtravpro.so after cargo build -p travpro-capi",
        profile_dir.display()
    );
    profile_dir
}

/// Builds `capi/tests/c/NAME.c` against include/travpro.h and libtravpro.so into DIR/NAME.
fn build_c(dir: &Path, name: &str) -> PathBuf {
    let exe = dir.join(name);
    let lib = lib_dir();
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let o = Command::new(&cc)
        .arg(here().join(format!("tests/c/{name}.c")))
        .arg("-std=c99")
        .arg("-Wall")
        .arg("-Werror")
        .arg("-I")
        .arg(root().join("include"))
        .arg("-L")
        .arg(&lib)
        .arg(format!("-Wl,-rpath,{}", lib.display()))
        .arg("-ltravpro")
        .arg("-o")
        .arg(&exe)
        .output()
        .unwrap_or_else(|e| panic!("running {cc}: {e}"));
    assert!(o.status.success(), "building the C test: {}", text(&o));
    exe
}

/// The C API under the test-only GPU failure hooks: an injected submit failure is
/// `TRAVPRO_ERR_INFER` and the engine stays usable; a destroyed device is
/// `TRAVPRO_ERR_DEVICE_LOST` from then on (tests/c/test_capi_failure.c checks the codes).
#[test]
fn c_program_sees_gpu_failures() {
    let tmp = tempfile::tempdir().unwrap();
    let (model, _) = packed_a(tmp.path());
    let img = preprocess::decode(&fixture("a_hd48_reg4").join("img1.png")).unwrap();
    let raw = tmp.path().join("frame.rgb");
    std::fs::write(&raw, img.as_raw()).unwrap();
    let exe = build_c(tmp.path(), "test_capi_failure");
    for (mode, hook) in [
        ("fail", "TRAVPRO_TEST_FAIL_SUBMIT"),
        ("lost", "TRAVPRO_TEST_LOSE_DEVICE"),
    ] {
        let o = Command::new(&exe)
            .env("LD_LIBRARY_PATH", lib_dir())
            .env(hook, "2")
            .arg(&model)
            .arg(&raw)
            .arg(img.width().to_string())
            .arg(img.height().to_string())
            .arg(mode)
            .output()
            .unwrap();
        assert!(o.status.success(), "{mode}: {}", text(&o));
        assert!(text(&o).contains("ok"), "{mode}: {}", text(&o));
    }
}

#[test]
fn c_program_matches_the_rust_api() {
    let tmp = tempfile::tempdir().unwrap();
    let (model, w) = packed_a(tmp.path());
    let f = fixture("a_hd48_reg4");
    let site = f.join("site.safetensors");
    // a frame not at the model's size, so the GPU resize is part of the check
    let img = image::imageops::resize(
        &preprocess::decode(&f.join("img1.png")).unwrap(),
        101,
        67,
        image::imageops::FilterType::Nearest,
    );
    let raw = tmp.path().join("frame.rgb");
    std::fs::write(&raw, img.as_raw()).unwrap();

    let exe = build_c(tmp.path(), "test_capi");
    let lib = lib_dir();

    let out = tmp.path().join("out.bin");
    // cargo's LD_LIBRARY_PATH would win over the rpath and may name a stale copy
    let o = Command::new(&exe)
        .env("LD_LIBRARY_PATH", &lib)
        .arg(&model)
        .arg(&raw)
        .arg(img.width().to_string())
        .arg(img.height().to_string())
        .arg(&site)
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "the C test failed: {}", text(&o));
    assert!(text(&o).contains("ok"), "{}", text(&o));

    let bytes = std::fs::read(&out).unwrap();
    let got: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let mut e = Engine::with_gpu(gpu(), &w, EngineOptions::default()).unwrap();
    let frame = Frame::rgb(img.as_raw(), img.width(), img.height());
    let plain = e.infer(&frame).unwrap();
    let id = e.load_site(&site).unwrap();
    e.set_site(Some(id)).unwrap();
    let with_site = e.infer(&frame).unwrap();
    let cells = plain.grid_h * plain.grid_w;
    assert_eq!(got.len(), 4 * cells);
    assert_eq!(&got[..cells], &plain.nonground[..], "π");
    assert_eq!(&got[cells..2 * cells], &plain.preference[..], "d");
    assert_eq!(
        &got[2 * cells..3 * cells],
        &with_site.nonground[..],
        "π with a site"
    );
    assert_eq!(&got[3 * cells..], &with_site.preference[..], "d′");

    // TRAVPRO_PRECISION: f16 gives the f16 Engine's maps; a bad value is an argument error
    let run = |precision: &str| {
        Command::new(&exe)
            .env("LD_LIBRARY_PATH", &lib)
            .env("TRAVPRO_PRECISION", precision)
            .arg(&model)
            .arg(&raw)
            .arg(img.width().to_string())
            .arg(img.height().to_string())
            .arg(&site)
            .arg(&out)
            .output()
            .unwrap()
    };
    let o = run("f16");
    assert!(o.status.success(), "the C test at f16: {}", text(&o));
    let bytes = std::fs::read(&out).unwrap();
    let got16: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let opts = EngineOptions {
        precision: travpro::model::PrecisionChoice::Fixed(travpro::model::Precision::F16),
        ..Default::default()
    };
    let mut e16 = Engine::with_gpu(gpu(), &w, opts).unwrap();
    let plain16 = e16.infer(&frame).unwrap();
    assert_eq!(&got16[..cells], &plain16.nonground[..], "π at f16");
    assert_eq!(
        &got16[cells..2 * cells],
        &plain16.preference[..],
        "d at f16"
    );
    assert_ne!(got16, got, "f16 is not the f32 path");
    let o = run("f8");
    assert!(!o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("TRAVPRO_PRECISION"), "{}", text(&o));
}

/// The data of a little-endian `.npy` file (everything after its header).
fn npy_data(path: &Path) -> Vec<u8> {
    let b = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(&b[..6], b"\x93NUMPY", "{}", path.display());
    let header = u16::from_le_bytes([b[8], b[9]]) as usize;
    b[10 + header..].to_vec()
}

/// The C API's ground projection equals `travpro score --camera`'s files bit for bit.
#[test]
fn c_program_projects_as_the_cli_does() {
    let tmp = tempfile::tempdir().unwrap();
    let cam = tmp.path().join("camera.toml");
    std::fs::copy(root().join("examples/camera/camera.toml"), &cam).unwrap();
    let image = root().join("examples/images/rocket.jpg");
    // the CLI of this profile (built as libtravpro.so is, beside it)
    let dir = lib_dir();
    let bin = dir.join("travpro");
    let o = Command::new(env!("CARGO"))
        .current_dir(root())
        .args(["build", "-p", "travpro", "--bin", "travpro", "--target-dir"])
        .arg(dir.parent().unwrap())
        .args(match dir.file_name().and_then(|n| n.to_str()) {
            Some("debug") => vec![],
            Some(p) => vec!["--profile".to_string(), p.to_string()],
            None => panic!("no profile"),
        })
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "cargo build --bin travpro: {}",
        text(&o)
    );
    let out = tmp.path().join("out");
    let o = Command::new(&bin)
        .args([
            "score",
            "--save",
            "preference,nonground,bev,costmap",
            "--camera",
        ])
        .arg(&cam)
        .arg("-o")
        .arg(&out)
        .arg(&image)
        .output()
        .unwrap();
    assert!(o.status.success(), "travpro score --camera: {}", text(&o));
    let mut maps = npy_data(&out.join("rocket.nonground.npy"));
    maps.extend(npy_data(&out.join("rocket.preference.npy")));
    std::fs::write(tmp.path().join("maps.f32"), &maps).unwrap();
    let header =
        String::from_utf8_lossy(&std::fs::read(out.join("rocket.preference.npy")).unwrap()[..128])
            .to_string();
    let shape = header
        .split("'shape': (")
        .nth(1)
        .unwrap()
        .split(')')
        .next()
        .unwrap()
        .to_string();
    let dims: Vec<usize> = shape
        .split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|s| s.trim().parse().unwrap())
        .collect();
    let (gh, gw) = (dims[0], dims[1]);
    assert_eq!(maps.len(), 2 * gh * gw * 4);
    let exe = build_c(tmp.path(), "test_bev");
    let result = tmp.path().join("bev.bin");
    let o = Command::new(&exe)
        .env("LD_LIBRARY_PATH", &dir)
        .arg(&cam)
        .arg(tmp.path().join("maps.f32"))
        .args([gh, gw, 640, 427].map(|v| v.to_string()))
        .arg(&result)
        .output()
        .unwrap();
    assert!(o.status.success(), "the C test failed: {}", text(&o));
    assert!(text(&o).contains("ok"), "{}", text(&o));
    let got = std::fs::read(&result).unwrap();
    let cost = npy_data(&out.join("rocket.costmap.npy"));
    let cells = cost.len();
    assert_eq!(got.len(), cells * 9);
    assert_eq!(&got[..cells], &cost[..], "cost");
    assert_eq!(
        &got[cells..5 * cells],
        &npy_data(&out.join("rocket.bev.nonground.npy"))[..],
        "π on the ground"
    );
    assert_eq!(
        &got[5 * cells..],
        &npy_data(&out.join("rocket.bev.preference.npy"))[..],
        "d on the ground"
    );
}
