//! The engine: the model on dedicated worker threads behind a bounded queue, sessions
//! served in arrival order, and the bookkeeping transports report (queue depth,
//! in-flight requests, session stats).

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::backend::Backend;
use super::batch::{Job, Worker};
use super::error::EngineError;
use super::sessions::{SessionStore, StoreStats};
use crate::engine::config::EngineConfig;
use crate::engine::request::{ActRequest, ActResponse};
use crate::model::WarmStart;
use crate::model::{InferOptions, ReuseConfig, RtcOptions};

/// The image budget counts in KiB: a semaphore takes at most `u32::MAX` permits at once.
pub(super) const IMAGE_BUDGET_UNIT: usize = 1024;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EngineStats {
    pub queue_depth: usize,
    pub inflight: usize,
    pub store: StoreStats,
}

pub struct Engine {
    backend: Arc<dyn Backend>,
    sessions: Arc<SessionStore>,
    jobs: Mutex<Option<SyncSender<Job>>>,
    queued: Arc<AtomicUsize>,
    inflight: AtomicUsize,
    accepting: AtomicBool,
    /// Flips to true when shutdown starts, so long-lived connections can wind down.
    stopping: tokio::sync::watch::Sender<bool>,
    /// Flips to true when the drain deadline passes: requests still waiting are answered
    /// ShuttingDown at once instead of being cut off with no answer.
    abandoned: tokio::sync::watch::Sender<bool>,
    /// One permit per request admitted (waiting on its session, queued or running):
    /// `queue_depth + workers` in all, so one bound covers every waiting request, however
    /// they are spread over sessions.
    admission: Arc<tokio::sync::Semaphore>,
    /// The decoded image bytes admitted requests hold, in [`IMAGE_BUDGET_UNIT`]s, and
    /// the observations a transport holds for the engine (`images.rs`).
    pub(super) image_budget: Arc<tokio::sync::Semaphore>,
    pub(super) config: EngineConfig,
    workers: Mutex<Vec<std::thread::JoinHandle<()>>>,
}

/// Decrements a counter when dropped, so every exit path of a request counts.
struct Counted<'a>(&'a AtomicUsize);
impl Drop for Counted<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

