//! The HTTP side: axum routes over the shared state. Every request first passes the guard
//! (token, Host, Origin); bodies are bounded ([`JSON_BODY`], [`MASK_BODY`]: 413 beyond) and
//! timed (`--body-timeout`: 408 beyond, see [`Body`]); every error is a 4xx/5xx with a JSON
//! `{"error": message}`; CPU work (decoding, rendering, file writes) runs on blocking threads,
//! GPU work in the worker's bounded queue. The connections themselves are `conns`'s.

use super::cache::{lock, Cache, ViewKey};
use super::error::{json_response, HttpError};
use super::guard::{Guard, Pass, COOKIE};
use super::jobs::{self, AdaptParams};
use super::labels::{Labels, Op};
use super::roots::{self, Root, Roots};
use super::worker::{Frame, Gpu, Job};
use anyhow::Context;
use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, FromRequest, Query, Request, State as AxState};
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use serde::Deserialize;
use serde_json::{json, Value};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::oneshot;
use travpro::pipeline::output::{self, OverlayOptions, Scale, View};

/// The largest JSON request body.
pub const JSON_BODY: usize = 1 << 20;
/// The largest mask upload (a PNG of the image's size).
pub const MASK_BODY: usize = 32 << 20;

const INDEX: &str = include_str!("web/index.html");
const APP_JS: &str = include_str!("web/app.js");
const STYLE: &str = include_str!("web/style.css");

type Answer = Result<Response, HttpError>;

fn ok_json(v: Value) -> Answer {
    Ok(json_response(StatusCode::OK, &v))
}

fn bytes_response(kind: &'static str, body: Vec<u8>) -> Response {
    let mut r = body.into_response();
    r.headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(kind));
    r.headers_mut()
        .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    r
}

pub struct Inner {
    roots: Roots,
    labels: Option<Mutex<Labels>>,
    gpu: Gpu,
    cache: Cache,
    guard: Guard,
    images: Mutex<Option<Value>>,
    body_timeout: Duration,
}

#[derive(Clone)]
pub struct State(Arc<Inner>);

impl State {
    pub fn new(
        roots: Roots,
        labels: Option<Labels>,
        gpu: Gpu,
        token: Option<String>,
        body_timeout: Duration,
    ) -> State {
        State(Arc::new(Inner {
            roots,
            labels: labels.map(Mutex::new),
            gpu,
            cache: Cache::new(),
            guard: Guard { token },
            images: Mutex::new(None),
            body_timeout,
        }))
    }
}

/// Binds, prints the URL, serves until the process ends.
pub async fn serve(
    listen: SocketAddr,
    state: State,
    limits: super::conns::Limits,
) -> anyhow::Result<()> {
    let listener =
        super::conns::bind(listen).with_context(|| format!("--listen {listen}: cannot bind"))?;
    let at = listener.local_addr()?;
    let query = match &state.0.guard.token {
        Some(t) => format!("?token={t}"),
        None => String::new(),
    };
    println!(
        "travpro studio: {} on http://{at}/{query} (GPU queue bound {}; Ctrl-C stops)",
        state.0.roots.images_arg.display(),
        state.0.gpu.bound
    );
    use std::io::Write;
    std::io::stdout().flush().ok();
    super::conns::run(listener, router(state), limits).await
}

fn router(state: State) -> Router {
    Router::new()
        .route(
            "/",
            get(|| async { page("text/html; charset=utf-8", INDEX) }),
        )
        .route("/app.js", get(|| async { page("text/javascript", APP_JS) }))
        .route("/style.css", get(|| async { page("text/css", STYLE) }))
        .route("/api/state", get(state_info))
        .route("/api/images", get(images))
        .route("/api/view", get(view))
        .route("/api/maps", get(maps))
        .route("/api/range", get(range))
        .route("/api/file", get(file))
        .route("/api/pairs", get(pairs_get).post(pairs_post))
        .route(
            "/api/mask",
            post(mask).layer(DefaultBodyLimit::max(MASK_BODY)),
        )
        .route("/api/split", get(split))
        .route("/api/review", post(review))
        .route("/api/adapt", post(adapt))
        .route("/api/progress", get(progress))
        .fallback(|| async { HttpError::not_found("no such page or API route") })
        .layer(DefaultBodyLimit::max(JSON_BODY))
        .layer(middleware::from_fn_with_state(state.clone(), guard))
        .with_state(state)
}

