//! The accept loop, in place of `axum::serve`: each connection is hyper's HTTP/1 with a timer
//! (`--header-timeout`: a request head, the first or the next one on a kept-alive connection, must
//! arrive within it), an answer the client stops reading is dropped after `--body-timeout` without
//! progress, the open connections are capped (`--max-connections`), and accept errors (EMFILE,
//! ENFILE, …) back off and recover instead of ending the server.
//!
//! The cap: below it a connection is served. At it, the connection that has waited longest for a
//! request (its head half sent, or kept alive and idle) is closed to make room, so connections
//! that send nothing delay a real client by the time closing one takes, not by the header
//! timeout. A connection in a request (its body being read, its answer computed, or still being
//! sent to a client that reads slowly) is never closed for another; when every one is, the new
//! connection is closed at once without reading it. The log says what was closed or refused, at
//! most once a second. The cap bounds memory too: hyper buffers at most ≈ 400 KiB of a head per
//! connection.
//!
//! hyper runs the header timer only while it reads a request head (`Conn::poll_read_head`, reached
//! only in `Reading::Init`): a POST whose answer waits for the GPU (review, adapt) is past its head
//! and is not cut by it, however long the job takes.

use super::cache::lock;
use axum::Router;
use hyper::body::{Body, Bytes, Frame, Incoming, SizeHint};
use hyper::server::conn::http1;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use std::collections::HashMap;
use std::future::Future;
use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};
use tokio::net::{TcpListener, TcpSocket, TcpStream};
use tokio::sync::Notify;

/// The first and the longest wait after an accept error; the wait doubles in between.
const BACKOFF: (Duration, Duration) = (Duration::from_millis(10), Duration::from_secs(1));
/// How long the accept loop waits for a connection it closed to make room to be gone.
const EVICT_WAIT: Duration = Duration::from_secs(1);

/// What the accept loop enforces.
pub struct Limits {
    pub header_timeout: Duration,
    /// the longest an answer waits for the client to read any of it
    pub send_timeout: Duration,
    pub max_connections: usize,
}

/// Connections the kernel completes and queues before we accept them. std's and mio's 128 is
/// 13 ms of a loopback flood; beyond the queue the kernel drops new SYNs, and every client, the
/// labeller's too, waits a second for its retry. Linux clamps this to `net.core.somaxconn` (4096
/// by default, as Go's listeners take).
const BACKLOG: u32 = 4096;

/// The listening socket (address reuse as tokio's `bind`, a longer backlog).
pub fn bind(addr: SocketAddr) -> io::Result<TcpListener> {
    let s = match addr {
        SocketAddr::V4(_) => TcpSocket::new_v4()?,
        SocketAddr::V6(_) => TcpSocket::new_v6()?,
    };
    s.set_reuseaddr(true)?;
    s.bind(addr)?;
    s.listen(BACKLOG)
}

/// Serves `app` on `listener` until the process ends.
pub async fn run(listener: TcpListener, app: Router, limits: Limits) -> ! {
    let table = Arc::new(Table::new(limits.max_connections));
    let mut http = http1::Builder::new();
    http.timer(TokioTimer::new())
        .header_read_timeout(limits.header_timeout)
        .keep_alive(true);
    let app = TowerToHyperService::new(app);
    let mut log = Log::default();
    let mut tick = tokio::time::interval(Duration::from_secs(1));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut backoff = BACKOFF.0;
    loop {
        // accept is cancel-safe: a tick between two connections loses none
        let accepted = tokio::select! {
            r = listener.accept() => r,
            _ = tick.tick() => {
                log.flush(limits.max_connections);
                continue;
            }
        };
        match accepted {
            Ok((stream, _)) => {
                backoff = BACKOFF.0;
                match table.admit().await {
                    Admit::Open(slot) => {
                        let (h, a) = (http.clone(), app.clone());
                        tokio::spawn(connection(stream, slot, h, a, limits.send_timeout));
                    }
                    Admit::MadeRoom(slot) => {
                        log.made_room += 1;
                        let (h, a) = (http.clone(), app.clone());
                        tokio::spawn(connection(stream, slot, h, a, limits.send_timeout));
                    }
                    Admit::Full => {
                        log.refused += 1;
                        drop(stream);
                    }
                }
            }
            // the peer gave up before we took it: nothing to wait for
            Err(e) if is_connection_error(&e) => {}
            Err(e) => {
                // out of descriptors (ours or the system's): a waiting connection gives one back
                if matches!(
                    e.raw_os_error(),
                    Some(libc_errno::EMFILE | libc_errno::ENFILE)
                ) && table.evict_one()
                {
                    log.freed += 1;
                }
                log.accept_error(&e, backoff);
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(BACKOFF.1);
            }
        }
    }
}

