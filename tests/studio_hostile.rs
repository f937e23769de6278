//! `travpro studio` under hostile clients (loopback only, each test bounded in connections and in
//! time): a full descriptor table backs off and recovers; 5,000 half-sent connections hold at most
//! the cap (`--max-connections`, default 256) while a normal request is answered, each is closed
//! within the header timeout, memory stays flat; idle kept-alive connections close at the header
//! timeout; a body sent a byte a second is cut at the body timeout (408) with nothing written; a
//! review or an adapt run outlasting the header timeout still answers, and a new connection finding
//! every place busy is closed unread; a client that reads none of its answers holds its place only
//! until the body timeout; the token, Host and Origin checks hold on every route. The
//! timeouts are short here (1–2 s) so the suite stays quick; the floods run one at a time (their
//! timings are what they check).

mod common;
use common::studio::*;
use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The floods one at a time.
static FLOOD: Mutex<()> = Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    FLOOD.lock().unwrap_or_else(|e| e.into_inner())
}

/// Raises this process's soft descriptor limit to `want` (the hard limit must allow it): the
/// clients' sockets are ours, and the studio inherits the limit.
fn descriptors(want: u64) {
    let mut r = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    assert_eq!(unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut r) }, 0);
    if r.rlim_cur >= want {
        return;
    }
    assert!(
        r.rlim_max >= want,
        "this test needs {want} descriptors; the hard limit is {} (raise it: ulimit -Hn)",
        r.rlim_max
    );
    r.rlim_cur = want;
    assert_eq!(unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &r) }, 0);
}

/// The descriptors a process holds now.
fn fds(pid: u32) -> usize {
    std::fs::read_dir(format!("/proc/{pid}/fd"))
        .map(|d| d.count())
        .unwrap_or(0)
}

/// The most descriptors and the most resident memory (KiB) a process held while it ran.
struct Sampler {
    stop: std::sync::Arc<AtomicBool>,
    thread: std::thread::JoinHandle<(usize, u64)>,
}

impl Sampler {
    fn start(pid: u32) -> Sampler {
        let stop = std::sync::Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let thread = std::thread::spawn(move || {
            let (mut f, mut m) = (0, 0);
            while !s.load(Ordering::SeqCst) {
                f = f.max(fds(pid));
                m = m.max(rss_kib(pid));
                std::thread::sleep(Duration::from_millis(2));
            }
            (f, m)
        });
        Sampler { stop, thread }
    }
    fn stop(self) -> (usize, u64) {
        self.stop.store(true, Ordering::SeqCst);
        self.thread.join().unwrap()
    }
}

/// Half a request: the head never ends.
fn half_sent(addr: &str) -> Vec<u8> {
    format!("GET / HTTP/1.1\r\nHost: {addr}\r\nX-a: ").into_bytes()
}

