//! `travpro studio` at the HTTP level (the binary on loopback, raw requests over TcpStream): the
//! overlay is `score --save png`'s file byte for byte, the review is `eval --json`, the site file
//! is `adapt`'s on the split files; path traversal in every encoding, symlinks out, oversized
//! bodies and headers, missing/wrong tokens, foreign Host/Origin and malformed requests get 4xx
//! with a message; the server survives clients leaving mid-response; a full queue answers 503
//! with Retry-After; 100 concurrent overlay requests all succeed with flat memory.

mod common;
use common::studio::*;
use common::{npy, text};
use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

/// Runs the CLI in `dir`; fails on a non-zero exit.
fn cli(dir: &Path, args: &[&str]) -> String {
    let o = Command::new(BIN)
        .current_dir(dir)
        .args(args)
        .output()
        .unwrap();
    assert!(o.status.success(), "travpro {args:?}: {}", text(&o));
    String::from_utf8(o.stdout).unwrap()
}

/// Runs the CLI in `dir`: its stdout, whatever the exit code (1: some lines skipped).
fn cli_any(dir: &Path, args: &[&str]) -> String {
    let o = Command::new(BIN)
        .current_dir(dir)
        .args(args)
        .output()
        .unwrap();
    String::from_utf8(o.stdout).unwrap()
}

fn png_dims(bytes: &[u8]) -> (u32, u32) {
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "not a PNG");
    let be = |i: usize| u32::from_be_bytes(bytes[i..i + 4].try_into().unwrap());
    (be(16), be(20))
}

#[test]
fn the_overlay_is_scores_png_byte_for_byte() {
    let s = start(&[]);
    cli(
        &s.dir,
        &[
            "score",
            "-q",
            "--save",
            "png,preference,nonground",
            "-o",
            "a",
            "img",
        ],
    );
    cli(
        &s.dir,
        &[
            "score",
            "-q",
            "--save",
            "png",
            "--no-legend",
            "--scale",
            "fixed:-1.5,0.75",
            "-o",
            "b",
            "img",
        ],
    );
    for name in IMAGES {
        let stem = name.split('.').next().unwrap();
        let r = get(&s.addr, &format!("/api/view?image={name}"));
        assert_eq!(
            r.status,
            200,
            "{name}: {:?}",
            String::from_utf8_lossy(&r.body)
        );
        assert_eq!(r.header("content-type"), Some("image/png"));
        let want = std::fs::read(s.dir.join(format!("a/{stem}.png"))).unwrap();
        assert!(
            r.body == want,
            "{name}: the default view differs from score --save png"
        );
        let r = get(
            &s.addr,
            &format!("/api/view?image={name}&view=overlay&legend=false&scale=fixed:-1.5,0.75"),
        );
        let want = std::fs::read(s.dir.join(format!("b/{stem}.png"))).unwrap();
        assert!(
            r.body == want,
            "{name}: legend off, fixed scale differs from score's"
        );
        // the maps the page reads under the cursor are score's .npy maps
        let m = get(&s.addr, &format!("/api/maps?image={name}")).json();
        let (shape, d) = npy(&s.dir.join(format!("a/{stem}.preference.npy")));
        let (_, pi) = npy(&s.dir.join(format!("a/{stem}.nonground.npy")));
        assert_eq!(
            shape,
            [m["grid_h"].as_u64().unwrap(), m["grid_w"].as_u64().unwrap()]
        );
        let f32s = |k: &str| -> Vec<f32> {
            m[k].as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap() as f32)
                .collect()
        };
        assert_eq!(f32s("preference"), d, "{name}: d");
        assert_eq!(f32s("nonground"), pi, "{name}: π");
        // d only and π only: the image's size plus the legend band
        let (w, h) = image::image_dimensions(s.dir.join("img").join(name)).unwrap();
        let band = m["legend_height"].as_u64().unwrap() as u32;
        for v in ["d", "pi"] {
            let r = get(&s.addr, &format!("/api/view?image={name}&view={v}"));
            assert_eq!(r.status, 200);
            assert_eq!(png_dims(&r.body), (w, h + band), "{name} view {v}");
            let r = get(
                &s.addr,
                &format!("/api/view?image={name}&view={v}&legend=false"),
            );
            assert_eq!(png_dims(&r.body), (w, h), "{name} view {v} without legend");
        }
    }
    let r = get(&s.addr, "/api/range").json();
    let lo = r["lo"].as_f64().unwrap();
    assert!(lo < r["hi"].as_f64().unwrap() && r["maps"] == 3, "{r}");
}

