//! Long jobs: a killed `score` leaves no partial output and `--skip-existing` finishes the rest;
//! `--shard K/N` splits the inputs into disjoint, stable parts.

mod common;
use common::*;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

fn inputs(dir: &Path, n: usize) {
    std::fs::create_dir_all(dir).unwrap();
    for i in 0..n {
        std::fs::copy(
            fixture("a_hd48_reg4").join(if i % 2 == 0 { "img0.png" } else { "img1.png" }),
            dir.join(format!("f{i:03}.png")),
        )
        .unwrap();
    }
}

fn parses(p: &Path) -> bool {
    let name = p.to_string_lossy();
    if name.ends_with(".npy") {
        let b = std::fs::read(p).unwrap();
        npyz::NpyFile::new(&b[..])
            .map(|f| {
                f.into_vec::<f32>()
                    .map(|v| v.len() == 8 * 14)
                    .unwrap_or(false)
            })
            .unwrap_or(false)
    } else {
        image::open(p).is_ok()
    }
}

#[test]
fn kill_then_skip_existing_finishes_the_job() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("in");
    inputs(&input, 60);
    let out = tmp.path().join("out");
    let mut child = Command::new(env!("CARGO_BIN_EXE_travpro"))
        .args([
            "score",
            "-q",
            "--batch",
            "1",
            "-o",
            out.to_str().unwrap(),
            input.to_str().unwrap(),
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // wait for the first finished images, then kill it mid-job
    let start = Instant::now();
    loop {
        let done = std::fs::read_dir(&out)
            .map(|d| {
                d.filter_map(|e| e.ok())
                    .filter(|e| e.path().extension().is_some_and(|x| x == "png"))
                    .count()
            })
            .unwrap_or(0);
        if done >= 3 {
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "no output after 2 minutes"
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "the job ended before it could be killed"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let mut complete = 0;
    for e in std::fs::read_dir(&out).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        if name.starts_with('.') {
            continue; // an interrupted temporary file: never a .npy/.png name
        }
        assert!(parses(&p), "{name} is truncated");
        complete += 1;
    }
    assert!(
        (3..180).contains(&complete),
        "killed mid-job: {complete} files"
    );

    let o = Command::new(env!("CARGO_BIN_EXE_travpro"))
        .args([
            "score",
            "-q",
            "--skip-existing",
            "-o",
            out.to_str().unwrap(),
            input.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let t = String::from_utf8_lossy(&o.stderr).into_owned() + &String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("already done"), "{t}");
    let scored: usize = t
        .split("scored ")
        .nth(1)
        .unwrap()
        .split(' ')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    assert!(scored < 60, "finished images are not redone: {t}");
    for i in 0..60 {
        for kind in ["preference.npy", "nonground.npy", "png"] {
            assert!(
                parses(&out.join(format!("f{i:03}.{kind}"))),
                "f{i:03}.{kind}"
            );
        }
    }
}

#[test]
fn shards_partition_the_inputs() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("in");
    inputs(&input.join("sub"), 25);
    let out = tmp.path().join("out");
    let mut total = 0;
    for k in 0..3 {
        let o = Command::new(env!("CARGO_BIN_EXE_travpro"))
            .args([
                "score",
                "-q",
                "--save",
                "preference",
                "--shard",
                &format!("{k}/3"),
                "-o",
                out.to_str().unwrap(),
                input.to_str().unwrap(),
            ])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let t = String::from_utf8_lossy(&o.stdout);
        let n: usize = t
            .split("scored ")
            .nth(1)
            .unwrap()
            .split(' ')
            .next()
            .unwrap()
            .parse()
            .unwrap();
        assert!(n > 0 && n < 25, "shard {k}: {n}");
        total += n;
    }
    assert_eq!(total, 25, "the shards are disjoint and cover every input");
    assert_eq!(std::fs::read_dir(out.join("sub")).unwrap().count(), 25);
    // stable: the split depends only on the output path below OUT
    let job = travpro::pipeline::inputs::Job {
        input: "x".into(),
        output_stem: Path::new("/a/out/sub/f003").into(),
        arg: 0,
    };
    let other = travpro::pipeline::inputs::Job {
        input: "y".into(),
        output_stem: Path::new("/elsewhere/sub/f003").into(),
        arg: 0,
    };
    for k in 0..3 {
        let s: travpro::pipeline::inputs::Shard = format!("{k}/3").parse().unwrap();
        assert_eq!(
            s.keeps(&job, Path::new("/a/out")),
            s.keeps(&other, Path::new("/elsewhere"))
        );
    }
    for bad in ["3/3", "1", "a/b", "0/0"] {
        assert!(
            bad.parse::<travpro::pipeline::inputs::Shard>().is_err(),
            "{bad}"
        );
    }
}

#[test]
fn teacher_jobs_shard_and_resume_too() {
    let dir = fixture("teacher").join("k300_c131");
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let (bank, tokens) = (dir.join("bank.safetensors"), dir.join("tokens"));
    let run = |extra: &[&str]| {
        let mut args = vec![
            "teacher",
            "--bank",
            bank.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        args.push(tokens.to_str().unwrap());
        travpro(&args)
    };
    let mut done = 0;
    for k in 0..2 {
        let o = run(&["--shard", &format!("{k}/2")]);
        assert!(o.status.success(), "{}", text(&o));
        done += text(&o)
            .split("teacher: ")
            .nth(1)
            .unwrap()
            .split(' ')
            .next()
            .unwrap()
            .parse::<usize>()
            .unwrap();
    }
    assert_eq!(done, 3, "two shards cover the three token files once");
    let o = run(&["--skip-existing"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("all 3 inputs already done: nothing to do"),
        "{}",
        text(&o)
    );
    let o = run(&["--skip-existing", "--stats"]);
    assert_eq!(
        o.status.code(),
        Some(2),
        "--stats needs every input: {}",
        text(&o)
    );
}
