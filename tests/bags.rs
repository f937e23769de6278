//! ROS 2 bags (MCAP) in and out: fixtures written by the reference writer (the Python `mcap` +
//! `mcap-ros2-support` packages, tools/make_bag_fixtures.py); a bagged frame scores bit for bit
//! like the same pixels as an image file; `--mcap-out` read back; damaged bags lose only their
//! damaged part.

mod common;
use common::*;
use std::path::{Path, PathBuf};
use travpro::pipeline::{bag, cdr};

fn bags() -> PathBuf {
    fixture("bags")
}

struct Frame {
    topic: String,
    stamp_ns: i64,
    frame: String,
    frame_id: String,
    log_time_ns: u64,
}

fn expected() -> (Vec<Frame>, serde_json::Value) {
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(bags().join("expected.json")).unwrap()).unwrap();
    let frames = v["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| Frame {
            topic: f["topic"].as_str().unwrap().into(),
            stamp_ns: f["stamp_ns"].as_i64().unwrap(),
            frame: f["frame"].as_str().unwrap().into(),
            frame_id: f["frame_id"].as_str().unwrap().into(),
            log_time_ns: f["log_time_ns"].as_u64().unwrap(),
        })
        .collect();
    (frames, v)
}

/// The output stem of each expected frame of `bag` (the second message with a stamp gets -1).
fn stems(out: &Path, bag: &str, frames: &[Frame]) -> Vec<PathBuf> {
    let mut seen = std::collections::HashMap::new();
    let mut order: Vec<usize> = (0..frames.len()).collect();
    order.sort_by_key(|&i| frames[i].log_time_ns);
    let mut stems = vec![PathBuf::new(); frames.len()];
    for i in order {
        let f = &frames[i];
        let n = seen.entry((f.topic.clone(), f.stamp_ns)).or_insert(0);
        let suffix = if *n == 0 {
            String::new()
        } else {
            format!("-{n}")
        };
        *n += 1;
        stems[i] = out
            .join(bag)
            .join(f.topic.replace('/', "_"))
            .join(format!("{}{suffix}", f.stamp_ns));
    }
    stems
}

fn with(stem: &Path, kind: &str) -> PathBuf {
    let mut s = stem.as_os_str().to_owned();
    s.push(kind);
    PathBuf::from(s)
}

fn score(args: &[&str]) -> std::process::Output {
    let mut a = vec!["score", "-q", "--batch", "1"];
    a.extend_from_slice(args);
    travpro(&a)
}