fn page(kind: &'static str, text: &'static str) -> Response {
    let mut r = text.into_response();
    r.headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(kind));
    r
}

/// The guard before every route; after it, an error answer without a body gets a message.
async fn guard(AxState(s): AxState<State>, req: Request, next: Next) -> Response {
    let u = req.uri();
    match s
        .0
        .guard
        .check(req.method(), u.path(), u.query(), req.headers())
    {
        Err(e) => e.into_response(),
        Ok(Pass::SetCookie) => {
            let token = s.0.guard.token.as_deref().unwrap_or_default();
            let cookie = format!("{COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/");
            let mut r = StatusCode::SEE_OTHER.into_response();
            let h = r.headers_mut();
            h.insert(header::LOCATION, HeaderValue::from_static("/"));
            if let Ok(v) = HeaderValue::from_str(&cookie) {
                h.insert(header::SET_COOKIE, v);
            }
            r
        }
        Ok(Pass::Route) => as_json_error(next.run(req).await).await,
    }
}

/// An error answer axum made itself (a rejected query or body, 405) as `{"error": …}`: its text,
/// or the status's reason where it has none.
async fn as_json_error(r: Response) -> Response {
    let st = r.status();
    let json = r.headers().get(header::CONTENT_TYPE)
        == Some(&HeaderValue::from_static("application/json"));
    if !(st.is_client_error() || st.is_server_error()) || json {
        return r;
    }
    let retry = r.headers().get(header::RETRY_AFTER).cloned();
    let text = match axum::body::to_bytes(r.into_body(), 64 << 10).await {
        Ok(b) if !b.is_empty() => String::from_utf8_lossy(&b).into_owned(),
        _ => st.canonical_reason().unwrap_or("error").to_lowercase(),
    };
    let mut r = HttpError::new(st, text).into_response();
    if let Some(v) = retry {
        r.headers_mut().insert(header::RETRY_AFTER, v);
    }
    r
}

/// A request's whole body, read within `--body-timeout` of the extractor's start (right after the
/// guard passed the head) and bounded as axum's `Bytes` is (the route's `DefaultBodyLimit`: 413).
/// hyper's timer covers only the head, and a client that sends the body a byte at a time would
/// hold its connection and its buffer as long as it likes: past the deadline the answer is 408
/// with `Connection: close` (hyper drops the rest unread), and the handler, which runs only on a
/// whole body, writes nothing.
struct Body(Bytes);

impl FromRequest<State> for Body {
    type Rejection = Response;

    async fn from_request(req: Request, s: &State) -> Result<Body, Response> {
        let t = s.0.body_timeout;
        match tokio::time::timeout(t, Bytes::from_request(req, s)).await {
            Ok(Ok(b)) => Ok(Body(b)),
            Ok(Err(rejection)) => Err(rejection.into_response()),
            Err(_) => {
                let mut r = HttpError::new(
                    StatusCode::REQUEST_TIMEOUT,
                    format!(
                        "the request body did not arrive within {} s (--body-timeout)",
                        t.as_secs_f64()
                    ),
                )
                .into_response();
                r.headers_mut()
                    .insert(header::CONNECTION, HeaderValue::from_static("close"));
                Err(r)
            }
        }
    }
}

/// A blocking closure on the blocking pool; a panic there is a 500.
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, HttpError> + Send + 'static,
) -> Result<T, HttpError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| HttpError::internal(format!("a worker thread failed: {e}")))?
}

/// Sends `job` (built around its reply channel) to the GPU queue and waits for the answer.
async fn gpu<T>(
    s: &State,
    job: impl FnOnce(oneshot::Sender<Result<T, HttpError>>) -> Job,
) -> Result<T, HttpError> {
    let (tx, rx) = oneshot::channel();
    s.0.gpu.submit(job(tx))?;
    rx.await
        .map_err(|_| HttpError::internal("the GPU job failed (see the studio's log)"))?
}

