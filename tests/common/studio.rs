//! The studio's test harness (tests/studio.rs, tests/studio_hostile.rs): the binary started on a
//! free loopback port over copies of examples/images, raw HTTP/1.1 requests over TcpStream.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

pub const BIN: &str = env!("CARGO_BIN_EXE_travpro");
pub const IMAGES: [&str; 3] = ["grass.png", "gravel.png", "rocket.jpg"];

/// A studio serving `dir/img` (copies of examples/images), killed on drop.
pub struct Studio {
    pub child: Child,
    pub addr: String,
    pub dir: PathBuf,
    _tmp: tempfile::TempDir,
}

impl Drop for Studio {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub fn scene() -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().to_path_buf();
    std::fs::create_dir_all(dir.join("img")).unwrap();
    std::fs::create_dir_all(dir.join("lab")).unwrap();
    let ex = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/images");
    for n in IMAGES {
        std::fs::copy(ex.join(n), dir.join("img").join(n)).unwrap();
    }
    (tmp, dir)
}

pub fn start_in(
    tmp: tempfile::TempDir,
    dir: PathBuf,
    args: &[&str],
    env: &[(&str, &str)],
) -> Studio {
    launch(tmp, dir, args, env, None)
}

/// Starts the studio in `dir` on a free loopback port, its stderr in `dir/studio.stderr`; with
/// `nofile`, through `sh -c 'ulimit -n N; exec …'` (the same process: `child.id()` is the studio).
pub fn launch(
    tmp: tempfile::TempDir,
    dir: PathBuf,
    args: &[&str],
    env: &[(&str, &str)],
    nofile: Option<u32>,
) -> Studio {
    let mut c = match nofile {
        None => Command::new(BIN),
        Some(n) => {
            let mut c = Command::new("sh");
            c.args(["-c", &format!("ulimit -n {n} && exec \"$0\" \"$@\""), BIN]);
            c
        }
    };
    let log = std::fs::File::create(dir.join("studio.stderr")).unwrap();
    c.current_dir(&dir)
        .arg("studio")
        .args(["--listen", "127.0.0.1:0"])
        .args(args)
        .arg("img")
        .stdout(Stdio::piped())
        .stderr(log);
    for (k, v) in env {
        c.env(k, v);
    }
    let mut child = c.spawn().unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = line
        .split("http://")
        .nth(1)
        .and_then(|r| r.split('/').next())
        .unwrap_or_else(|| {
            panic!(
                "no URL in {line:?}: {}",
                std::fs::read_to_string(dir.join("studio.stderr")).unwrap_or_default()
            )
        })
        .to_string();
    Studio {
        child,
        addr,
        dir,
        _tmp: tmp,
    }
}

impl Studio {
    /// What the studio wrote to stderr so far.
    pub fn stderr(&self) -> String {
        std::fs::read_to_string(self.dir.join("studio.stderr")).unwrap_or_default()
    }
}

pub fn start(args: &[&str]) -> Studio {
    let (tmp, dir) = scene();
    start_in(tmp, dir, args, &[])
}

#[derive(Debug)]
pub struct Resp {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Resp {
    pub fn header(&self, k: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(n, _)| n.eq_ignore_ascii_case(k))
            .map(|(_, v)| v.as_str())
    }
    pub fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&self.body)))
    }
    pub fn error(&self) -> String {
        self.json()["error"]
            .as_str()
            .unwrap_or_else(|| panic!("no error message: {self:?}"))
            .to_string()
    }
}

/// One raw request (`Connection: close` is the caller's), the whole answer read back.
pub fn raw(addr: &str, req: &[u8]) -> Resp {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(300))).unwrap();
    // a server may answer (413) and close before the whole body is sent
    let _ = s.write_all(req);
    let mut buf = Vec::new();
    let _ = s.read_to_end(&mut buf);
    parse(&buf)
}

pub fn parse(buf: &[u8]) -> Resp {
    let end = buf
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .unwrap_or_else(|| panic!("no HTTP answer: {:?}", String::from_utf8_lossy(buf)));
    let head = String::from_utf8_lossy(&buf[..end]).into_owned();
    let mut lines = head.split("\r\n");
    let status = lines
        .next()
        .unwrap()
        .split(' ')
        .nth(1)
        .unwrap()
        .parse()
        .unwrap();
    let headers: Vec<(String, String)> = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
        .collect();
    let mut body = buf[end + 4..].to_vec();
    let chunked = headers
        .iter()
        .any(|(k, v)| k.eq_ignore_ascii_case("transfer-encoding") && v.contains("chunked"));
    if chunked {
        body = dechunk(&body);
    }
    Resp {
        status,
        headers,
        body,
    }
}

pub fn dechunk(mut b: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    loop {
        let nl = b.windows(2).position(|w| w == b"\r\n").unwrap();
        let n = usize::from_str_radix(std::str::from_utf8(&b[..nl]).unwrap().trim(), 16).unwrap();
        if n == 0 {
            return out;
        }
        out.extend_from_slice(&b[nl + 2..nl + 2 + n]);
        b = &b[nl + 4 + n..];
    }
}

pub fn request(addr: &str, method: &str, path: &str, extra: &str, body: &[u8]) -> Resp {
    let mut req = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Length: {}\r\n{extra}\r\n",
        body.len()
    )
    .into_bytes();
    req.extend_from_slice(body);
    raw(addr, &req)
}

pub fn get(addr: &str, path: &str) -> Resp {
    request(addr, "GET", path, "", b"")
}

pub fn post_json(addr: &str, path: &str, v: &serde_json::Value) -> Resp {
    request(
        addr,
        "POST",
        path,
        "Content-Type: application/json\r\n",
        v.to_string().as_bytes(),
    )
}

pub fn rss_kib(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap()
}

/// A gray+alpha PNG of `w`×`h` whose `on` pixels are opaque white (a region drawn in the page).
pub fn mask_png(w: u32, h: u32, on: &[(u32, u32)]) -> Vec<u8> {
    let mut img = image::RgbaImage::new(w, h);
    for &(x, y) in on {
        img.put_pixel(x, y, image::Rgba([255, 255, 255, 255]));
    }
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .unwrap();
    out
}

pub fn add(a: &str, pos: serde_json::Value, neg: serde_json::Value, rel: &str) -> Resp {
    post_json(
        a,
        "/api/pairs",
        &serde_json::json!({"op": "add", "pos": pos, "neg": neg, "relation": rel}),
    )
}

pub fn pt(image: &str, x: u32, y: u32) -> serde_json::Value {
    serde_json::json!({"root": "images", "image": image, "point": [x, y]})
}
