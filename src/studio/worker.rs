//! The GPU worker: one thread owns the [`Engine`] (the model loaded once) and takes jobs from a
//! bounded queue: a request that finds it full gets 503 with Retry-After instead of waiting.
//! Each job answers on its own channel; a client gone meanwhile only drops the answer.

use super::cache::lock;
use super::error::HttpError;
use super::jobs::{self, AdaptParams};
pub use super::status::Status;
use anyhow::{anyhow, Context, Result};
use image::RgbImage;
use serde_json::{json, Value};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use tokio::sync::oneshot;
use travpro::gpu::Gpu as Device;
use travpro::pipeline::command::{load_site, ModelSource};
use travpro::{Engine, EngineExt, Maps, SiteId};

/// A test hook: the worker sleeps this many milliseconds before each job, so a test can fill the
/// queue, or make a review or an adapt run outlast the header timeout, on a fast device.
const DELAY_ENV: &str = "TRAVPRO_TEST_STUDIO_DELAY_MS";

pub struct Setup {
    pub model: ModelSource,
    pub adapter: Option<PathBuf>,
    pub queue: usize,
    pub batch: usize,
}

/// One image's maps and its decoded pixels (a cached map comes without them).
pub struct Frame {
    pub maps: Arc<Maps>,
    pub image: Option<RgbImage>,
    /// the site version the maps were computed with (0: none)
    pub site: u64,
}

type Reply<T> = oneshot::Sender<Result<T, HttpError>>;

pub enum Job {
    Maps {
        path: PathBuf,
        site: bool,
        reply: Reply<Frame>,
    },
    Review {
        pairs: PathBuf,
        site: bool,
        reply: Reply<Value>,
    },
    Adapt {
        pairs: PathBuf,
        params: AdaptParams,
        reply: Reply<Value>,
    },
}

/// The queue's sending side.
pub struct Gpu {
    tx: SyncSender<Job>,
    pub bound: usize,
    pub batch: usize,
    pub status: Arc<Status>,
}

impl Gpu {
    /// Queues `job`; a full queue is 503 with Retry-After.
    pub fn submit(&self, job: Job) -> Result<(), HttpError> {
        self.status.queued.fetch_add(1, Ordering::SeqCst);
        match self.tx.try_send(job) {
            Ok(()) => Ok(()),
            Err(e) => {
                self.status.queued.fetch_sub(1, Ordering::SeqCst);
                Err(match e {
                    TrySendError::Full(_) => HttpError::busy(self.bound),
                    TrySendError::Disconnected(_) => HttpError::internal("the GPU worker stopped"),
                })
            }
        }
    }
}

/// Loads the model on a new thread (its errors come back here) and starts taking jobs.
pub fn start(setup: Setup) -> Result<Gpu> {
    let (tx, rx) = sync_channel(setup.queue);
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let batch = setup.batch;
    let queue = setup.queue;
    std::thread::Builder::new()
        .name("travpro-gpu".into())
        .spawn(move || match Worker::load(&setup) {
            Ok(w) => {
                let status = w.status.clone();
                let _ = ready_tx.send(Ok(status));
                w.run(rx);
            }
            Err(e) => {
                let _ = ready_tx.send(Err(e));
            }
        })
        .context("starting the GPU thread")?;
    let status = ready_rx
        .recv()
        .map_err(|_| anyhow!("the GPU thread stopped while loading the model"))??;
    Ok(Gpu {
        tx,
        bound: queue,
        batch,
        status,
    })
}

struct Worker {
    engine: Engine,
    /// the loaded model's fingerprint (a site's `model` metadata)
    fingerprint: String,
    batch: usize,
    /// the current site: (version, engine id)
    site: Option<(u64, SiteId)>,
    status: Arc<Status>,
    delay: Option<std::time::Duration>,
}