/// The two errno values an accept fails with when descriptors run out (Linux and the BSDs agree).
mod libc_errno {
    pub const ENFILE: i32 = 23;
    pub const EMFILE: i32 = 24;
}

fn is_connection_error(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionRefused
            | io::ErrorKind::ConnectionAborted
            | io::ErrorKind::ConnectionReset
    )
}

/// One connection: served until it ends, or until the accept loop closes it to make room.
async fn connection(
    stream: TcpStream,
    slot: Held,
    http: http1::Builder,
    app: TowerToHyperService<Router>,
    send_timeout: Duration,
) {
    let _ = stream.set_nodelay(true);
    let s = slot.0.clone();
    let service = hyper::service::service_fn(move |req: hyper::Request<Incoming>| {
        // busy from its head until hyper has taken its answer's last bytes
        let busy = Busy::new(&s);
        let answer = hyper::service::Service::call(&app, req);
        async move {
            let r = answer.await?;
            Ok::<_, std::convert::Infallible>(r.map(|inner| Tracked { inner, _busy: busy }))
        }
    });
    let io = Io {
        inner: TokioIo::new(stream),
        slot: slot.0.clone(),
        send_timeout,
        stall: None,
    };
    let conn = http.serve_connection(io, service);
    tokio::select! {
        // an error here is the client's (gone, malformed, too slow): hyper answered what it could
        _ = conn => {}
        _ = slot.0.evict.notified() => {}
    }
}

/// A connection's entry in the table.
struct Slot {
    id: u64,
    /// [`EVICTED`] | the number of requests in progress (0 or 1 on HTTP/1)
    state: AtomicU64,
    /// when it last started waiting for a request (µs since `epoch`, the table's)
    since: AtomicU64,
    epoch: Instant,
    /// the socket refused the answer's bytes last time (the client reads slowly, or not yet):
    /// the answer is still being sent
    stalled: AtomicBool,
    evict: Notify,
}

impl Slot {
    /// Waiting for a request: none in progress, nothing left to send.
    fn waiting(&self) -> bool {
        self.state.load(Ordering::SeqCst) == 0 && !self.stalled.load(Ordering::SeqCst)
    }
}

const EVICTED: u64 = 1 << 63;

struct Table {
    max: usize,
    epoch: Instant,
    open: Mutex<(u64, HashMap<u64, Arc<Slot>>)>,
    /// notified when an entry leaves
    freed: Notify,
}

enum Admit {
    Open(Held),
    MadeRoom(Held),
    Full,
}

/// A place in the table, given back on drop (when the connection's task ends).
struct Held(Arc<Slot>, Arc<Table>);

impl Drop for Held {
    fn drop(&mut self) {
        lock(&self.1.open).1.remove(&self.0.id);
        self.1.freed.notify_one();
    }
}

impl Table {
    fn new(max: usize) -> Table {
        Table {
            max,
            epoch: Instant::now(),
            open: Mutex::new((0, HashMap::new())),
            freed: Notify::new(),
        }
    }

    /// A place for a new connection, if there is room or one can be made.
    async fn admit(self: &Arc<Self>) -> Admit {
        if let Some(h) = self.try_hold() {
            return Admit::Open(h);
        }
        if !self.evict_one() {
            return Admit::Full;
        }
        // the evicted task drops its socket and its place at once; wait for that, so no more than
        // the cap are ever held
        let wait = async {
            loop {
                let freed = self.freed.notified();
                tokio::pin!(freed);
                freed.as_mut().enable();
                if let Some(h) = self.try_hold() {
                    return h;
                }
                freed.await;
            }
        };
        match tokio::time::timeout(EVICT_WAIT, wait).await {
            Ok(h) => Admit::MadeRoom(h),
            Err(_) => Admit::Full,
        }
    }

    fn try_hold(self: &Arc<Self>) -> Option<Held> {
        let mut open = lock(&self.open);
        if open.1.len() >= self.max {
            return None;
        }
        open.0 += 1;
        let slot = Arc::new(Slot {
            id: open.0,
            state: AtomicU64::new(0),
            since: AtomicU64::new(self.epoch.elapsed().as_micros() as u64),
            epoch: self.epoch,
            stalled: AtomicBool::new(false),
            evict: Notify::new(),
        });
        open.1.insert(slot.id, slot.clone());
        Some(Held(slot, self.clone()))
    }