/// Watches sockets handed over with the time to count from until the server closes each (EOF or
/// reset), or until `give_up` after the last one came; how long each took, and those still open.
fn watch_closes(
    rx: mpsc::Receiver<(TcpStream, Instant)>,
    give_up: Duration,
) -> (Vec<Duration>, usize) {
    let mut open: Vec<(TcpStream, Instant)> = vec![];
    let mut took = vec![];
    let mut last = Instant::now();
    let mut senders_done = false;
    let mut buf = [0u8; 4096];
    loop {
        loop {
            match rx.try_recv() {
                Ok((s, t)) => {
                    s.set_nonblocking(true).unwrap();
                    open.push((s, t));
                    last = Instant::now();
                }
                Err(mpsc::TryRecvError::Empty) => break,
                Err(mpsc::TryRecvError::Disconnected) => {
                    senders_done = true;
                    break;
                }
            }
        }
        open.retain_mut(|(s, t)| loop {
            match s.read(&mut buf) {
                Ok(0) => {
                    took.push(t.elapsed());
                    return false;
                }
                Ok(_) => continue,
                Err(e) if e.kind() == ErrorKind::WouldBlock => return true,
                Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                Err(_) => {
                    took.push(t.elapsed());
                    return false;
                }
            }
        });
        if senders_done && (open.is_empty() || last.elapsed() > give_up) {
            return (took, open.len());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn ms(d: Duration) -> u128 {
    d.as_millis()
}

/// Under `ulimit -n 64`, 200 connections that send half a head fill the descriptor table: accept
/// fails with EMFILE, the loop backs off (a timer: the runtime has them now), and the studio
/// neither panics nor exits; once they are closed a normal request is answered.
#[test]
fn a_full_descriptor_table_backs_off_and_recovers() {
    let _one = one_at_a_time();
    descriptors(4096);
    let (tmp, dir) = scene();
    let mut s = launch(tmp, dir, &["--header-timeout", "2"], &[], Some(64));
    let a = s.addr.clone();
    assert_eq!(get(&a, "/api/state").status, 200);
    let t = Instant::now();
    let mut held = vec![];
    for _ in 0..200 {
        let mut c = TcpStream::connect(&a).unwrap();
        let _ = c.write_all(&half_sent(&a));
        held.push(c);
    }
    std::thread::sleep(Duration::from_millis(1500));
    assert!(s.child.try_wait().unwrap().is_none(), "{}", s.stderr());
    drop(held);
    let t_closed = Instant::now();
    // the backlog they left (closed by now) is taken and dropped; then ours is answered
    let r = get(&a, "/api/state");
    let answered = t_closed.elapsed();
    assert_eq!(r.status, 200);
    assert!(s.child.try_wait().unwrap().is_none(), "{}", s.stderr());
    let log = s.stderr();
    eprintln!(
        "ulimit -n 64: 200 half-sent connections in {} ms; after they closed a request answered in {} ms; \
         the studio's log:\n{log}",
        ms(t_closed - t),
        ms(answered)
    );
    assert!(answered < Duration::from_secs(5), "{answered:?}");
    assert!(!log.contains("panicked"), "{log}");
    let lines: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("in the last second"))
        .collect();
    assert!(
        lines.iter().any(|l| l.contains("Too many open files")),
        "no EMFILE in the log: {log}"
    );
    // at most a line a second
    let secs = t.elapsed().as_secs_f64();
    assert!(
        lines.len() as f64 <= secs + 1.0,
        "{} lines in {secs:.1} s",
        lines.len()
    );
}

/// 5,000 connections that send half a head, from two threads as fast as they can, at the default
/// cap: the studio holds at most 256 (its descriptors, sampled every 2 ms), closes each within the
/// header timeout + 2 s (the oldest waiting one makes room for each new one), answers a normal
/// request within 1 s in the middle of the flood, and its memory barely grows.
#[test]
fn five_thousand_half_sent_connections_hold_at_most_the_cap() {
    let _one = one_at_a_time();
    descriptors(16384);
    const FLOOD_N: usize = 5000;
    const CAP: usize = 256;
    let timeout = Duration::from_secs(1);
    let s = start(&["--header-timeout", "1"]);
    let (a, pid) = (s.addr.clone(), s.child.id());
    assert_eq!(get(&a, "/api/state").status, 200);
    std::thread::sleep(Duration::from_millis(300));
    let (fd0, rss0) = (fds(pid), rss_kib(pid));
    let sampler = Sampler::start(pid);
    let opened = AtomicUsize::new(0);
    let t0 = Instant::now();
    let (tx, rx) = mpsc::channel();
    let (took, still_open, normal) = std::thread::scope(|sc| {
        let watcher = sc.spawn(move || watch_closes(rx, timeout + Duration::from_secs(4)));
        for _ in 0..2 {
            let (tx, a, opened) = (tx.clone(), a.clone(), &opened);
            sc.spawn(move || {
                let at: SocketAddr = a.parse().unwrap();
                for _ in 0..FLOOD_N / 2 {
                    let mut c = TcpStream::connect_timeout(&at, Duration::from_secs(10)).unwrap();
                    let t = Instant::now();
                    let _ = c.write_all(&half_sent(&a));
                    tx.send((c, t)).unwrap();
                    opened.fetch_add(1, Ordering::SeqCst);
                }
            });
        }
        drop(tx);
        let normal = sc.spawn(|| {
            while opened.load(Ordering::SeqCst) < FLOOD_N / 2 {
                std::thread::yield_now();
            }
            let (t, at) = (Instant::now(), opened.load(Ordering::SeqCst));
            let r = get(&a, "/api/state");
            (r.status, t.elapsed(), at, opened.load(Ordering::SeqCst))
        });
        let (took, still_open) = watcher.join().unwrap();
        (took, still_open, normal.join().unwrap())
    });
    let flood_s = t0.elapsed().as_secs_f64();
    let (fd_max, rss_max) = sampler.stop();
    let worst = took.iter().max().copied().unwrap_or_default();
    let held_max = fd_max.saturating_sub(fd0);
    eprintln!(
        "flood: {FLOOD_N} half-sent connections: all closed after {flood_s:.1} s, the slowest {} ms after it \
         opened; at most {held_max} descriptors above the {fd0} before (cap {CAP}); a normal request \
         sent after {} of them (answered after {}): {} in {} ms; RSS {} MiB before, {} MiB at the peak \
         (+{:.1} MiB)",
        ms(worst),
        normal.2,
        normal.3,
        normal.0,
        ms(normal.1),
        rss0 >> 10,
        rss_max >> 10,
        (rss_max.saturating_sub(rss0)) as f64 / 1024.0
    );
    assert_eq!(still_open, 0, "connections the studio never closed");
    assert_eq!(took.len(), FLOOD_N);
    assert!(worst <= timeout + Duration::from_secs(2), "{worst:?}");
    // the cap, and the one accepted socket the loop holds while the one it evicted goes
    assert!(
        held_max <= CAP + 1,
        "{held_max} descriptors held above {fd0}"
    );
    assert_eq!(normal.0, 200);
    assert!(normal.1 < Duration::from_secs(1), "{:?}", normal.1);
    assert!(
        normal.2 < FLOOD_N,
        "the normal request came after the flood"
    );
    assert!(
        rss_max < rss0 + 40 * 1024,
        "RSS grew from {rss0} KiB to {rss_max} KiB"
    );
    // all gone: the descriptors are back where they were
    std::thread::sleep(Duration::from_millis(200));
    assert!(
        fds(pid) <= fd0 + 1,
        "{} descriptors after, {fd0} before",
        fds(pid)
    );
    assert_eq!(get(&a, "/api/state").status, 200);
}

/// One full answer (Content-Length) read off a kept-alive connection.
fn read_answer(c: &mut TcpStream) -> Resp {
    let mut buf = vec![];
    let mut b = [0u8; 8192];
    loop {
        let n = c.read(&mut b).unwrap();
        assert!(n > 0, "closed before an answer");
        buf.extend_from_slice(&b[..n]);
        if let Some(end) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            let head = String::from_utf8_lossy(&buf[..end]).to_ascii_lowercase();
            let len: usize = head
                .lines()
                .find_map(|l| l.strip_prefix("content-length:"))
                .map(|v| v.trim().parse().unwrap())
                .expect("a Content-Length");
            while buf.len() < end + 4 + len {
                let n = c.read(&mut b).unwrap();
                assert!(n > 0, "closed mid-answer");
                buf.extend_from_slice(&b[..n]);
            }
            return parse(&buf);
        }
    }
}

/// 1,000 connections, each left idle after one answered request (HTTP/1.1 keeps it alive), are
/// closed by the studio at the header timeout (1 s here), not before, not much after.
#[test]
fn idle_kept_alive_connections_close_at_the_header_timeout() {
    let _one = one_at_a_time();
    descriptors(8192);
    const N: usize = 1000;
    let timeout = Duration::from_secs(1);
    let s = start(&["--header-timeout", "1", "--max-connections", "1100"]);
    let (a, pid) = (s.addr.clone(), s.child.id());
    assert_eq!(get(&a, "/api/state").status, 200);
    std::thread::sleep(Duration::from_millis(200));
    let fd0 = fds(pid);
    let (tx, rx) = mpsc::channel();
    let t0 = Instant::now();
    let (took, still_open) = std::thread::scope(|sc| {
        let watcher = sc.spawn(move || watch_closes(rx, timeout + Duration::from_secs(4)));
        let req = format!("GET /api/state HTTP/1.1\r\nHost: {a}\r\n\r\n");
        for _ in 0..N {
            let mut c = TcpStream::connect(&a).unwrap();
            c.write_all(req.as_bytes()).unwrap();
            let r = read_answer(&mut c);
            assert_eq!(r.status, 200);
            assert_ne!(r.header("connection"), Some("close"));
            tx.send((c, Instant::now())).unwrap();
        }
        drop(tx);
        watcher.join().unwrap()
    });
    let (lo, hi) = (
        took.iter().min().copied().unwrap_or_default(),
        took.iter().max().copied().unwrap_or_default(),
    );
    eprintln!(
        "keep-alive: {N} idle connections (one request each, all sent in {} ms) closed {}–{} ms after \
         their answer (header timeout {} ms)",
        ms(t0.elapsed()) - ms(hi),
        ms(lo),
        ms(hi),
        ms(timeout)
    );
    assert_eq!(still_open, 0);
    assert_eq!(took.len(), N);
    // the timer starts when the answer is written, a little before this side has read it
    assert!(lo >= timeout - Duration::from_millis(100), "{lo:?}");
    assert!(hi <= timeout + Duration::from_secs(2), "{hi:?}");
    std::thread::sleep(Duration::from_millis(200));
    assert!(
        fds(pid) <= fd0 + 1,
        "{} descriptors after, {fd0} before",
        fds(pid)
    );
}

/// Sends `head` then `body` a byte a second until the server answers; the answer and when.
fn trickle(addr: &str, head: &str, body: &[u8]) -> (Resp, Duration) {
    let mut c = TcpStream::connect(addr).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let t = Instant::now();
    c.write_all(head.as_bytes()).unwrap();
    let mut w = c.try_clone().unwrap();
    let done = std::sync::Arc::new(AtomicBool::new(false));
    let d = done.clone();
    let body = body.to_vec();
    let writer = std::thread::spawn(move || {
        for b in body {
            if d.load(Ordering::SeqCst) || w.write_all(&[b]).is_err() {
                return;
            }
            std::thread::sleep(Duration::from_secs(1));
        }
    });
    let mut buf = vec![];
    let _ = c.read_to_end(&mut buf);
    let took = t.elapsed();
    done.store(true, Ordering::SeqCst);
    writer.join().unwrap();
    (parse(&buf), took)
}

/// A mask upload and a pair-file change sent a byte a second: each is cut with 408 at the body
/// timeout (2 s here) and the connection closed; no `masks/<image>-<n>.png` appears and the pair
/// file is byte for byte what it was. The header timeout (1 s) does not cut a body.
#[test]
fn a_body_sent_a_byte_a_second_is_cut_at_the_body_timeout() {
    let (tmp, dir) = scene();
    let pairs = dir.join("lab/pairs.jsonl");
    std::fs::write(
        &pairs,
        "{\"pos\":{\"image\":\"../img/grass.png\",\"point\":[1,2]},\"neg\":{\"image\":\"../img/gravel.png\",\"point\":[3,4]}}\n",
    )
    .unwrap();
    let before = std::fs::read(&pairs).unwrap();
    let s = start_in(
        tmp,
        dir,
        &[
            "--pairs",
            "lab/pairs.jsonl",
            "--header-timeout",
            "1",
            "--body-timeout",
            "2",
        ],
        &[],
    );
    let a = s.addr.clone();
    let png = mask_png(512, 512, &[(5, 5)]);
    let op = br#"{"op": "add", "pos": {"root": "images", "image": "grass.png", "point": [9, 9]}, "neg": {"root": "images", "image": "gravel.png", "point": [8, 8]}}"#;
    let ((mask, t_mask), (pair, t_pair)) = std::thread::scope(|sc| {
        let m = sc.spawn(|| {
            trickle(
                &a,
                &format!(
                    "POST /api/mask?path=grass.png HTTP/1.1\r\nHost: {a}\r\nContent-Type: image/png\r\nContent-Length: {}\r\n\r\n",
                    png.len()
                ),
                &png,
            )
        });
        let p = sc.spawn(|| {
            trickle(
                &a,
                &format!(
                    "POST /api/pairs HTTP/1.1\r\nHost: {a}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
                    op.len()
                ),
                op,
            )
        });
        (m.join().unwrap(), p.join().unwrap())
    });
    eprintln!(
        "slow bodies: the mask cut after {} ms ({}), the pair change after {} ms ({})",
        ms(t_mask),
        mask.status,
        ms(t_pair),
        pair.status
    );
    for (r, t) in [(&mask, t_mask), (&pair, t_pair)] {
        assert_eq!(r.status, 408, "{:?}", String::from_utf8_lossy(&r.body));
        assert!(r.error().contains("--body-timeout"), "{}", r.error());
        assert_eq!(r.header("connection"), Some("close"));
        assert!(
            t >= Duration::from_millis(1900) && t < Duration::from_millis(3500),
            "{t:?}"
        );
    }
    let masks = s.dir.join("lab/masks");
    let made: Vec<_> = std::fs::read_dir(&masks)
        .map(|d| d.map(|e| e.unwrap().file_name()).collect())
        .unwrap_or_default();
    assert!(made.is_empty(), "{made:?}");
    assert_eq!(std::fs::read(&pairs).unwrap(), before);
    // the same requests sent at once are taken
    let r = request(
        &a,
        "POST",
        "/api/mask?path=grass.png",
        "Content-Type: image/png\r\n",
        &png,
    );
    assert_eq!(r.status, 200, "{}", r.error());
    assert_eq!(r.json()["mask"], "masks/grass-1.png");
}

/// Review and adapt wait for the GPU (here 2 s more per job, the test hook) far beyond the 1 s
/// header timeout and still answer; meanwhile, with `--max-connections 1` and that one place in a
/// request, a new connection is closed at once without an answer; afterwards it is served again.
#[test]
fn review_and_adapt_outlast_the_header_timeout() {
    let (tmp, dir) = scene();
    let s = start_in(
        tmp,
        dir,
        &[
            "--pairs",
            "lab/pairs.jsonl",
            "--header-timeout",
            "1",
            "--max-connections",
            "1",
        ],
        &[("TRAVPRO_TEST_STUDIO_DELAY_MS", "2000")],
    );
    let a = s.addr.clone();
    for i in 0..6 {
        let r = add(
            &a,
            pt("grass.png", 50 + 60 * i, 100 + 50 * i),
            pt("rocket.jpg", 30 + 90 * i, 20),
            "grass>sky",
        );
        assert_eq!(r.status, 200, "{}", r.error());
    }
    let slow = Duration::from_millis(2000);
    std::thread::scope(|sc| {
        let job = sc.spawn(|| {
            let t = Instant::now();
            let r = post_json(
                &a,
                "/api/adapt",
                &serde_json::json!({"steps": 10, "output": "s.safetensors"}),
            );
            (r, t.elapsed())
        });
        // the one place is in a request: a new connection is closed unread, at once
        std::thread::sleep(Duration::from_millis(700));
        let t = Instant::now();
        let mut c = TcpStream::connect(&a).unwrap();
        c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let _ = c.write_all(format!("GET /api/state HTTP/1.1\r\nHost: {a}\r\n\r\n").as_bytes());
        let mut buf = vec![];
        let _ = c.read_to_end(&mut buf);
        let refused = t.elapsed();
        let (r, took) = job.join().unwrap();
        eprintln!(
            "adapt: answered {} after {} ms (header timeout 1000 ms); a new connection meanwhile \
             closed unread after {} ms",
            r.status,
            ms(took),
            ms(refused)
        );
        assert!(buf.is_empty(), "{:?}", String::from_utf8_lossy(&buf));
        assert!(refused < Duration::from_secs(1), "{refused:?}");
        assert_eq!(r.status, 200, "{}", r.error());
        assert!(took > slow, "{took:?}");
        assert_eq!(
            r.json()["train_pairs"].as_u64().unwrap() + r.json()["val_pairs"].as_u64().unwrap(),
            6
        );
    });
    let t = Instant::now();
    let r = post_json(&a, "/api/review", &serde_json::json!({"site": true}));
    let took = t.elapsed();
    assert_eq!(r.status, 200, "{}", r.error());
    assert!(took > slow, "{took:?}");
    assert_eq!(r.json()["eval"]["pairs"], 6);
    assert!(s.stderr().contains("closed unread"), "{}", s.stderr());
}

/// A client that pipelines requests for an overlay and reads none of the answers: once the
/// socket buffers are full its connection is in a request, not waiting (with `--max-connections 1`
/// a new connection is closed unread), until the answer has made no progress for the body timeout
/// (2 s here); then it is dropped and the next client is served.
#[test]
fn a_client_that_reads_no_answer_is_dropped_at_the_body_timeout() {
    let s = start(&[
        "--max-connections",
        "1",
        "--header-timeout",
        "1",
        "--body-timeout",
        "2",
    ]);
    let a = s.addr.clone();
    let view = "/api/view?image=rocket.jpg";
    let size = get(&a, view).body.len();
    // far beyond what loopback's socket buffers take (a few MiB each way)
    let n = (64 << 20) / size + 1;
    let mut c = TcpStream::connect(&a).unwrap();
    let one = format!("GET {view} HTTP/1.1\r\nHost: {a}\r\n\r\n");
    c.write_all(one.repeat(n).as_bytes()).unwrap();
    let t0 = Instant::now();
    std::thread::sleep(Duration::from_millis(700));
    let mut b = TcpStream::connect(&a).unwrap();
    b.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let _ = b.write_all(format!("GET /api/state HTTP/1.1\r\nHost: {a}\r\n\r\n").as_bytes());
    let mut buf = vec![];
    let _ = b.read_to_end(&mut buf);
    assert!(buf.is_empty(), "{:?}", String::from_utf8_lossy(&buf));
    // then a request is answered again, once the stalled answer has timed out
    let served = loop {
        let mut c2 = TcpStream::connect(&a).unwrap();
        c2.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let _ = c2.write_all(
            format!("GET /api/state HTTP/1.1\r\nHost: {a}\r\nConnection: close\r\n\r\n").as_bytes(),
        );
        let mut buf = vec![];
        let _ = c2.read_to_end(&mut buf);
        if !buf.is_empty() {
            assert_eq!(parse(&buf).status, 200);
            break t0.elapsed();
        }
        assert!(t0.elapsed() < Duration::from_secs(8), "never served again");
        std::thread::sleep(Duration::from_millis(100));
    };
    eprintln!(
        "slow reader: {n} pipelined overlays of {size} bytes unread; another client served again \
         after {} ms",
        ms(served)
    );
    assert!(served > Duration::from_secs(2), "{served:?}");
    // the reader's connection is gone: what was sent drains, then the end
    c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let mut sink = vec![0u8; 1 << 20];
    loop {
        match c.read(&mut sink) {
            Ok(0) | Err(_) => break,
            Ok(_) => {}
        }
    }
    assert!(s.stderr().contains("closed unread"), "{}", s.stderr());
}

/// Every route, the page's and the API's: without the token 401 (a POST at once, before any of
/// its body is read); without --token, a foreign Host 403, and a change from a foreign Origin 403.
#[test]
fn the_token_host_and_origin_checks_hold_on_every_route() {
    const ROUTES: [(&str, &str); 17] = [
        ("GET", "/"),
        ("GET", "/app.js"),
        ("GET", "/style.css"),
        ("GET", "/api/state"),
        ("GET", "/api/images"),
        ("GET", "/api/view?image=grass.png"),
        ("GET", "/api/maps?image=grass.png"),
        ("GET", "/api/range"),
        ("GET", "/api/file?path=grass.png"),
        ("GET", "/api/pairs"),
        ("POST", "/api/pairs"),
        ("POST", "/api/mask?path=grass.png"),
        ("GET", "/api/split"),
        ("POST", "/api/review"),
        ("POST", "/api/adapt"),
        ("GET", "/api/progress"),
        ("GET", "/nowhere"),
    ];
    let token = "abcdefghijklmnop0123";
    let s = start(&["--pairs", "lab/pairs.jsonl", "--token", token]);
    let a = &s.addr;
    for (m, p) in ROUTES {
        let r = request(a, m, p, "", b"");
        assert_eq!(r.status, 401, "{m} {p}");
        assert!(r.error().contains("token"), "{m} {p}");
        let r = request(
            a,
            m,
            p,
            "Authorization: Bearer abcdefghijklmnop0124\r\n",
            b"",
        );
        assert_eq!(r.status, 401, "{m} {p}: wrong token");
        if m == "POST" {
            // a megabyte announced, none sent: refused on its head
            let mut c = TcpStream::connect(a).unwrap();
            c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
            let t = Instant::now();
            c.write_all(
                format!("POST {p} HTTP/1.1\r\nHost: {a}\r\nContent-Length: 1048576\r\n\r\n")
                    .as_bytes(),
            )
            .unwrap();
            let mut buf = vec![];
            let _ = c.read_to_end(&mut buf);
            assert_eq!(parse(&buf).status, 401, "{p}");
            assert!(
                t.elapsed() < Duration::from_secs(1),
                "{p}: {:?}",
                t.elapsed()
            );
        }
    }
    assert_eq!(
        request(
            a,
            "GET",
            "/api/state",
            &format!("Authorization: Bearer {token}\r\n"),
            b""
        )
        .status,
        200
    );
    drop(s);
    let s = start(&["--pairs", "lab/pairs.jsonl"]);
    let a = &s.addr;
    for (m, p) in ROUTES {
        let r = raw(
            a,
            format!("{m} {p} HTTP/1.1\r\nHost: evil.example\r\nConnection: close\r\nContent-Length: 0\r\n\r\n")
                .as_bytes(),
        );
        assert_eq!(r.status, 403, "{m} {p}");
        assert!(r.error().contains("loopback"), "{m} {p}");
        if m == "POST" {
            let r = request(a, m, p, "Origin: http://evil.example\r\n", b"{}");
            assert_eq!(r.status, 403, "{m} {p}");
            assert!(r.error().contains("Origin"), "{m} {p}");
        }
    }
}