impl Worker {
    fn load(s: &Setup) -> Result<Worker> {
        let weights = s.model.load()?;
        let site = s
            .adapter
            .as_deref()
            .map(|p| load_site(p, &weights))
            .transpose()?;
        let mut engine = s.model.engine(Device::new()?, &weights)?;
        let model = s
            .model
            .model
            .as_ref()
            .map_or("the embedded demo model".into(), |p| {
                p.display().to_string()
            });
        let status = Arc::new(Status {
            queued: AtomicUsize::new(0),
            site: AtomicU64::new(0),
            site_name: Mutex::new(None),
            task: Mutex::new(Value::Null),
            model: format!("{model} on {}", engine.student().gpu().describe()),
        });
        let mut w = Worker {
            fingerprint: weights.fingerprint(),
            site: None,
            batch: s.batch,
            status,
            delay: std::env::var(DELAY_ENV)
                .ok()
                .and_then(|v| v.parse().ok())
                .map(std::time::Duration::from_millis),
            engine: {
                engine.set_site(None)?;
                engine
            },
        };
        if let (Some(site), Some(p)) = (site, &s.adapter) {
            w.add_site(site, p.display().to_string());
        }
        Ok(w)
    }

    fn add_site(&mut self, site: travpro::model::Site, name: String) {
        let id = self.engine.add_site(site);
        let version = self.status.site.load(Ordering::SeqCst) + 1;
        self.site = Some((version, id));
        *lock(&self.status.site_name) = Some(name);
        self.status.site.store(version, Ordering::SeqCst);
    }

    fn run(mut self, rx: Receiver<Job>) {
        for job in rx {
            self.status.queued.fetch_sub(1, Ordering::SeqCst);
            // a panic in one job answers it with 500 (its reply is dropped) and the worker goes on
            let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| self.job(job)));
            if r.is_err() {
                eprintln!("travpro studio: a GPU job panicked; going on");
            }
            self.status.set(Value::Null);
        }
    }

    fn delay(&self) {
        if let Some(d) = self.delay {
            std::thread::sleep(d);
        }
    }

    fn job(&mut self, job: Job) {
        match job {
            Job::Maps { path, site, reply } => {
                if reply.is_closed() {
                    return; // the client left while it waited
                }
                self.delay();
                let name = path.display().to_string();
                self.status.set(json!({"task": "overlay", "image": name}));
                let _ = reply.send(self.maps(path, site));
            }
            Job::Review { pairs, site, reply } => {
                self.delay();
                let r = self
                    .select(site)
                    .and_then(|_| jobs::review(&mut self.engine, &pairs, self.batch, &self.status));
                let _ = reply.send(r);
            }
            Job::Adapt {
                pairs,
                params,
                reply,
            } => {
                self.delay();
                let r = self.adapt(&pairs, &params);
                let _ = reply.send(r);
            }
        }
    }

    /// Activates the current site (`site`) or none; 409 when there is no site.
    fn select(&mut self, site: bool) -> Result<u64, HttpError> {
        let (version, id) = match (site, self.site) {
            (false, _) => (0, None),
            (true, Some((v, id))) => (v, Some(id)),
            (true, None) => return Err(HttpError::conflict("no site yet: adapt first")),
        };
        self.engine
            .set_site(id)
            .map_err(|e| HttpError::internal(format!("{e:#}")))?;
        Ok(version)
    }

    fn maps(&mut self, path: PathBuf, site: bool) -> Result<Frame, HttpError> {
        let version = self.select(site)?;
        let image = travpro::pipeline::preprocess::decode_rgb(&path)
            .map_err(|e| HttpError::unprocessable(format!("{e:#}")))?;
        let mut maps = self
            .engine
            .maps_of(std::slice::from_ref(&image), false)
            .map_err(|e| HttpError::internal(format!("GPU error: {e:#}")))?;
        let maps = maps.pop().ok_or_else(|| HttpError::internal("no maps"))?;
        Ok(Frame {
            maps: Arc::new(maps),
            image: Some(image),
            site: version,
        })
    }

    fn adapt(&mut self, pairs: &std::path::Path, params: &AdaptParams) -> Result<Value, HttpError> {
        self.select(false)?;
        let done = jobs::adapt(
            &mut self.engine,
            pairs,
            params,
            self.batch,
            &self.fingerprint,
            &self.status,
        )?;
        let name = params.output.clone();
        self.add_site(done.site, name);
        let id = self.site.map(|(_, id)| id);
        let after = jobs::before_after(&mut self.engine, &done.sets, id, self.batch, &self.status)?;
        let mut out = done.report;
        out["site_version"] = json!(self.status.site.load(Ordering::SeqCst));
        out["accuracy"] = after;
        Ok(out)
    }
}