    /// Closes the connection that has waited longest for a request; false if none waits.
    fn evict_one(&self) -> bool {
        let open = lock(&self.open);
        // one that turned busy since the look is left alone: the next in line goes
        loop {
            let oldest = open
                .1
                .values()
                .filter(|s| s.waiting())
                .min_by_key(|s| s.since.load(Ordering::SeqCst));
            let Some(s) = oldest else {
                return false;
            };
            if s.state
                .compare_exchange(0, EVICTED, Ordering::SeqCst, Ordering::SeqCst)
                .is_ok()
            {
                s.evict.notify_one();
                return true;
            }
        }
    }
}

/// A request in progress on a connection (from its head to its answer's end).
struct Busy(Arc<Slot>);

impl Busy {
    fn new(s: &Arc<Slot>) -> Busy {
        s.state.fetch_add(1, Ordering::SeqCst);
        Busy(s.clone())
    }
}

impl Drop for Busy {
    fn drop(&mut self) {
        // waiting again from now (set before the count drops, so an eviction never sees an old time)
        let s = &self.0;
        s.since
            .store(s.epoch.elapsed().as_micros() as u64, Ordering::SeqCst);
        s.state.fetch_sub(1, Ordering::SeqCst);
    }
}

/// An answer's body that keeps its connection busy until hyper has taken its last frame.
struct Tracked {
    inner: axum::body::Body,
    _busy: Busy,
}

impl Body for Tracked {
    type Data = Bytes;
    type Error = axum::Error;
    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, axum::Error>>> {
        Pin::new(&mut self.inner).poll_frame(cx)
    }
    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }
    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

/// The connection's socket as hyper uses it: it notes in the slot whether the last write had to
/// wait for the client to read, and fails a write that has waited `send_timeout` (a client that
/// reads none of its answer, or pipelines requests it never reads the answers of, would otherwise
/// hold its place for ever; one that reads slowly but steadily is not cut).
struct Io {
    inner: TokioIo<TcpStream>,
    slot: Arc<Slot>,
    send_timeout: Duration,
    stall: Option<Pin<Box<tokio::time::Sleep>>>,
}

impl Io {
    fn note<T>(&mut self, cx: &mut Context<'_>, r: Poll<io::Result<T>>) -> Poll<io::Result<T>> {
        if r.is_ready() {
            self.stall = None;
            self.slot.stalled.store(false, Ordering::SeqCst);
            return r;
        }
        self.slot.stalled.store(true, Ordering::SeqCst);
        let t = self.send_timeout;
        let stall = self
            .stall
            .get_or_insert_with(|| Box::pin(tokio::time::sleep(t)));
        if stall.as_mut().poll(cx).is_ready() {
            return Poll::Ready(Err(io::Error::new(
                io::ErrorKind::TimedOut,
                "the client read none of its answer within --body-timeout",
            )));
        }
        Poll::Pending
    }
}

impl hyper::rt::Read for Io {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: hyper::rt::ReadBufCursor<'_>,
    ) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl hyper::rt::Write for Io {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let r = Pin::new(&mut self.inner).poll_write(cx, buf);
        self.note(cx, r)
    }
    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let r = Pin::new(&mut self.inner).poll_write_vectored(cx, bufs);
        self.note(cx, r)
    }
    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        let r = Pin::new(&mut self.inner).poll_flush(cx);
        self.note(cx, r)
    }
    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

/// What happened since the last line of the log (one line a second at most).
#[derive(Default)]
struct Log {
    /// new connections closed unread: every place was in a request
    refused: u64,
    /// waiting connections closed for a new one at the cap
    made_room: u64,
    /// waiting connections closed because accept ran out of descriptors
    freed: u64,
    errors: u64,
    last_error: Option<(String, Duration)>,
}

impl Log {
    fn accept_error(&mut self, e: &io::Error, backoff: Duration) {
        self.errors += 1;
        self.last_error = Some((e.to_string(), backoff));
    }

    fn flush(&mut self, max: usize) {
        let mut parts = vec![];
        if self.made_room > 0 {
            parts.push(format!(
                "{} connection(s) waiting for a request closed to make room for new ones \
                 (--max-connections {max})",
                self.made_room
            ));
        }
        if self.refused > 0 {
            parts.push(format!(
                "{} new connection(s) closed unread (all --max-connections {max} in a request)",
                self.refused
            ));
        }
        if let Some((e, wait)) = &self.last_error {
            let freed = match self.freed {
                0 => String::new(),
                n => format!(", {n} waiting connection(s) closed to give descriptors back"),
            };
            parts.push(format!(
                "{} accept(s) failed (the last: {e}){freed}; accepting again after {} ms",
                self.errors,
                wait.as_millis()
            ));
        }
        if !parts.is_empty() {
            eprintln!("travpro studio: in the last second, {}", parts.join("; "));
        }
        *self = Log::default();
    }
}