/// A PNG file (not an overlay) whose bytes we can spot in an answer.
fn secret_png(path: &Path) -> Vec<u8> {
    image::RgbImage::from_pixel(7, 5, image::Rgb([1, 2, 3]))
        .save(path)
        .unwrap();
    std::fs::read(path).unwrap()
}

#[test]
fn paths_outside_the_roots_are_refused_in_every_encoding() {
    let (tmp, dir) = scene();
    let secret = secret_png(&dir.join("secret.png"));
    std::fs::create_dir_all(dir.join("outside")).unwrap();
    secret_png(&dir.join("outside/x.png"));
    std::os::unix::fs::symlink(dir.join("secret.png"), dir.join("img/link.png")).unwrap();
    std::os::unix::fs::symlink(dir.join("outside"), dir.join("img/outdir")).unwrap();
    std::os::unix::fs::symlink(dir.join("img/grass.png"), dir.join("img/inside.png")).unwrap();
    std::os::unix::fs::symlink(dir.join("secret.png"), dir.join("lab/link.png")).unwrap();
    let s = start_in(tmp, dir, &["--pairs", "lab/pairs.jsonl"], &[]);
    let bad = [
        "../secret.png",
        "%2e%2e/secret.png",
        "%2E%2E%2Fsecret.png",
        "..%2fsecret.png",
        "%2e%2e%5csecret.png",
        "..\\secret.png",
        "%252e%252e%252fsecret.png",
        "....//secret.png",
        "img/../../secret.png",
        "./../secret.png",
        "%2F..%2Fsecret.png",
        "/etc/passwd",
        "%2Fetc%2Fpasswd",
        "link.png",
        "outdir/x.png",
        "outdir%2Fx.png",
        "grass.png%00",
        "grass.png%00.jpg",
        "",
    ];
    let routes = [
        "/api/view?image=",
        "/api/maps?image=",
        "/api/file?path=",
        "/api/file?root=pairs&path=",
        "/api/view?root=pairs&image=",
    ];
    for route in routes {
        for p in bad {
            let r = get(&s.addr, &format!("{route}{p}"));
            assert!(
                matches!(r.status, 400 | 403 | 404),
                "{route}{p}: {} {:?}",
                r.status,
                String::from_utf8_lossy(&r.body)
            );
            assert!(
                r.body != secret && !r.body.starts_with(b"\x89PNG"),
                "{route}{p} served a file"
            );
            assert!(!r.error().is_empty(), "{route}{p}: no message");
        }
    }
    // mask uploads and the pair file name resolve the same way
    let png = mask_png(512, 512, &[(5, 5)]);
    for p in bad {
        let r = request(
            &s.addr,
            "POST",
            &format!("/api/mask?path={p}"),
            "Content-Type: image/png\r\n",
            &png,
        );
        assert!(
            matches!(r.status, 400 | 403 | 404),
            "mask {p}: {}",
            r.status
        );
    }
    for name in [
        "../x.jsonl",
        "/tmp/x.jsonl",
        "a/b.jsonl",
        ".hidden.jsonl",
        "x.txt",
        "..jsonl",
    ] {
        let r = post_json(
            &s.addr,
            "/api/pairs",
            &serde_json::json!({"op": "save_as", "name": name}),
        );
        assert_eq!(r.status, 400, "save_as {name}: {}", r.error());
    }
    for name in ["../site.safetensors", "/tmp/s.safetensors", "s.bin"] {
        let r = post_json(&s.addr, "/api/adapt", &serde_json::json!({"output": name}));
        assert_eq!(r.status, 400, "adapt output {name}: {}", r.error());
    }
    // request paths outside the routes
    for p in [
        "/../../etc/passwd",
        "/%2e%2e/%2e%2e/etc/passwd",
        "/img/grass.png",
        "/api/../Cargo.toml",
    ] {
        let r = get(&s.addr, p);
        assert!(matches!(r.status, 400 | 404), "{p}: {}", r.status);
    }
    // a link inside the root to a file inside it is served; links out are not listed
    assert_eq!(get(&s.addr, "/api/file?path=inside.png").status, 200);
    assert_eq!(get(&s.addr, "/api/view?image=inside.png").status, 200);
    let list = get(&s.addr, "/api/images").json();
    let names: Vec<&str> = list["images"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        ["grass.png", "gravel.png", "inside.png", "rocket.jpg"]
    );
    assert_eq!(list["outside"].as_array().unwrap().len(), 2, "{list}");
}