impl Engine {
    pub fn new(backend: Arc<dyn Backend>, config: EngineConfig) -> Result<Engine, EngineError> {
        if config.queue_depth == 0 || config.workers == 0 {
            return Err(EngineError::Internal(
                "queue_depth and workers must be at least 1".into(),
            ));
        }
        if config.max_batch == 0 {
            return Err(EngineError::Internal("max_batch must be at least 1".into()));
        }
        if config.max_queued_image_bytes == 0 {
            return Err(EngineError::Internal(
                "max_queued_image_bytes must be at least 1".into(),
            ));
        }
        if let Some(r) = &config.defaults.reuse {
            r.validate().map_err(|m| EngineError::InvalidInput {
                field: "reuse".into(),
                message: m,
            })?;
        }
        // Admission bounds the requests; the channel holds every admitted one, so it is
        // never what refuses a request (a worker may not have taken its last job yet when
        // the permit of the request before is released).
        let (tx, rx) = sync_channel::<Job>(config.queue_depth + config.workers);
        let rx = Arc::new(Mutex::new(rx));
        let queued = Arc::new(AtomicUsize::new(0));
        let sessions = Arc::new(SessionStore::new(config.limits));
        let worker = Arc::new(Worker {
            backend: backend.clone(),
            sessions: sessions.clone(),
            queued: queued.clone(),
            max_batch: config.max_batch,
            batch_wait: config.batch_wait,
        });
        let workers = (0..config.workers)
            .map(|i| {
                let (rx, worker) = (rx.clone(), worker.clone());
                std::thread::Builder::new()
                    .name(format!("vla-model-{i}"))
                    .spawn(move || worker.run(&rx))
                    .map_err(|e| EngineError::Internal(format!("spawning a model worker: {e}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Engine {
            backend,
            sessions,
            jobs: Mutex::new(Some(tx)),
            queued,
            inflight: AtomicUsize::new(0),
            accepting: AtomicBool::new(true),
            stopping: tokio::sync::watch::Sender::new(false),
            abandoned: tokio::sync::watch::Sender::new(false),
            admission: Arc::new(tokio::sync::Semaphore::new(
                config.queue_depth + config.workers,
            )),
            image_budget: Arc::new(tokio::sync::Semaphore::new(
                image_units(config.max_queued_image_bytes)
                    .min(tokio::sync::Semaphore::MAX_PERMITS as u64) as usize,
            )),
            config,
            workers: Mutex::new(workers),
        })
    }

    pub fn backend(&self) -> &dyn Backend {
        self.backend.as_ref()
    }
    pub fn sessions(&self) -> &SessionStore {
        &self.sessions
    }
    pub fn config(&self) -> &EngineConfig {
        &self.config
    }
    pub fn is_accepting(&self) -> bool {
        self.accepting.load(Ordering::SeqCst)
    }

    /// Resolves once shutdown has begun (at once if it already has). Streams and
    /// websockets select on it to close after their current request.
    pub fn stopping(&self) -> impl std::future::Future<Output = ()> + Send + 'static {
        let mut rx = self.stopping.subscribe();
        async move {
            let _ = rx.wait_for(|stopping| *stopping).await;
        }
    }

    pub fn stats(&self) -> EngineStats {
        EngineStats {
            queue_depth: self.queued.load(Ordering::SeqCst),
            inflight: self.inflight.load(Ordering::SeqCst),
            store: self.sessions.stats(),
        }
    }

    /// One Act on session `session_id` (opened cold if unknown; a new id when None).
    /// Waits for the session's earlier requests, then for a worker. When
    /// `queue_depth + workers` requests are already admitted (waiting on a session,
    /// queued or running) it fails at once; a request whose caller went away or whose
    /// deadline passed is dropped before it reaches the model.
    pub async fn act(
        &self,
        session_id: Option<&str>,
        req: ActRequest,
        deadline: Option<Instant>,
    ) -> Result<ActResponse, EngineError> {
        self.act_admitted(session_id, req, deadline, None).await
    }

    /// As [`Engine::act`], but when every admission slot is taken the request waits for
    /// one until `room_until` (for a control loop that would rather wait its turn than
    /// lose its connection), then fails as overloaded.
    pub async fn act_waiting_for_room(
        &self,
        session_id: Option<&str>,
        req: ActRequest,
        deadline: Option<Instant>,
        room_until: Instant,
    ) -> Result<ActResponse, EngineError> {
        self.act_admitted(session_id, req, deadline, Some(room_until))
            .await
    }

    async fn act_admitted(
        &self,
        session_id: Option<&str>,
        mut req: ActRequest,
        deadline: Option<Instant>,
        room_until: Option<Instant>,
    ) -> Result<ActResponse, EngineError> {
        if !self.is_accepting() {
            return Err(EngineError::ShuttingDown);
        }
        // Checked before admission, so a bad noise takes no place in the queue.
        let noise = match req.noise.take() {
            Some(n) => Some(n.check(self.backend.noise_shape())?),
            None => None,
        };
        let mut reuse = req.reuse.apply(self.config.defaults.reuse)?;
        if let (Some(r), Some(llm)) = (reuse.as_mut(), req.llm_reuse) {
            r.llm = llm;
        }
        let full = || {
            EngineError::Overloaded(format!(
                "the request queue is full: {} requests are already waiting or running",
                self.config.queue_depth + self.config.workers
            ))
        };
        let _admitted = match room_until {
            None => self
                .admission
                .clone()
                .try_acquire_owned()
                .map_err(|_| full())?,
            Some(until) => {
                tokio::time::timeout_at(until.into(), self.admission.clone().acquire_owned())
                    .await
                    .map_err(|_| full())?
                    .map_err(|_| EngineError::ShuttingDown)?
            }
        };
        let _images = self.hold_images(&req, room_until).await?;
        self.inflight.fetch_add(1, Ordering::SeqCst);
        let _inflight = Counted(&self.inflight);
        let mut abandoned = self.abandoned.subscribe();
        let answer = async {
            let _ = abandoned.wait_for(|a| *a).await;
            Err(EngineError::ShuttingDown)
        };
        tokio::select! {
            r = self.run_admitted(session_id, req, deadline, reuse, noise) => r,
            r = answer => r,
        }
    }

    async fn run_admitted(
        &self,
        session_id: Option<&str>,
        req: ActRequest,
        deadline: Option<Instant>,
        reuse: Option<ReuseConfig>,
        noise: Option<Arc<[f32]>>,
    ) -> Result<ActResponse, EngineError> {
        let entry = match session_id {
            Some(id) => self.sessions.get_or_open(id)?,
            None => self.sessions.open()?,
        };
        let guard = entry.session.clone().lock_owned().await;
        let (max_guidance, mode) = (self.config.rtc_max_guidance, self.config.rtc_guidance);
        let opts = InferOptions {
            sampler: req.sampler.unwrap_or(self.config.defaults.sampler),
            seed: req.seed,
            noise,
            reuse,
            rtc: req.rtc.map(|r| RtcOptions {
                max_guidance,
                mode,
                ..r
            }),
            warm: WarmStart {
                executed: req.executed.or(self.config.defaults.warm.executed),
                ..self.config.defaults.warm
            },
        };
        let (tx, rx) = tokio::sync::oneshot::channel();
        let job = Job {
            entry,
            guard,
            req,
            opts,
            tx,
            enqueued: Instant::now(),
            deadline,
        };
        self.submit(job)?;
        rx.await
            .map_err(|_| EngineError::Internal("the request was dropped by the worker".into()))?
    }

    fn submit(&self, job: Job) -> Result<(), EngineError> {
        let jobs = self.jobs.lock().unwrap();
        let Some(tx) = jobs.as_ref() else {
            return Err(EngineError::ShuttingDown);
        };
        self.queued.fetch_add(1, Ordering::SeqCst);
        match tx.try_send(job) {
            Ok(()) => Ok(()),
            Err(e) => {
                self.queued.fetch_sub(1, Ordering::SeqCst);
                Err(match e {
                    TrySendError::Full(_) => EngineError::Overloaded(format!(
                        "the request queue is full ({} waiting)",
                        self.config.queue_depth
                    )),
                    TrySendError::Disconnected(_) => EngineError::ShuttingDown,
                })
            }
        }
    }

    pub fn close_session(&self, id: &str) -> Result<(), EngineError> {
        if self.sessions.close(id) {
            Ok(())
        } else {
            Err(EngineError::SessionNotFound(id.to_string()))
        }
    }

    /// Stops taking requests, waits up to `drain` for those in flight, then stops the
    /// workers. Requests still unfinished at the deadline are answered ShuttingDown (a
    /// model run already under way finishes on its worker, unheard). Returns whether
    /// everything finished in time.
    pub async fn shutdown(&self, drain: Duration) -> bool {
        self.accepting.store(false, Ordering::SeqCst);
        self.stopping.send_replace(true);
        let until = Instant::now() + drain;
        while self.inflight.load(Ordering::SeqCst) > 0 && Instant::now() < until {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        let drained = self.inflight.load(Ordering::SeqCst) == 0;
        if !drained {
            self.abandoned.send_replace(true);
        }
        // No request waits for a slot any more.
        self.admission.close();
        self.jobs.lock().unwrap().take();
        if drained {
            for w in self.workers.lock().unwrap().drain(..) {
                let _ = w.join();
            }
        }
        drained
    }
}

/// `bytes` in whole budget units, rounded up.
pub(super) fn image_units(bytes: usize) -> u64 {
    (bytes as u64).div_ceil(IMAGE_BUDGET_UNIT as u64)
}

#[cfg(test)]
#[path = "runner_tests.rs"]
pub(super) mod tests;
