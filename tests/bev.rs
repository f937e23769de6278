//! The camera file and the costmap outputs of `travpro score --camera`: every bad input is a clear
//! error before anything is written; a camera that sees nothing warns and writes an all-unknown
//! grid; a camera_info YAML equals the same numbers given as keys; `--skip-existing` knows the new
//! outputs; applying a projection is a gather (timed). The geometry itself is held to OpenCV in
//! python/tests/test_bev.py, the bag path in tools/tests/test_bag_costmap.py.

mod common;
use common::*;
use std::path::{Path, PathBuf};
use travpro::pipeline::bev::{Camera, Projection};

const CAMERA: &str = include_str!("../examples/camera/camera.toml");

fn image() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/images/grass.png")
}

/// The example camera file with `from` replaced by `to` (which must occur).
fn camera_with(dir: &Path, from: &str, to: &str) -> PathBuf {
    assert!(CAMERA.contains(from), "{from:?} not in the example");
    let p = dir.join("camera.toml");
    std::fs::write(&p, CAMERA.replacen(from, to, 1)).unwrap();
    p
}

fn score_camera(camera: &Path, out: &Path, save: &str) -> std::process::Output {
    let (c, o) = (camera.to_str().unwrap(), out.to_str().unwrap());
    let img = image();
    travpro(&[
        "score",
        "-q",
        "--camera",
        c,
        "--save",
        save,
        "-o",
        o,
        img.to_str().unwrap(),
    ])
}

#[test]
fn bad_camera_files_are_clear_errors_and_nothing_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let cases: &[(&str, &str, &str)] = &[
        (
            "rectified = false",
            "rectified = false\nfocal = 3",
            "unknown field `focal`",
        ),
        (
            "max_range = 15.0",
            "max_range = 15.0\nheight = 1",
            "unknown field `height`",
        ),
        (
            "k = [900.0, 0.0, 640.0, 0.0, 900.0, 360.0",
            "k = [900.0, 0.0, 640.0, 0.0, 0.0, 360.0",
            "is singular",
        ),
        (
            "k = [900.0, 0.0, 640.0, 0.0, 900.0, 360.0",
            "k = [-900.0, 0.0, 640.0, 0.0, 900.0, 360.0",
            "must be positive",
        ),
        (
            "k = [900.0, 0.0, 640.0",
            "k = [900.0, 3.0, 640.0",
            "no skew",
        ),
        (
            "d = [-0.1, 0.01, 0.0, 0.0, 0.0]",
            "d = [-0.1, 0.01]",
            "needs 5 coefficients",
        ),
        (
            "distortion_model = \"plumb_bob\"",
            "distortion_model = \"equidistant\"",
            "needs 4 coefficients",
        ),
        ("\"plumb_bob\"", "\"fisheye\"", "expected none, plumb_bob"),
        (
            "rotation = [-0.5792, 0.5792, -0.4056, 0.4056]",
            "rotation = [-0.5, 0.5, -0.4, 0.4]",
            "not a unit quaternion",
        ),
        (
            "resolution = 0.1",
            "resolution = 0.001",
            "more than 16777216",
        ),
        (
            "resolution = 0.1",
            "resolution = 0.0",
            "positive number of metres",
        ),
        ("x = [0.0, 12.0]", "x = [12.0, 0.0]", "LO < HI"),
        ("nonground = 0.5", "nonground = 1.5", "within 0..=1"),
        ("scale = [-2.0, 2.0]", "scale = [2.0, -2.0]", "LO < HI"),
        (
            "scale = [-2.0, 2.0]",
            "scale = \"per-frame\"",
            "expected per-image or fixed",
        ),
        (
            "width = 1280",
            "camera_info = \"cam.yaml\"\nwidth = 1280",
            "remove width",
        ),
    ];
    for (i, (from, to, want)) in cases.iter().enumerate() {
        let cam = camera_with(tmp.path(), from, to);
        let out = tmp.path().join(format!("out{i}"));
        let o = score_camera(&cam, &out, "costmap");
        assert_eq!(o.status.code(), Some(2), "{to}: {}", text(&o));
        assert!(
            text(&o).contains(want),
            "{to}: want {want:?} in {}",
            text(&o)
        );
        assert!(
            text(&o).contains("camera.toml"),
            "{to}: names the file: {}",
            text(&o)
        );
        assert!(!out.exists(), "{to}: {} was created", out.display());
    }
}

#[test]
fn bev_or_costmap_without_camera_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let img = image();
    for save in ["bev", "preference,costmap"] {
        let o = travpro(&[
            "score",
            "--save",
            save,
            "-o",
            out.to_str().unwrap(),
            img.to_str().unwrap(),
        ]);
        assert_eq!(o.status.code(), Some(2), "{}", text(&o));
        assert!(text(&o).contains("needs --camera"), "{}", text(&o));
        assert!(!out.exists());
    }
}