#[test]
fn bodies_and_headers_are_bounded() {
    let s = start(&["--pairs", "lab/pairs.jsonl"]);
    let big = vec![b' '; 2 << 20];
    let r = request(
        &s.addr,
        "POST",
        "/api/pairs",
        "Content-Type: application/json\r\n",
        &big,
    );
    assert_eq!(r.status, 413, "{:?}", String::from_utf8_lossy(&r.body));
    assert!(!r.error().is_empty());
    // chunked, no length: cut off at the bound all the same
    let mut req = format!(
        "POST /api/pairs HTTP/1.1\r\nHost: {}\r\nConnection: close\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n",
        s.addr
    )
    .into_bytes();
    for _ in 0..40 {
        req.extend_from_slice(format!("{:x}\r\n", 64 << 10).as_bytes());
        req.extend(std::iter::repeat_n(b' ', 64 << 10));
        req.extend_from_slice(b"\r\n");
    }
    req.extend_from_slice(b"0\r\n\r\n");
    assert_eq!(raw(&s.addr, &req).status, 413);
    let r = request(
        &s.addr,
        "POST",
        "/api/mask?path=grass.png",
        "Content-Type: image/png\r\n",
        &vec![0u8; 40 << 20],
    );
    assert_eq!(r.status, 413);
    // a header far beyond any real one: refused (431), nothing buffered without bound
    let mut req = format!("GET /api/state HTTP/1.1\r\nHost: {}\r\nX-Big: ", s.addr).into_bytes();
    req.extend(std::iter::repeat_n(b'a', 4 << 20));
    req.extend_from_slice(b"\r\n\r\n");
    let mut c = TcpStream::connect(&s.addr).unwrap();
    let _ = c.write_all(&req);
    let mut buf = Vec::new();
    let _ = c.read_to_end(&mut buf);
    if !buf.is_empty() {
        assert_eq!(parse(&buf).status, 431);
    }
    // still serving
    assert_eq!(get(&s.addr, "/api/state").status, 200);
}

#[test]
fn tokens_hosts_and_origins_are_checked() {
    let token = "abcdefghijklmnop0123";
    let s = start(&["--token", token]);
    let a = &s.addr;
    for (extra, why) in [
        ("", "no token"),
        (
            "Authorization: Bearer abcdefghijklmnop0124\r\n",
            "wrong bearer",
        ),
        (
            "Authorization: Bearer abcdefghijklmnop012\r\n",
            "short bearer",
        ),
        (
            "Cookie: travpro_token=abcdefghijklmnop0124\r\n",
            "wrong cookie",
        ),
        ("Cookie: other=abcdefghijklmnop0123\r\n", "another cookie"),
    ] {
        let r = request(a, "GET", "/api/state", extra, b"");
        assert_eq!(r.status, 401, "{why}");
        assert!(r.error().contains("token"), "{why}");
    }
    // the token in the query opens only the page, which trades it for a cookie
    assert_eq!(get(a, &format!("/api/state?token={token}")).status, 401);
    assert_eq!(get(a, "/?token=abcdefghijklmnop0124").status, 401);
    let r = get(a, &format!("/?token={token}"));
    assert_eq!(r.status, 303);
    assert_eq!(r.header("location"), Some("/"));
    let cookie = r.header("set-cookie").unwrap().to_string();
    assert!(
        cookie.starts_with(&format!("travpro_token={token};")) && cookie.contains("HttpOnly"),
        "{cookie}"
    );
    let r = request(
        a,
        "GET",
        "/api/state",
        &format!("Cookie: x=1; travpro_token={token}\r\n"),
        b"",
    );
    assert_eq!(r.status, 200);
    assert_eq!(r.json()["token"], true);
    let r = request(
        a,
        "GET",
        "/api/view?image=grass.png",
        &format!("Authorization: Bearer {token}\r\n"),
        b"",
    );
    assert_eq!(r.status, 200);
    assert_eq!(
        request(
            a,
            "GET",
            "/",
            &format!("Authorization: Bearer {token}\r\n"),
            b""
        )
        .status,
        200
    );
    drop(s);

    // without a token: loopback Host names only (no DNS rebinding), same-origin changes only
    let s = start(&["--pairs", "lab/pairs.jsonl"]);
    let a = &s.addr;
    let r = raw(
        a,
        b"GET /api/state HTTP/1.1\r\nHost: evil.example:8787\r\nConnection: close\r\n\r\n",
    );
    assert_eq!(r.status, 403);
    assert!(r.error().contains("loopback"));
    for host in ["localhost:1", "127.0.0.1", "[::1]:80", "127.1.2.3:9"] {
        let r = raw(
            a,
            format!("GET /api/state HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n")
                .as_bytes(),
        );
        assert_eq!(r.status, 200, "{host}");
    }
    let op = br#"{"op": "undo"}"#;
    let r = request(
        a,
        "POST",
        "/api/pairs",
        "Content-Type: application/json\r\nOrigin: http://evil.example\r\n",
        op,
    );
    assert_eq!(r.status, 403);
    let r = request(
        a,
        "POST",
        "/api/pairs",
        &format!("Content-Type: application/json\r\nOrigin: http://{a}\r\n"),
        op,
    );
    assert_eq!(
        r.status, 409,
        "same origin reaches the route: nothing to undo"
    );
    drop(s);

    // a non-loopback address needs a token, and a token must be long enough
    for args in [
        vec!["--listen", "0.0.0.0:0"],
        vec!["--listen", "127.0.0.1:0", "--token", "short"],
        vec![
            "--listen",
            "127.0.0.1:0",
            "--token",
            "has space in it 0123456789",
        ],
    ] {
        let o = Command::new(BIN)
            .arg("studio")
            .args(&args)
            .arg(".")
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2), "{args:?}");
        assert!(text(&o).contains("--token"), "{args:?}: {}", text(&o));
    }
}

