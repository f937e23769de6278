//! `travpro studio`: a local web app over one loaded model. Browse the images of a folder with
//! their overlays, label ordered pairs into an `eval` pair file, review what the model gets
//! wrong, fit a site adapter and look at its maps.
//!
//! The top layer beside the CLI, compiled into the binary only (feature `studio`), so the
//! library, libtravpro.so and the Python wheel never link the HTTP server. Layout:
//! `server` (axum routes, the request checks of `guard`, bounded and timed bodies), `conns` (the
//! accept loop: hyper per connection with the header timer, the connection cap), `worker` (the one
//! thread that owns the [`travpro::Engine`]: every GPU job goes through its bounded queue),
//! `cache` (maps and rendered PNGs, bounded), `labels` (the pair file being edited), `roots`
//! (which files may be read or written), `jobs` (review and adapt: the library functions `eval`
//! and `adapt` call), `web/` (the page: plain HTML, CSS and ES modules, embedded).

mod cache;
mod conns;
mod error;
mod guard;
mod jobs;
mod labels;
mod roots;
mod server;
mod status;
mod worker;

use crate::{BatchArg, ModelArg};
use anyhow::{bail, Context, Result};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;
use travpro::pipeline::command::Outcome;

/// The default bound of the GPU queue (`--queue`).
pub const DEFAULT_QUEUE: usize = 128;
/// The default `--header-timeout`, seconds (also the keep-alive idle timeout).
pub const DEFAULT_HEADER_TIMEOUT: u64 = 10;
/// The default `--body-timeout`, seconds.
pub const DEFAULT_BODY_TIMEOUT: u64 = 30;
/// The default `--max-connections`.
pub const DEFAULT_MAX_CONNECTIONS: usize = 256;

/// `travpro studio`'s flags.
#[derive(clap::Args)]
pub struct StudioArgs {
    #[command(flatten)]
    model: ModelArg,
    /// site adapter to show as "model + site" from the start (the Adapt view fits others)
    #[arg(long)]
    adapter: Option<PathBuf>,
    /// the pair file labelled, reviewed and adapted on (eval's JSONL; created if absent; masks
    /// go to masks/ beside it); without it the studio only browses
    #[arg(long)]
    pairs: Option<PathBuf>,
    /// address to serve on: a loopback address unless --token is given
    #[arg(long, default_value = "127.0.0.1:8787")]
    listen: SocketAddr,
    /// required on every request (cookie set by opening /?token=T, or `Authorization: Bearer
    /// T`); needed to listen on a non-loopback address; 16 to 256 characters of A-Z a-z 0-9 . _ ~ -
    #[arg(long)]
    token: Option<String>,
    /// GPU jobs (overlays, review, adapt) waiting at most: beyond it a request gets 503 with
    /// Retry-After
    #[arg(long, default_value_t = DEFAULT_QUEUE, value_name = "N")]
    queue: usize,
    /// seconds a client has to send a request's headers; also how long a kept-alive connection
    /// may wait idle for its next request (hyper runs one timer for both); then it is closed
    #[arg(
        long,
        default_value_t = DEFAULT_HEADER_TIMEOUT as f64,
        value_name = "SECONDS",
        value_parser = seconds
    )]
    header_timeout: f64,
    /// seconds a client has to send a request's body (a mask, a JSON change) once its headers are
    /// in: beyond it the request gets 408, nothing is written, and the connection is closed; also
    /// how long an answer may wait for a client that reads none of it
    #[arg(
        long,
        default_value_t = DEFAULT_BODY_TIMEOUT as f64,
        value_name = "SECONDS",
        value_parser = seconds
    )]
    body_timeout: f64,
    /// connections open at most; at the cap the one waiting longest for a request is closed to
    /// make room, or, when every one is in a request, the new one is closed unread
    #[arg(long, default_value_t = DEFAULT_MAX_CONNECTIONS, value_name = "N")]
    max_connections: usize,
    #[command(flatten)]
    batch: BatchArg,
    /// folder of images, walked as `score` walks it (.png, .jpg, .jpeg; travpro's own outputs
    /// skipped)
    images: PathBuf,
}

/// Checks the flags, loads the model, serves until killed.
pub fn run(a: StudioArgs) -> Result<Outcome> {
    guard::check_listen(a.listen, a.token.as_deref())?;
    if a.queue == 0 {
        bail!("--queue must be at least 1");
    }
    if a.batch.batch == 0 {
        bail!("--batch must be at least 1");
    }
    if a.max_connections == 0 {
        bail!("--max-connections must be at least 1");
    }
    let roots = roots::Roots::new(&a.images, a.pairs.as_deref())?;
    let labels = match &a.pairs {
        Some(p) => Some(labels::Labels::open(p, &roots)?),
        None => None,
    };
    let gpu = worker::start(worker::Setup {
        model: a.model.source(),
        adapter: a.adapter,
        queue: a.queue,
        batch: a.batch.batch,
    })?;
    let state = server::State::new(
        roots,
        labels,
        gpu,
        a.token,
        Duration::from_secs_f64(a.body_timeout),
    );
    let limits = conns::Limits {
        header_timeout: Duration::from_secs_f64(a.header_timeout),
        send_timeout: Duration::from_secs_f64(a.body_timeout),
        max_connections: a.max_connections,
    };
    // timers for hyper's header timeout, the body timeout and the accept loop's backoff
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .max_blocking_threads(4)
        .enable_io()
        .enable_time()
        .build()
        .context("starting the HTTP runtime")?;
    // the server on a worker thread, not this one: the accept loop's wakeups (a connection it
    // closes to make room, the place that frees) then stay on one thread
    rt.block_on(async { tokio::spawn(server::serve(a.listen, state, limits)).await })
        .context("the HTTP server stopped")??;
    Ok(Outcome::Done)
}

/// A timeout flag: seconds, more than 0 and at most a day.
fn seconds(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v > 0.0 && v <= 86_400.0 => Ok(v),
        _ => Err(format!("{s:?}: seconds, more than 0 and at most 86400")),
    }
}
