//! A worker's batches: the requests waiting in the queue, gathered up to `max_batch`
//! (holding the batch open up to `batch_wait` for more), run as one backend pass, and each
//! answered as it would be alone. A batch holds at most one request per session: a
//! session's next request waits on its session until the one before is answered, so it
//! cannot reach the queue while that one is in it, and no session can take a batch's
//! every slot.

use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, TryRecvError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::{oneshot, OwnedMutexGuard};

use super::backend::{Backend, BackendItem, SessionState};
use super::error::EngineError;
use super::request::{ActRequest, ActResponse, BatchFacts};
use super::sessions::{Entry, Session, SessionStore};
use crate::model::{InferOptions, InferOutput, Observation};

/// One admitted request, holding its session, on its way to a worker.
pub(super) struct Job {
    pub entry: Arc<Entry>,
    pub guard: OwnedMutexGuard<Session>,
    pub req: ActRequest,
    pub opts: InferOptions,
    pub tx: oneshot::Sender<Result<ActResponse, EngineError>>,
    pub enqueued: Instant,
    pub deadline: Option<Instant>,
}

/// What every worker shares.
pub(super) struct Worker {
    pub backend: Arc<dyn Backend>,
    pub sessions: Arc<SessionStore>,
    pub queued: Arc<AtomicUsize>,
    pub max_batch: usize,
    pub batch_wait: Duration,
}

impl Worker {
    pub(super) fn run(&self, rx: &Mutex<Receiver<Job>>) {
        while let Some((jobs, wait)) = self.gather(rx) {
            self.run_batch(jobs, wait);
        }
    }

    /// The next batch: the first request to arrive, then whatever else is waiting (or
    /// arrives within `batch_wait`) up to `max_batch`. None once the engine is gone.
    /// Returns how long the batch was held open.
    fn gather(&self, rx: &Mutex<Receiver<Job>>) -> Option<(Vec<Job>, Duration)> {
        let rx = rx.lock().unwrap();
        let first = rx.recv().ok()?;
        self.queued.fetch_sub(1, Ordering::SeqCst);
        let taken = Instant::now();
        let until = taken + self.batch_wait;
        let mut jobs = vec![first];
        while jobs.len() < self.max_batch {
            let next = match rx.try_recv() {
                Ok(job) => Some(job),
                Err(TryRecvError::Disconnected) => None,
                Err(TryRecvError::Empty) => match until.checked_duration_since(Instant::now()) {
                    Some(left) if !left.is_zero() => rx.recv_timeout(left).ok(),
                    _ => None,
                },
            };
            let Some(job) = next else { break };
            self.queued.fetch_sub(1, Ordering::SeqCst);
            jobs.push(job);
        }
        Some((jobs, taken.elapsed()))
    }

    fn run_batch(&self, jobs: Vec<Job>, wait: Duration) {
        let started = Instant::now();
        let mut live = Vec::with_capacity(jobs.len());
        for mut job in jobs {
            if job.tx.is_closed() {
                continue; // the client went away while queued
            }
            if job.deadline.is_some_and(|d| started >= d) {
                let _ = job.tx.send(Err(EngineError::DeadlineExceeded));
                continue;
            }
            if let Some(r) = job.opts.rtc.as_mut() {
                // The session's own Acts: what this robot waits for, queue included. The
                // server-wide figure would let other clients' slow requests stretch this
                // robot's delay estimate.
                r.latency = job.guard.latency.estimate();
            }
            let queue = job.enqueued.elapsed();
            live.push((job, queue));
        }
        let mut results: Vec<Option<Result<InferOutput, EngineError>>> =
            live.iter().map(|_| None).collect();
        let mut ready = Vec::with_capacity(live.len());
        for (i, (job, _)) in live.iter_mut().enumerate() {
            let Job {
                req, guard, opts, ..
            } = job;
            match req.observation.view() {
                Ok(obs) => {
                    let state = guard.state.get_or_insert_with(|| self.backend.new_state());
                    ready.push((i, obs, state, &*opts));
                }
                Err(e) => results[i] = Some(Err(e.into())),
            }
        }
        let size = ready.len();
        self.infer(&mut ready, &mut results);
        drop(ready);
        for ((job, queue), result) in live.into_iter().zip(results) {
            let Job {
                entry,
                mut guard,
                tx,
                ..
            } = job;
            let result = result.expect("every request of the batch answered");
            if let Ok(out) = &result {
                entry.count_chunk();
                guard.latency.record(queue + out.timings.total);
            }
            finish(&self.sessions, &entry, &mut guard.state);
            drop(guard);
            let _ = tx.send(result.map(|output| ActResponse {
                session_id: entry.id.clone(),
                output,
                queue,
                batch: BatchFacts { size, wait },
            }));
        }
    }

    /// The batch's Acts in one backend pass. If the pass panics, every state it touched
    /// is dropped and each request runs again alone, so only a request that panics on
    /// its own is answered with the panic.
    fn infer(
        &self,
        ready: &mut [(
            usize,
            Observation<'_>,
            &mut Box<dyn SessionState>,
            &InferOptions,
        )],
        results: &mut [Option<Result<InferOutput, EngineError>>],
    ) {
        let batched = std::panic::catch_unwind(AssertUnwindSafe(|| {
            let mut items: Vec<BackendItem> = ready
                .iter_mut()
                .map(|(_, obs, state, opts)| BackendItem {
                    state: state.as_mut(),
                    obs,
                    opts,
                })
                .collect();
            self.backend.infer_batch(&mut items)
        }));
        let Err(_) = batched.map(|outs| {
            for ((i, ..), out) in ready.iter().zip(outs) {
                results[*i] = Some(out.map_err(EngineError::from).and_then(finite_actions));
            }
        }) else {
            return;
        };
        let retry = ready.len() > 1;
        for (i, obs, state, opts) in ready.iter_mut() {
            state.clear();
            let out = retry
                .then(|| {
                    std::panic::catch_unwind(AssertUnwindSafe(|| {
                        self.backend.infer(state.as_mut(), obs, opts)
                    }))
                    .ok()
                })
                .flatten();
            results[*i] = Some(match out {
                Some(r) => r.map_err(EngineError::from).and_then(finite_actions),
                None => {
                    state.clear();
                    Err(EngineError::Internal(
                        "the model panicked on this request".into(),
                    ))
                }
            });
        }
    }
}

/// A state large enough to overflow the model's arithmetic gives NaN or infinite actions
/// (a JSON reply would write them as null); no robot should be sent those. The state is
/// the one unbounded input, so the error names it.
fn finite_actions(output: InferOutput) -> Result<InferOutput, EngineError> {
    match output.actions.iter().position(|a| !a.is_finite()) {
        None => Ok(output),
        Some(i) => Err(EngineError::InvalidInput {
            field: "state".into(),
            message: format!(
                "the model's actions are not finite (action {i} is {}); the state is \
                 outside the range the model computes in",
                output.actions[i]
            ),
        }),
    }
}

/// After a request: account the session's cache bytes, dropping the cache if it alone
/// exceeds the byte cap.
fn finish(sessions: &SessionStore, entry: &Entry, state: &mut Option<Box<dyn SessionState>>) {
    let bytes = state.as_ref().map_or(0, |s| s.size_bytes());
    if sessions.record(entry, bytes) {
        if let Some(s) = state.as_mut() {
            s.clear();
        }
    }
}

#[cfg(test)]
#[path = "batch_tests.rs"]
mod tests;