#[test]
fn bad_requests_get_a_4xx_with_a_message() {
    let s = start(&["--pairs", "lab/pairs.jsonl"]);
    let a = &s.addr;
    let cases: Vec<(Resp, u16, &str)> = vec![
        (get(a, "/nowhere"), 404, "route"),
        (request(a, "DELETE", "/api/state", "", b""), 405, "method"),
        (get(a, "/api/view"), 400, "image"),
        (get(a, "/api/view?image=grass.png&view=bogus"), 400, "view"),
        (
            get(a, "/api/view?image=grass.png&scale=fixed:3,1"),
            400,
            "scale",
        ),
        (
            get(a, "/api/view?image=grass.png&legend=maybe"),
            400,
            "legend",
        ),
        (get(a, "/api/view?image=grass.png&bogus=1"), 400, "bogus"),
        (get(a, "/api/view?image=grass.png&site=true"), 409, "site"),
        (get(a, "/api/view?image=nothere.png"), 404, "nothere"),
        (get(a, "/api/split?share=2"), 400, "share"),
        (
            request(a, "POST", "/api/pairs", "", b"{not json"),
            400,
            "JSON",
        ),
        (
            post_json(a, "/api/pairs", &serde_json::json!({"op": "fly"})),
            400,
            "fly",
        ),
        (
            post_json(
                a,
                "/api/pairs",
                &serde_json::json!({"op": "delete", "index": 7}),
            ),
            400,
            "index",
        ),
        (
            post_json(a, "/api/pairs", &serde_json::json!({"op": "undo"})),
            409,
            "undo",
        ),
        (
            post_json(
                a,
                "/api/pairs",
                &serde_json::json!({"op": "add",
                "pos": {"root": "images", "image": "grass.png", "point": [512, 3]},
                "neg": {"root": "images", "image": "gravel.png", "point": [1, 1]}}),
            ),
            400,
            "outside",
        ),
        (
            post_json(
                a,
                "/api/pairs",
                &serde_json::json!({"op": "add",
                "pos": {"root": "images", "image": "grass.png"},
                "neg": {"root": "images", "image": "gravel.png", "point": [1, 1]}}),
            ),
            400,
            "point",
        ),
        (
            request(a, "POST", "/api/mask?path=grass.png", "", b"not a png"),
            400,
            "PNG",
        ),
        (
            request(
                a,
                "POST",
                "/api/mask?path=grass.png",
                "",
                &mask_png(10, 10, &[(1, 1)]),
            ),
            400,
            "512x512",
        ),
        (
            request(
                a,
                "POST",
                "/api/mask?path=grass.png",
                "",
                &mask_png(512, 512, &[]),
            ),
            400,
            "no pixel",
        ),
        (
            post_json(a, "/api/review", &serde_json::json!({"site": true})),
            409,
            "site",
        ),
        (
            post_json(a, "/api/adapt", &serde_json::json!({})),
            409,
            "2 pairs",
        ),
        (
            post_json(a, "/api/adapt", &serde_json::json!({"steps": 0})),
            400,
            "steps",
        ),
        (
            post_json(a, "/api/adapt", &serde_json::json!({"val_share": 1.5})),
            400,
            "val_share",
        ),
        (
            post_json(a, "/api/adapt", &serde_json::json!({"lr": -1})),
            400,
            "lr",
        ),
        (
            post_json(a, "/api/adapt", &serde_json::json!({"bogus": 1})),
            400,
            "bogus",
        ),
    ];
    for (r, status, word) in cases {
        assert_eq!(
            r.status,
            status,
            "{word}: {:?}",
            String::from_utf8_lossy(&r.body)
        );
        let msg = r.error();
        assert!(
            msg.contains(word) || status == 405 || status == 404 && word == "route",
            "{word}: {msg}"
        );
    }
    // malformed HTTP: the server answers 400 or closes, and goes on
    for junk in [
        &b"\x00\x01\x02\r\n\r\n"[..],
        b"GET\r\n\r\n",
        b"GET / HTTP/9.9\r\n\r\n",
    ] {
        let mut c = TcpStream::connect(a).unwrap();
        let _ = c.write_all(junk);
        let mut buf = Vec::new();
        let _ = c.read_to_end(&mut buf);
        if !buf.is_empty() {
            assert!(parse(&buf).status >= 400);
        }
    }
    // without --pairs the labelling routes say why
    let s2 = start(&[]);
    let r = get(&s2.addr, "/api/pairs");
    assert_eq!(r.status, 409);
    assert!(r.error().contains("--pairs"));
    assert_eq!(get(a, "/api/state").status, 200);
}