#[test]
fn a_camera_that_sees_no_cell_warns_and_writes_an_unknown_grid() {
    let tmp = tempfile::tempdir().unwrap();
    // looking straight up (optical z along base z)
    let cam = camera_with(
        tmp.path(),
        "rotation = [-0.5792, 0.5792, -0.4056, 0.4056]",
        "rotation = [0.0, 0.0, 0.0, 1.0]",
    );
    let out = tmp.path().join("out");
    let o = score_camera(&cam, &out, "bev,costmap");
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("sees no cell"), "{}", text(&o));
    let cost = std::fs::read(out.join("grass.costmap.npy")).unwrap();
    let data = &cost[cost.len() - 120 * 120..];
    assert!(data.iter().all(|&b| b as i8 == -1));
    let (shape, d) = npy(&out.join("grass.bev.preference.npy"));
    assert_eq!(shape, vec![120, 120]);
    assert!(d.iter().all(|v| v.is_nan()));
}

#[test]
fn a_camera_info_yaml_equals_the_same_numbers_as_keys_and_skip_existing_knows_the_outputs() {
    let tmp = tempfile::tempdir().unwrap();
    let yaml = "image_width: 1280\nimage_height: 720\ncamera_name: front\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [900, 0, 640, 0, 900.0, 360, 0, 0, 1]\ndistortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [-0.1, 0.01, 0.0, 0.0, 0.0]\nrectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nprojection_matrix:\n  rows: 3\n  cols: 4\n  data: [900, 0, 640, 0, 0, 900, 360, 0, 0, 0, 1, 0]\n";
    std::fs::create_dir(tmp.path().join("calib")).unwrap();
    std::fs::write(tmp.path().join("calib/cam.yaml"), yaml).unwrap();
    let keys = tmp.path().join("keys.toml");
    std::fs::write(&keys, CAMERA).unwrap();
    let intrinsics = "width = 1280\nheight = 720\nk = [900.0, 0.0, 640.0, 0.0, 900.0, 360.0, 0.0, 0.0, 1.0]    # row-major 3×3\ndistortion_model = \"plumb_bob\"\nd = [-0.1, 0.01, 0.0, 0.0, 0.0]\n";
    assert!(CAMERA.contains(intrinsics));
    let cam = tmp.path().join("yaml.toml");
    std::fs::write(
        &cam,
        CAMERA.replace(intrinsics, "camera_info = \"calib/cam.yaml\"\n"),
    )
    .unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    for (c, o) in [(&keys, &a), (&cam, &b)] {
        let r = score_camera(c, o, "costmap,bev");
        assert!(r.status.success(), "{}", text(&r));
    }
    for f in [
        "grass.costmap.npy",
        "grass.bev.preference.npy",
        "grass.bev.nonground.npy",
    ] {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f}"
        );
    }
    // every output exists: --skip-existing scores nothing; one missing: it scores the image
    let rerun = |out: &Path| {
        let img = image();
        travpro(&[
            "score",
            "-q",
            "--skip-existing",
            "--camera",
            keys.to_str().unwrap(),
            "--save",
            "costmap,bev",
            "-o",
            out.to_str().unwrap(),
            img.to_str().unwrap(),
        ])
    };
    let r = rerun(&a);
    assert!(text(&r).contains("scored 0 images"), "{}", text(&r));
    std::fs::remove_file(a.join("grass.costmap.png")).unwrap();
    let r = rerun(&a);
    assert!(text(&r).contains("scored 1 image"), "{}", text(&r));
    // a broken YAML is named
    std::fs::write(
        tmp.path().join("calib/cam.yaml"),
        yaml.replace("cols: 5", "cols: 4"),
    )
    .unwrap();
    let r = score_camera(&cam, &tmp.path().join("c"), "costmap");
    assert_eq!(r.status.code(), Some(2), "{}", text(&r));
    assert!(text(&r).contains("cam.yaml"), "{}", text(&r));
    assert!(text(&r).contains("distortion_coefficients"), "{}", text(&r));
}

/// Applying a projection is a gather: a 120 × 120 grid well under 1 ms a frame.
#[test]
fn applying_a_projection_is_a_gather() {
    let camera = Camera::parse(CAMERA, Path::new("camera.toml")).unwrap();
    let p = Projection::new(&camera, 1280, 720).unwrap();
    let (gh, gw) = (32, 56);
    let pi: Vec<f32> = (0..gh * gw).map(|i| (i % 7) as f32 / 7.0).collect();
    let d: Vec<f32> = (0..gh * gw).map(|i| (i % 13) as f32 * 0.3 - 2.0).collect();
    p.apply(&pi, &d, gh, gw).unwrap(); // builds the taps
    let mut times: Vec<f64> = (0..200)
        .map(|_| {
            let t = std::time::Instant::now();
            std::hint::black_box(p.apply(&pi, &d, gh, gw).unwrap());
            t.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    let median = times[100];
    println!(
        "apply: {} seen of 14400 cells, median {:.1} µs, p90 {:.1} µs",
        p.seen_cells(),
        median * 1e6,
        times[180] * 1e6
    );
    assert!(p.seen_cells() > 5000);
    assert!(median < 1e-3, "median {median} s");
}