#[test]
fn bagged_frames_score_like_their_image_files_and_mcap_out_reads_back() {
    let (frames, _) = expected();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let written = tmp.path().join("maps.mcap");
    let drive = bags().join("drive.mcap");
    let o = score(&[
        "-o",
        out.to_str().unwrap(),
        "--mcap-out",
        written.to_str().unwrap(),
        drive.to_str().unwrap(),
    ]);
    let t = text(&o);
    // the yuv422 message fails alone, by name; everything else is scored
    assert_eq!(o.status.code(), Some(1), "{t}");
    assert!(
        t.contains("\"yuv422\" is not supported")
            && t.contains("drive.mcap#/cam/image_raw@1700000006000000000"),
        "{t}"
    );
    assert!(
        t.contains(&format!("scored {} images", frames.len())),
        "{t}"
    );
    // the same pixels as files: the fixture's PNGs (raw topics) and the very JPEG/PNG bytes
    // (compressed topics)
    let files = tmp.path().join("files");
    let mut args = vec!["-o".to_string(), files.to_str().unwrap().to_string()];
    args.extend(frames.iter().map(|f| {
        bags()
            .join("frames")
            .join(&f.frame)
            .to_str()
            .unwrap()
            .to_string()
    }));
    let a: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
    let o2 = score(&a);
    assert!(o2.status.success(), "{}", text(&o2));
    let stems = stems(&out, "drive", &frames);
    let messages = bag::read_all(&written).unwrap();
    for (f, stem) in frames.iter().zip(&stems) {
        let file_stem = files.join(Path::new(&f.frame).file_stem().unwrap());
        for kind in [".preference.npy", ".nonground.npy"] {
            let (bagged, from_file) = (with(stem, kind), with(&file_stem, kind));
            assert_eq!(
                std::fs::read(&bagged).unwrap_or_else(|e| panic!("{}: {e}", bagged.display())),
                std::fs::read(&from_file).unwrap(),
                "{} vs {}",
                bagged.display(),
                from_file.display()
            );
        }
        assert!(with(stem, ".png").is_file());
        // --mcap-out: one message per map on <topic>/travpro/…, the camera's header and log time
        for (name, kind) in [
            ("preference", ".preference.npy"),
            ("nonground", ".nonground.npy"),
        ] {
            let topic = format!("{}/travpro/{name}", f.topic);
            let (shape, values) = npy(&with(stem, kind));
            let hits: Vec<_> = messages
                .iter()
                .filter(|m| m.topic == topic && m.log_time == f.log_time_ns)
                .filter(|m| cdr::image(&m.data).unwrap().header.stamp_ns() == f.stamp_ns)
                .collect();
            assert_eq!(hits.len(), 1, "{topic} at {}", f.log_time_ns);
            assert_eq!(hits[0].schema, "sensor_msgs/msg/Image");
            let img = cdr::image(&hits[0].data).unwrap();
            assert_eq!(img.header.frame_id, f.frame_id);
            assert_eq!((img.encoding.as_str(), img.is_bigendian), ("32FC1", 0));
            assert_eq!((img.height as u64, img.width as u64), (shape[0], shape[1]));
            assert_eq!(img.step, img.width * 4);
            let got: Vec<f32> = img
                .data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                .collect();
            assert_eq!(
                got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                values.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            );
        }
        let overlay: Vec<_> = messages
            .iter()
            .filter(|m| {
                m.topic == format!("{}/travpro/overlay", f.topic) && m.log_time == f.log_time_ns
            })
            .filter(|m| cdr::compressed_image(&m.data).unwrap().header.stamp_ns() == f.stamp_ns)
            .collect();
        assert_eq!(overlay.len(), 1);
        assert_eq!(overlay[0].schema, "sensor_msgs/msg/CompressedImage");
        let c = cdr::compressed_image(&overlay[0].data).unwrap();
        assert_eq!(
            (c.format.as_str(), c.header.frame_id.as_str()),
            ("png", f.frame_id.as_str())
        );
        assert_eq!(
            c.data,
            std::fs::read(with(stem, ".png")).unwrap(),
            "overlay = the .png"
        );
    }
    assert_eq!(messages.len(), 3 * frames.len(), "nothing else written");
    // atomic: no temporary file left beside it
    let left: Vec<_> = std::fs::read_dir(tmp.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
        .collect();
    assert!(left.is_empty());
}

#[test]
fn damaged_bags_keep_every_good_message() {
    let (frames, v) = expected();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let (corrupt, truncated, none) = (
        bags().join("corrupt.mcap"),
        bags().join("truncated.mcap"),
        bags().join("no_images.mcap"),
    );
    let o = score(&[
        "-o",
        out.to_str().unwrap(),
        "--save",
        "preference",
        corrupt.to_str().unwrap(),
        truncated.to_str().unwrap(),
        none.to_str().unwrap(),
    ]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(1), "{t}");
    assert!(
        t.contains("corrupt.mcap: chunk 2") && t.contains("is damaged"),
        "{t}"
    );
    assert!(
        t.contains("truncated.mcap: truncated or damaged after"),
        "{t}"
    );
    assert!(
        t.contains("no_images.mcap: no sensor_msgs/msg/Image"),
        "{t}"
    );
    // corrupt: exactly the messages of the damaged chunk are missing
    let lost: Vec<u64> = v["corrupt_lost_log_times"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect();
    assert_eq!(lost.len(), 1);
    for (f, stem) in frames.iter().zip(stems(&out, "corrupt", &frames)) {
        let p = with(&stem, ".preference.npy");
        assert_eq!(
            p.is_file(),
            !lost.contains(&f.log_time_ns),
            "{}",
            p.display()
        );
    }
    // truncated: every frame logged before the cut is scored, none after it
    let kept: Vec<bool> = frames
        .iter()
        .zip(stems(&out, "truncated", &frames))
        .map(|(_, s)| with(&s, ".preference.npy").is_file())
        .collect();
    let mut by_time: Vec<(u64, bool)> = frames.iter().map(|f| f.log_time_ns).zip(kept).collect();
    by_time.sort();
    let n = by_time.iter().filter(|k| k.1).count();
    assert!(n >= 3 && n < frames.len(), "{n} of {} kept", frames.len());
    assert!(
        by_time[..n].iter().all(|k| k.1),
        "the kept frames are the first in log order: {by_time:?}"
    );
}

#[test]
fn topics_every_start_end_skip_existing_and_bad_options() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let o_str = out.to_str().unwrap();
    let drive = bags().join("drive.mcap");
    let d = drive.to_str().unwrap();
    let listing = |dir: &str| -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(out.join("drive").join(dir))
            .map(|r| {
                r.filter_map(|e| e.ok())
                    .map(|e| {
                        e.file_name()
                            .to_string_lossy()
                            .replace(".preference.npy", "")
                    })
                    .collect()
            })
            .unwrap_or_default();
        v.sort();
        v
    };
    // --every 2 on /cam/image_raw (log order: raw_0, raw_1, raw_2, dup, yuv): 1st, 3rd, 5th
    let o = score(&[
        "-o",
        o_str,
        "--save",
        "preference",
        "--topic",
        "/cam/image_raw",
        "--every",
        "2",
        d,
    ]);
    assert_eq!(o.status.code(), Some(1), "the 5th is yuv422: {}", text(&o));
    assert_eq!(
        listing("_cam_image_raw"),
        ["1700000000250000000", "1700000002250000002"]
    );
    assert!(
        !out.join("drive/_cam_compressed").exists(),
        "--topic keeps one topic"
    );
    std::fs::remove_dir_all(&out).unwrap();
    // --start 1 --end 3 (seconds after the first message, /odom at +0.05 s)
    let o = score(&[
        "-o",
        o_str,
        "--save",
        "preference",
        "--start",
        "1",
        "--end",
        "3",
        d,
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(
        listing("_cam_image_raw"),
        [
            "1700000001250000001",
            "1700000002250000002",
            "1700000002250000002-1"
        ]
    );
    assert_eq!(
        listing("_cam_compressed"),
        ["1700000001500000000", "1700000002500000000"]
    );
    assert!(listing("_cam_rgba8").is_empty());
    // --skip-existing: the second run has nothing to do
    let o = score(&[
        "-o",
        o_str,
        "--save",
        "preference",
        "--start",
        "1",
        "--end",
        "3",
        "--skip-existing",
        d,
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("scored 0 images"), "{}", text(&o));
    // errors: an unknown topic is named with the bag's image topics; bad options exit 2
    let o = score(&["-o", o_str, "--topic", "/nope", d]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).contains("no image topic /nope (image topics: /cam/compressed, /cam/image_raw, /cam/mono8, /cam/rgba8)"), "{}", text(&o));
    for bad in [
        &["--every", "0"][..],
        &["--start", "2", "--end", "1"],
        &["--start", "nan"],
    ] {
        let mut a = vec!["-o", o_str];
        a.extend_from_slice(bad);
        a.push(d);
        let o = score(&a);
        assert_eq!(o.status.code(), Some(2), "{bad:?}: {}", text(&o));
    }
    let png = bags().join("frames/raw_0.png");
    let o = score(&["-o", o_str, "--mcap-out", "x.mcap", png.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).contains("--mcap-out needs a .mcap input"));
}

#[test]
fn raw_encodings_convert_to_rgb() {
    // 2×1 pixels, rows padded to 8 bytes
    let data = [10, 20, 30, 40, 50, 60, 70, 80, 90, 99, 0, 0];
    let img = |encoding: &str, step: u32, data: &'static [u8]| cdr::Image {
        header: cdr::Header::default(),
        height: 1,
        width: 2,
        encoding: encoding.into(),
        is_bigendian: 0,
        step,
        data,
    };
    let d: &'static [u8] = Box::leak(Box::new(data));
    let rgb = |e, step| bag::raw_pixels(&img(e, step, d)).unwrap().into_raw();
    assert_eq!(rgb("rgb8", 8), [10, 20, 30, 40, 50, 60]);
    assert_eq!(rgb("bgr8", 8), [30, 20, 10, 60, 50, 40]);
    assert_eq!(rgb("rgba8", 8), [10, 20, 30, 50, 60, 70]);
    assert_eq!(rgb("bgra8", 8), [30, 20, 10, 70, 60, 50]);
    assert_eq!(rgb("mono8", 8), [10, 10, 10, 20, 20, 20]);
    for (e, step) in [("rgb8", 5), ("rgba8", 7)] {
        assert!(
            bag::raw_pixels(&img(e, step, d)).is_err(),
            "step {step} < a row"
        );
    }
    let short = img("rgb8", 8, &d[..5]);
    assert!(bag::raw_pixels(&short)
        .unwrap_err()
        .to_string()
        .contains("bytes of pixel data"));
    let huge = cdr::Image {
        height: u32::MAX,
        ..img("rgb8", 8, d)
    };
    assert!(bag::raw_pixels(&huge).is_err());
}