#[test]
fn the_server_survives_clients_leaving() {
    let s = start(&[]);
    let a = &s.addr;
    let want = get(a, "/api/view?image=rocket.jpg").body;
    for i in 0..20 {
        let mut c = TcpStream::connect(a).unwrap();
        // different options each time: a render, not a cached answer
        let q = format!(
            "GET /api/view?image=rocket.jpg&scale=fixed:-{i},1 HTTP/1.1\r\nHost: {a}\r\n\r\n"
        );
        c.write_all(q.as_bytes()).unwrap();
        if i % 2 == 0 {
            let mut b = [0u8; 100];
            let _ = c.read(&mut b);
        }
        drop(c); // mid-response, or before any of it
    }
    for _ in 0..10 {
        let mut c = TcpStream::connect(a).unwrap();
        c.write_all(b"GET /api/view?image=gra").unwrap(); // half a request line
    }
    for name in ["grass.png", "gravel.png"] {
        // queued GPU work whose client is gone
        let mut c = TcpStream::connect(a).unwrap();
        c.write_all(format!("GET /api/view?image={name} HTTP/1.1\r\nHost: {a}\r\n\r\n").as_bytes())
            .unwrap();
    }
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(get(a, "/api/state").status, 200);
    assert!(get(a, "/api/view?image=rocket.jpg").body == want);
    assert_eq!(get(a, "/api/view?image=gravel.png").status, 200);
}