fn labels(s: &State) -> Result<&Mutex<Labels>, HttpError> {
    s.0.labels
        .as_ref()
        .ok_or_else(|| HttpError::conflict("no --pairs file was given: the studio only browses"))
}

fn json_body<T: serde::de::DeserializeOwned>(body: &Bytes) -> Result<T, HttpError> {
    serde_json::from_slice(body).map_err(|e| HttpError::bad(format!("bad JSON body: {e}")))
}

async fn state_info(AxState(s): AxState<State>) -> Answer {
    let st = &s.0.gpu.status;
    let pairs = match &s.0.labels {
        Some(l) => {
            let l = lock(l);
            l.file()
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
        }
        None => None,
    };
    ok_json(json!({
        "images_dir": s.0.roots.images_arg.display().to_string(),
        "pairs": pairs,
        "queue": s.0.gpu.bound,
        "batch": s.0.gpu.batch,
        "model": st.model,
        "site": site_info(&s),
        "token": s.0.guard.token.is_some(),
        "version": env!("CARGO_PKG_VERSION"),
    }))
}

fn site_info(s: &State) -> Value {
    let st = &s.0.gpu.status;
    match st.site.load(Ordering::SeqCst) {
        0 => Value::Null,
        v => json!({"version": v, "name": *lock(&st.site_name)}),
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ListQuery {
    #[serde(default)]
    rescan: bool,
}

/// IMAGES_DIR walked as `score` walks it; files that resolve outside it are counted, not listed.
async fn images(AxState(s): AxState<State>, Query(q): Query<ListQuery>) -> Answer {
    if !q.rescan {
        if let Some(v) = lock(&s.0.images).clone() {
            return ok_json(v);
        }
    }
    let s2 = s.clone();
    let v = blocking(move || {
        let r = &s2.0.roots;
        let (jobs, problems) = travpro::pipeline::inputs::collect(
            std::slice::from_ref(&r.images_arg),
            std::path::Path::new(""),
        )
        .map_err(|e| HttpError::internal(format!("{e:#}")))?;
        let (mut list, mut outside) = (vec![], vec![]);
        for j in jobs {
            // listed as walked (a link keeps its own name), served only if it resolves inside
            let inside = j.input.canonicalize().ok().and_then(|c| r.locate(&c));
            let walked = j
                .input
                .strip_prefix(&r.images_arg)
                .ok()
                .and_then(roots::slash_path);
            match (inside, walked) {
                (Some((Root::Images, _)), Some(rel)) => list.push(rel),
                _ => outside.push(j.input.display().to_string()),
            }
        }
        Ok(json!({"images": list, "outside": outside, "problems": problems}))
    })
    .await?;
    *lock(&s.0.images) = Some(v.clone());
    ok_json(v)
}

fn default_root() -> Root {
    Root::Images
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ImageQuery {
    image: String,
    #[serde(default = "default_root")]
    root: Root,
    /// the current site's d′ instead of the model's d
    #[serde(default)]
    site: bool,
    /// overlay (default), d or pi
    #[serde(default)]
    view: Option<String>,
    /// per-image (default) or fixed:LO,HI
    #[serde(default)]
    scale: Option<String>,
    #[serde(default = "yes")]
    legend: bool,
}

fn yes() -> bool {
    true
}

/// The maps of an image at the current site (`site`) or none: from the cache, or computed.
async fn frame(s: &State, q: &ImageQuery) -> Result<(PathBuf, Frame), HttpError> {
    let path = s.0.roots.file(q.root, &q.image)?;
    let version = match (q.site, s.0.gpu.status.site.load(Ordering::SeqCst)) {
        (false, _) => 0,
        (true, 0) => {
            return Err(HttpError::conflict(
                "no site yet: adapt first, or start with --adapter",
            ))
        }
        (true, v) => v,
    };
    if let Some(m) = s.0.cache.maps(&(path.clone(), version)) {
        return Ok((
            path,
            Frame {
                maps: m,
                image: None,
                site: version,
            },
        ));
    }
    let (p, site) = (path.clone(), q.site);
    let f = gpu(s, move |reply| Job::Maps {
        path: p,
        site,
        reply,
    })
    .await?;
    s.0.cache.put_maps((path.clone(), f.site), f.maps.clone());
    Ok((path, f))
}

fn view_options(q: &ImageQuery) -> Result<(View, OverlayOptions), HttpError> {
    let view = match q.view.as_deref().unwrap_or("overlay") {
        "overlay" => View::Overlay,
        "d" => View::Preference,
        "pi" => View::NonGround,
        v => return Err(HttpError::bad(format!("view {v:?}: overlay, d or pi"))),
    };
    let scale: Scale = match &q.scale {
        Some(t) => t.parse().map_err(|e| HttpError::bad(format!("{e:#}")))?,
        None => Scale::PerImage,
    };
    Ok((
        view,
        OverlayOptions {
            scale,
            legend: q.legend,
        },
    ))
}

/// One view of an image as PNG: `score --save png`'s file for the overlay at the same options.
async fn view(AxState(s): AxState<State>, Query(q): Query<ImageQuery>) -> Answer {
    let (v, opts) = view_options(&q)?;
    let (path, f) = frame(&s, &q).await?;
    let key = ViewKey {
        maps: (path.clone(), f.site),
        options: format!("{v:?}|{:?}|{}", opts.scale, opts.legend),
    };
    if let Some(png) = s.0.cache.view(&key) {
        return Ok(bytes_response("image/png", png.to_vec()));
    }
    let png = blocking(move || {
        let img = match f.image {
            Some(i) => i,
            None => travpro::pipeline::preprocess::decode_rgb(&path)
                .map_err(|e| HttpError::unprocessable(format!("{e:#}")))?,
        };
        output::png_bytes(&output::render(&img, &f.maps, v, &opts))
            .map_err(|e| HttpError::internal(format!("{e:#}")))
    })
    .await?;
    let png = Arc::new(png);
    s.0.cache.put_view(key, png.clone());
    Ok(bytes_response("image/png", png.to_vec()))
}

/// The maps themselves (the page reads d and π under the cursor from them).
async fn maps(AxState(s): AxState<State>, Query(q): Query<ImageQuery>) -> Answer {
    let (path, f) = frame(&s, &q).await?;
    let (w, h) = match &f.image {
        Some(i) => (i.width(), i.height()),
        None => {
            image::image_dimensions(&path).map_err(|e| HttpError::unprocessable(format!("{e}")))?
        }
    };
    let m = &f.maps;
    ok_json(json!({
        "width": w, "height": h, "grid_h": m.grid_h, "grid_w": m.grid_w,
        "preference": m.preference, "nonground": m.nonground, "site": f.site,
        "legend_height": output::legend_height(w),
    }))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SiteQuery {
    #[serde(default)]
    site: bool,
}

/// LO, HI of d over every map computed so far (at the current site, or without one).
async fn range(AxState(s): AxState<State>, Query(q): Query<SiteQuery>) -> Answer {
    let v = if q.site {
        s.0.gpu.status.site.load(Ordering::SeqCst)
    } else {
        0
    };
    ok_json(match s.0.cache.range(v) {
        Some((lo, hi, n)) => json!({"lo": lo, "hi": hi, "maps": n}),
        None => json!({"lo": null, "hi": null, "maps": 0}),
    })
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FileQuery {
    path: String,
    #[serde(default = "default_root")]
    root: Root,
}

/// An image or mask file as it is on disk (PNG and JPEG only).
async fn file(AxState(s): AxState<State>, Query(q): Query<FileQuery>) -> Answer {
    let path = s.0.roots.file(q.root, &q.path)?;
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let kind = match ext.as_deref() {
        Some("png") => "image/png",
        Some("jpg" | "jpeg") => "image/jpeg",
        _ => {
            return Err(HttpError::forbidden(
                "only .png, .jpg and .jpeg files are served",
            ))
        }
    };
    let bytes = blocking(move || {
        std::fs::read(&path).map_err(|e| HttpError::not_found(format!("{}: {e}", q.path)))
    })
    .await?;
    Ok(bytes_response(kind, bytes))
}

async fn pairs_get(AxState(s): AxState<State>) -> Answer {
    let v = lock(labels(&s)?).view(&s.0.roots);
    ok_json(v)
}

/// A change to the pair file (add, delete, swap, relation, undo, reload, save_as), saved at
/// once; the answer is the file's new view (with 409, the unsaved one).
async fn pairs_post(AxState(s): AxState<State>, Body(body): Body) -> Answer {
    let op: Op = json_body(&body)?;
    labels(&s)?;
    let s2 = s.clone();
    blocking(move || {
        let l = labels(&s2)?;
        let mut l = lock(l);
        let r = l.apply(op, &s2.0.roots);
        let view = l.view(&s2.0.roots);
        match r {
            Ok(()) => ok_json(view),
            Err(mut e) => {
                e.extra = Some(json!({"pairs": view}));
                Err(e)
            }
        }
    })
    .await
}

/// A region mask drawn in the page: a PNG of the image's size whose opaque light pixels are the
/// region, written as `masks/<image>-<n>.png` (gray 0/255, travpro's mark) beside the pair file.
async fn mask(AxState(s): AxState<State>, Query(q): Query<FileQuery>, Body(body): Body) -> Answer {
    labels(&s)?;
    let s2 = s.clone();
    let rel =
        blocking(move || super::labels::write_mask(&s2.0.roots, q.root, &q.path, &body)).await?;
    ok_json(json!({"mask": rel}))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SplitQuery {
    #[serde(default)]
    seed: u64,
    #[serde(default)]
    share: Option<f64>,
}

/// The TRAIN/VAL split adapt would use (line numbers of the pair file).
async fn split(AxState(s): AxState<State>, Query(q): Query<SplitQuery>) -> Answer {
    let file = lock(labels(&s)?).file().to_path_buf();
    let share = q.share.unwrap_or(1.0 / 3.0);
    if !(share > 0.0 && share < 1.0) {
        return Err(HttpError::bad("share must lie strictly between 0 and 1"));
    }
    let (list, _) = travpro::pipeline::pairs::read_pairs(&file)
        .map_err(|e| HttpError::unprocessable(format!("{e:#}")))?;
    let (t, v) = jobs::split(list.len(), q.seed, share)?;
    let lines = |idx: &[usize]| idx.iter().map(|&i| list[i].line).collect::<Vec<_>>();
    ok_json(json!({"train": lines(&t), "val": lines(&v)}))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ReviewBody {
    #[serde(default)]
    site: bool,
}

/// `eval --json` on the pair file as saved, and the pairs the model gets wrong.
async fn review(AxState(s): AxState<State>, Body(body): Body) -> Answer {
    let b: ReviewBody = if body.is_empty() {
        ReviewBody { site: false }
    } else {
        json_body(&body)?
    };
    let pairs = lock(labels(&s)?).file().to_path_buf();
    let v = gpu(&s, move |reply| Job::Review {
        pairs,
        site: b.site,
        reply,
    })
    .await?;
    ok_json(v)
}

/// Splits, fits a site on TRAIN (VAL picks the step), writes it and makes it the current site.
async fn adapt(AxState(s): AxState<State>, Body(body): Body) -> Answer {
    let params: AdaptParams = json_body(&body)?;
    params.check()?;
    let pairs = lock(labels(&s)?).file().to_path_buf();
    let v = gpu(&s, move |reply| Job::Adapt {
        pairs,
        params,
        reply,
    })
    .await?;
    ok_json(v)
}

/// What the GPU does now, and how many jobs wait.
async fn progress(AxState(s): AxState<State>) -> Answer {
    let st = &s.0.gpu.status;
    let (maps, views) = s.0.cache.sizes();
    ok_json(json!({
        "queued": st.queued.load(Ordering::SeqCst),
        "bound": s.0.gpu.bound,
        "task": *lock(&st.task),
        "site": site_info(&s),
        "cached": {"maps": maps, "views": views},
    }))
}