#[test]
fn a_full_queue_answers_503_with_retry_after() {
    let (tmp, dir) = scene();
    let s = start_in(
        tmp,
        dir,
        &["--queue", "2"],
        &[("TRAVPRO_TEST_STUDIO_DELAY_MS", "1000")],
    );
    let help = Command::new(BIN)
        .args(["studio", "--help"])
        .output()
        .unwrap();
    assert!(
        text(&help).contains("503") && text(&help).contains("[default: 128]"),
        "{}",
        text(&help)
    );
    let a = s.addr.clone();
    let answers: Vec<Resp> = std::thread::scope(|sc| {
        let hs: Vec<_> = (0..12)
            .map(|i| {
                let a = a.clone();
                sc.spawn(move || get(&a, &format!("/api/maps?image={}", IMAGES[i % 3])))
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let busy: Vec<&Resp> = answers.iter().filter(|r| r.status == 503).collect();
    let ok = answers.iter().filter(|r| r.status == 200).count();
    assert!(!busy.is_empty(), "no 503 with 12 requests on a queue of 2");
    assert_eq!(
        busy.len() + ok,
        12,
        "{:?}",
        answers.iter().map(|r| r.status).collect::<Vec<_>>()
    );
    for r in busy {
        assert_eq!(r.header("retry-after"), Some("1"));
        assert!(r.error().contains("queue"));
    }
    for name in IMAGES {
        assert_eq!(get(&a, &format!("/api/view?image={name}")).status, 200);
    }
}

#[test]
fn a_hundred_concurrent_overlays_all_succeed_with_flat_memory() {
    let (tmp, dir) = scene();
    // 25 small generated images: 25 forward passes, 100 renders per round
    for i in 0..25u32 {
        let img = image::RgbImage::from_fn(160 + 8 * i, 96, |x, y| {
            image::Rgb([
                (x * 3 + i * 9) as u8,
                (y * 5) as u8,
                ((x + y + i) * 2) as u8,
            ])
        });
        img.save(dir.join(format!("img/gen{i:02}.png"))).unwrap();
    }
    let s = start_in(tmp, dir, &["--queue", "128"], &[]);
    let pid = s.child.id();
    let round = |k: usize| -> (Vec<u16>, f64) {
        let t = Instant::now();
        let a = s.addr.clone();
        let st = std::thread::scope(|sc| {
            let hs: Vec<_> = (0..100)
                .map(|i| {
                    let a = a.clone();
                    sc.spawn(move || {
                        let view = ["overlay", "d", "pi", "overlay"][i % 4];
                        let q = format!(
                            "/api/view?image=gen{:02}.png&view={view}&scale=fixed:-{k},{}",
                            i % 25,
                            1 + i % 4
                        );
                        get(&a, &q).status
                    })
                })
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        (st, t.elapsed().as_secs_f64())
    };
    let rss0 = rss_kib(pid);
    let (first, t1) = round(1);
    let rss1 = rss_kib(pid);
    let (second, t2) = round(2);
    let (third, t3) = round(3);
    let rss3 = rss_kib(pid);
    eprintln!(
        "load: 100 concurrent overlays: {t1:.1} s (25 forward passes + 100 renders), then {t2:.1} s, {t3:.1} s \
         (maps cached); RSS {} MiB at start, {} MiB after round 1, {} MiB after round 3",
        rss0 >> 10,
        rss1 >> 10,
        rss3 >> 10
    );
    for st in [&first, &second, &third] {
        assert!(st.iter().all(|&c| c == 200), "{st:?}");
    }
    assert!(t1 < 240.0 && t2 < 120.0 && t3 < 120.0, "{t1} {t2} {t3} s");
    // rendered views are cached (64 MiB bound): two more rounds must not grow the process much
    assert!(
        rss3 < rss1 + 48 * 1024,
        "RSS grew from {rss1} KiB to {rss3} KiB"
    );
}

fn lines(p: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or(serde_json::Value::Null))
        .collect()
}

#[test]
fn pairs_are_saved_edited_undone_and_never_overwritten_silently() {
    let (tmp, dir) = scene();
    std::fs::write(
        dir.join("lab/pairs.jsonl"),
        "{\"neg\":{\"image\":\"../img/gravel.png\",\"mask\":\"m.png\",\"label\":3},\"pos\":{\"image\":\"../img/grass.png\"},\"note\":\"kept\"}\n\nnot json\n",
    )
    .unwrap();
    let s = start_in(tmp, dir, &["--pairs", "lab/pairs.jsonl"], &[]);
    let (a, file) = (&s.addr, s.dir.join("lab/pairs.jsonl"));
    let v = get(a, "/api/pairs").json();
    assert_eq!(v["entries"].as_array().unwrap().len(), 2);
    assert!(v["entries"][1]["error"]
        .as_str()
        .unwrap()
        .contains("bad JSON"));
    let r = add(
        a,
        pt("grass.png", 10, 20),
        pt("rocket.jpg", 639, 426),
        "grass>sky",
    );
    assert_eq!(r.status, 200, "{}", r.error());
    let l = std::fs::read_to_string(&file).unwrap();
    let l: Vec<&str> = l.lines().collect();
    // lines the studio did not touch are written back as they were
    assert_eq!(l[0], "{\"neg\":{\"image\":\"../img/gravel.png\",\"mask\":\"m.png\",\"label\":3},\"pos\":{\"image\":\"../img/grass.png\"},\"note\":\"kept\"}");
    assert_eq!(l[1], "not json");
    assert_eq!(
        l[2],
        r#"{"pos": {"image": "../img/grass.png", "point": [10, 20]}, "neg": {"image": "../img/rocket.jpg", "point": [639, 426]}, "relation": "grass>sky"}"#
    );
    // a mask region: written beside the pair file, binary, with travpro's mark
    let r = request(
        a,
        "POST",
        "/api/mask?path=gravel.png",
        "Content-Type: image/png\r\n",
        &mask_png(512, 512, &[(3, 4), (500, 7)]),
    );
    assert_eq!(r.status, 200, "{}", r.error());
    let mask = r.json()["mask"].as_str().unwrap().to_string();
    assert_eq!(mask, "masks/gravel-1.png");
    let mp = s.dir.join("lab").join(&mask);
    assert!(
        travpro::pipeline::inputs::is_travpro_output(&mp),
        "a walk would take the mask for a photo"
    );
    let m = travpro::pipeline::pairs::read_mask(&mp).unwrap();
    assert_eq!((m.width, m.height), (512, 512));
    let on: Vec<usize> = (0..m.values.len()).filter(|&i| m.values[i] != 0).collect();
    assert_eq!(on, [4 * 512 + 3, 7 * 512 + 500]);
    assert!(m.values.iter().all(|&v| v == 0 || v == 255));
    let r = add(
        a,
        serde_json::json!({"root": "images", "image": "gravel.png", "mask": mask}),
        pt("grass.png", 1, 1),
        "",
    );
    assert_eq!(r.status, 200, "{}", r.error());
    assert_eq!(
        lines(&file)[3]["pos"],
        serde_json::json!({"image": "../img/gravel.png", "mask": "masks/gravel-1.png"})
    );
    assert!(lines(&file)[3].get("relation").is_none());
    // eval reads what the studio wrote
    let out = cli_any(&s.dir, &["eval", "--json", "--pairs", "lab/pairs.jsonl"]);
    assert!(out.contains("\"pairs\":2"), "{out}");
    // swap, relation, delete, undo
    post_json(
        a,
        "/api/pairs",
        &serde_json::json!({"op": "swap", "index": 2}),
    );
    assert_eq!(lines(&file)[2]["pos"]["image"], "../img/rocket.jpg");
    post_json(
        a,
        "/api/pairs",
        &serde_json::json!({"op": "relation", "index": 2, "relation": "sky<grass"}),
    );
    assert_eq!(lines(&file)[2]["relation"], "sky<grass");
    post_json(
        a,
        "/api/pairs",
        &serde_json::json!({"op": "delete", "index": 1}),
    );
    assert_eq!(std::fs::read_to_string(&file).unwrap().lines().count(), 3);
    for _ in 0..3 {
        assert_eq!(
            post_json(a, "/api/pairs", &serde_json::json!({"op": "undo"})).status,
            200
        );
    }
    assert_eq!(lines(&file)[2]["pos"]["image"], "../img/grass.png");
    assert_eq!(lines(&file)[2]["relation"], "grass>sky");
    // someone else writes the file: the next change is refused and the file is left alone
    std::fs::write(
        &file,
        "{\"pos\":{\"image\":\"../img/grass.png\"},\"neg\":{\"image\":\"../img/gravel.png\"}}\n",
    )
    .unwrap();
    let theirs = std::fs::read(&file).unwrap();
    let r = add(a, pt("grass.png", 1, 2), pt("gravel.png", 3, 4), "x");
    assert_eq!(r.status, 409);
    assert!(r.error().contains("changed on disk"));
    assert!(r.json()["pairs"]["conflict"] == true);
    assert_eq!(std::fs::read(&file).unwrap(), theirs);
    assert_eq!(
        add(a, pt("grass.png", 1, 2), pt("gravel.png", 3, 4), "y").status,
        409
    );
    assert_eq!(std::fs::read(&file).unwrap(), theirs);
    // save under another name: everything made here, in the same folder
    let r = post_json(
        a,
        "/api/pairs",
        &serde_json::json!({"op": "save_as", "name": "pairs.jsonl"}),
    );
    assert_eq!(r.status, 409, "an existing name is refused");
    let r = post_json(
        a,
        "/api/pairs",
        &serde_json::json!({"op": "save_as", "name": "mine.jsonl"}),
    );
    assert_eq!(r.status, 200, "{}", r.error());
    let mine = s.dir.join("lab/mine.jsonl");
    assert_eq!(lines(&mine).len(), 6);
    assert_eq!(std::fs::read(&file).unwrap(), theirs);
    assert_eq!(
        add(a, pt("grass.png", 5, 5), pt("gravel.png", 6, 6), "z").status,
        200
    );
    assert_eq!(lines(&mine).len(), 7);
    assert_eq!(get(a, "/api/state").json()["pairs"], "mine.jsonl");
    // reload: back to what is on disk
    std::fs::write(&mine, "").unwrap();
    assert_eq!(
        add(a, pt("grass.png", 5, 5), pt("gravel.png", 6, 6), "z").status,
        409
    );
    let r = post_json(a, "/api/pairs", &serde_json::json!({"op": "reload"}));
    assert_eq!(r.status, 200);
    assert_eq!(r.json()["entries"].as_array().unwrap().len(), 0);
    assert_eq!(
        add(a, pt("grass.png", 5, 5), pt("gravel.png", 6, 6), "z").status,
        200
    );
    assert_eq!(lines(&mine).len(), 1);
}

#[test]
fn review_is_eval_and_adapt_is_the_cli_on_the_split_files() {
    let s = start(&["--pairs", "lab/pairs.jsonl"]);
    let a = &s.addr;
    let pts = [
        (
            ("grass.png", 100, 100),
            ("gravel.png", 400, 50),
            "grass>gravel",
        ),
        (
            ("grass.png", 300, 420),
            ("rocket.jpg", 300, 400),
            "grass>rock",
        ),
        (
            ("rocket.jpg", 320, 410),
            ("rocket.jpg", 600, 30),
            "ground>sky",
        ),
        (
            ("gravel.png", 20, 500),
            ("rocket.jpg", 100, 100),
            "gravel>sky",
        ),
        (
            ("grass.png", 256, 256),
            ("gravel.png", 256, 256),
            "grass>gravel",
        ),
        (("gravel.png", 5, 5), ("rocket.jpg", 630, 5), "gravel>sky"),
    ];
    for ((i1, x1, y1), (i2, x2, y2), rel) in pts {
        assert_eq!(add(a, pt(i1, x1, y1), pt(i2, x2, y2), rel).status, 200);
    }
    let r = post_json(a, "/api/review", &serde_json::json!({}));
    assert_eq!(r.status, 200, "{}", r.error());
    let v = r.json();
    let want: serde_json::Value = serde_json::from_str(&cli(
        &s.dir,
        &["eval", "--json", "--pairs", "lab/pairs.jsonl"],
    ))
    .unwrap();
    assert_eq!(v["eval"], want);
    // the wrong pairs, worst first, are those with margin ≤ 0
    let margins: Vec<f64> = v["margins"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["margin"].as_f64().unwrap())
        .collect();
    let wrong: Vec<f64> = v["wrong"]
        .as_array()
        .unwrap()
        .iter()
        .map(|w| w["margin"].as_f64().unwrap())
        .collect();
    let mut expect: Vec<f64> = margins.iter().copied().filter(|&m| m <= 0.0).collect();
    expect.sort_by(f64::total_cmp);
    assert_eq!(wrong, expect);
    let correct = margins.iter().filter(|&&m| m > 0.0).count() as f64;
    assert_eq!(want["accuracy"].as_f64().unwrap(), correct / 6.0);

    let split = get(a, "/api/split?seed=7&share=0.34").json();
    let r = post_json(
        a,
        "/api/adapt",
        &serde_json::json!({"split_seed": 7, "val_share": 0.34, "steps": 60, "lr": 0.1, "output": "s.safetensors"}),
    );
    assert_eq!(r.status, 200, "{}", r.error());
    let v = r.json();
    assert_eq!(v["split"]["train"], split["train"]);
    assert_eq!(v["split"]["val"], split["val"]);
    assert_eq!(v["val_pairs"], 2);
    assert_eq!(v["train_pairs"], 4);
    // the split files hold the pair file's lines
    let all: Vec<String> = std::fs::read_to_string(s.dir.join("lab/pairs.jsonl"))
        .unwrap()
        .lines()
        .map(String::from)
        .collect();
    for (kind, key) in [("train", "train"), ("val", "val")] {
        let got = std::fs::read_to_string(s.dir.join(format!("lab/pairs.{kind}.jsonl"))).unwrap();
        let want: Vec<&str> = v["split"][key]
            .as_array()
            .unwrap()
            .iter()
            .map(|l| all[l.as_u64().unwrap() as usize - 1].as_str())
            .collect();
        assert_eq!(got.lines().collect::<Vec<_>>(), want);
    }
    cli(
        &s.dir,
        &[
            "adapt",
            "--pairs",
            "lab/pairs.train.jsonl",
            "--val",
            "lab/pairs.val.jsonl",
            "--steps",
            "60",
            "--lr",
            "0.1",
            "-o",
            "cli.safetensors",
        ],
    );
    let site = std::fs::read(s.dir.join("lab/s.safetensors")).unwrap();
    assert!(
        site == std::fs::read(s.dir.join("cli.safetensors")).unwrap(),
        "the studio's site file is not adapt's"
    );
    // with the site: review is eval --adapter, the overlay is score --adapter's
    let r = post_json(a, "/api/review", &serde_json::json!({"site": true}));
    let want: serde_json::Value = serde_json::from_str(&cli(
        &s.dir,
        &[
            "eval",
            "--json",
            "--pairs",
            "lab/pairs.jsonl",
            "--adapter",
            "lab/s.safetensors",
        ],
    ))
    .unwrap();
    assert_eq!(r.json()["eval"], want);
    let after = &v["accuracy"]["after"]["val"];
    let want_val: serde_json::Value = serde_json::from_str(&cli(
        &s.dir,
        &[
            "eval",
            "--json",
            "--pairs",
            "lab/pairs.val.jsonl",
            "--adapter",
            "lab/s.safetensors",
        ],
    ))
    .unwrap();
    assert_eq!(after, &want_val);
    cli(
        &s.dir,
        &[
            "score",
            "-q",
            "--save",
            "png",
            "--adapter",
            "lab/s.safetensors",
            "-o",
            "withsite",
            "img",
        ],
    );
    let r = get(a, "/api/view?image=gravel.png&site=true");
    assert!(r.body == std::fs::read(s.dir.join("withsite/gravel.png")).unwrap());
    assert_eq!(get(a, "/api/state").json()["site"]["name"], "s.safetensors");
}
