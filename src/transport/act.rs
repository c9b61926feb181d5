//! The one Act path every transport takes: decode the wire request (on the decode pool,
//! timed, a refusal counted), run it on the engine within the call's deadline, record the
//! outcome. The transports differ only in how they parse their request and write their
//! reply.

use std::sync::Arc;
use std::time::{Duration, Instant};

use super::convert::ImageBudget;
use super::openpi::OpenpiRequest;
use super::AppState;
use crate::engine::{ActRequest, ActResponse, EngineError};
use crate::transport::metrics::Transport;

/// Request decoding (JSON, base64, JPEG / PNG, msgpack-numpy) runs on tokio's blocking
/// threads, at most `permits` requests at once: decoding never stalls the async runtime
/// that serves every other client, and the memory decoding takes is bounded by the
/// permits times the per-request budget. A decoded request keeps its images until it is
/// done; what all of them hold together is the engine's to bound
/// (`EngineConfig::max_queued_image_bytes`), since they wait there.
#[derive(Clone)]
pub struct DecodePool {
    permits: Arc<tokio::sync::Semaphore>,
}

impl DecodePool {
    pub fn new(permits: usize) -> DecodePool {
        DecodePool {
            permits: Arc::new(tokio::sync::Semaphore::new(permits.max(1))),
        }
    }

    /// Runs `f` on the pool once a permit is free. The permit goes with the decode, not
    /// with the caller: a client that hangs up mid-decode does not free its slot while
    /// the decode (which cannot be stopped) runs on, so cancelling clients cannot run more
    /// decodes at once than the permits.
    pub async fn run<R: Send + 'static>(
        &self,
        f: impl FnOnce() -> R + Send + 'static,
    ) -> Result<R, EngineError> {
        let permit = self
            .permits
            .clone()
            .acquire_owned()
            .await
            .map_err(|_| EngineError::ShuttingDown)?;
        tokio::task::spawn_blocking(move || {
            let _permit = permit;
            f()
        })
        .await
        .map_err(|e| EngineError::Internal(format!("decoding failed: {e}")))
    }

    /// Decodes running or waiting to run, for tests: permits in use.
    #[cfg(test)]
    pub(crate) fn available(&self) -> usize {
        self.permits.available_permits()
    }
}

/// Where an Act goes and how long it may wait.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Call<'a> {
    /// The session (a new one when None).
    pub session: Option<&'a str>,
    /// The caller's deadline (gRPC's `grpc-timeout`).
    pub deadline: Option<Instant>,
    /// When every admission slot is taken: wait for one until then instead of failing
    /// at once (the openpi websocket, whose control loop would otherwise end).
    pub room_until: Option<Instant>,
}

/// What a parser returns beside the request. The engine's errors name the model's
/// fields; a transport whose clients use other names renames them here.
pub(crate) trait Extra: Send + 'static {
    fn client_error(&self, err: EngineError) -> EngineError {
        err
    }
}

impl Extra for () {}

impl Extra for OpenpiRequest {
    fn client_error(&self, err: EngineError) -> EngineError {
        self.in_client_keys(err)
    }
}

/// A served Act with what a transport needs to write its reply.
pub(crate) struct Served<T> {
    pub response: ActResponse,
    /// The transport's parsing time (a stage of its own in the timings).
    pub decode: Duration,
    /// When the request arrived, for replies that report the whole time in the server.
    pub received: Instant,
    /// What the parser returned beside the request (e.g. openpi's action dimension).
    pub extra: T,
}

/// Runs one Act: `parse` turns the transport's message into a request on the decode
/// pool, given the images' budget (its time is the `decode` stage; an error is counted as
/// a refusal), the engine serves it as `call` says, bounded by the call's deadline, and
/// the metrics record the result.
pub(crate) async fn serve_act<T: Extra>(
    app: &AppState,
    transport: Transport,
    call: Call<'_>,
    parse: impl FnOnce(&ImageBudget<'_>) -> Result<(ActRequest, T), EngineError> + Send + 'static,
) -> Result<Served<T>, EngineError> {
    let received = Instant::now();
    let parsed = decode_on_pool(app, parse).await;
    let (request, extra) = parsed.inspect_err(|e| app.metrics.record_rejected(transport, e))?;
    let decode = received.elapsed();
    let served = serve_decoded(app, transport, call, request, decode).await;
    Ok(Served {
        response: served.map_err(|e| extra.client_error(e))?,
        decode,
        received,
        extra,
    })
}

/// Runs `parse` on the decode pool, given the images' budget.
pub(crate) async fn decode_on_pool<R: Send + 'static>(
    app: &AppState,
    parse: impl FnOnce(&ImageBudget<'_>) -> Result<R, EngineError> + Send + 'static,
) -> Result<R, EngineError> {
    let engine = app.engine.clone();
    let max_decoded_bytes = app.max_decoded_bytes;
    app.decode
        .run(move || {
            let camera_slot = |name: &str| engine.backend().camera_slot(name);
            let cameras = || engine.backend().metadata().cameras;
            parse(&ImageBudget {
                camera_slot: &camera_slot,
                cameras: &cameras,
                max_decoded_bytes,
            })
        })
        .await
        .and_then(|r| r)
}

/// The engine's half of [`serve_act`], for a request decoded beforehand (`decode` is how
/// long that took): LeRobot's observations are read when they arrive and served when the
/// robot asks for actions.
pub(crate) async fn serve_decoded(
    app: &AppState,
    transport: Transport,
    call: Call<'_>,
    request: ActRequest,
    decode: Duration,
) -> Result<ActResponse, EngineError> {
    let engine = &app.engine;
    let act = async {
        match call.room_until {
            None => engine.act(call.session, request, call.deadline).await,
            Some(until) => {
                engine
                    .act_waiting_for_room(call.session, request, call.deadline, until)
                    .await
            }
        }
    };
    let result = match call.deadline {
        // The engine drops a request whose deadline passes in the queue; this bounds the
        // model time too, so the caller hears back by its deadline.
        Some(d) => tokio::time::timeout_at(d.into(), act)
            .await
            .unwrap_or(Err(EngineError::DeadlineExceeded)),
        None => act.await,
    };
    app.metrics.record_act(transport, decode, &result);
    if let Ok(r) = &result {
        // For the status page's session table.
        engine
            .sessions()
            .note_transport(&r.session_id, transport.as_str());
    }
    result
}

impl<T> Served<T> {
    /// Milliseconds since the request arrived (openpi's `infer_ms`).
    pub fn elapsed_ms(&self) -> f64 {
        super::ms(self.received.elapsed())
    }
}

#[cfg(test)]
mod tests {
    use super::DecodePool;
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Arc;
    use std::time::Duration;

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_cancelled_caller_keeps_its_slot_until_the_decode_ends() {
        let pool = DecodePool::new(1);
        let running = Arc::new(AtomicUsize::new(0));
        let (peak, release) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
        let decode =
            |running: Arc<AtomicUsize>, peak: Arc<AtomicUsize>, release: Arc<AtomicUsize>| {
                move || {
                    let now = running.fetch_add(1, Ordering::SeqCst) + 1;
                    peak.fetch_max(now, Ordering::SeqCst);
                    while release.load(Ordering::SeqCst) == 0 {
                        std::thread::sleep(Duration::from_millis(1));
                    }
                    running.fetch_sub(1, Ordering::SeqCst);
                }
            };
        // The first caller gives up while its decode runs.
        let first = pool.run(decode(running.clone(), peak.clone(), release.clone()));
        let _ = tokio::time::timeout(Duration::from_millis(50), first).await;
        assert_eq!(running.load(Ordering::SeqCst), 1, "the decode runs on");
        assert_eq!(pool.available(), 0, "and keeps its slot");
        // A second caller waits for the slot instead of decoding beside it.
        let second = tokio::spawn({
            let (pool, work) = (
                pool.clone(),
                decode(running.clone(), peak.clone(), release.clone()),
            );
            async move { pool.run(work).await }
        });
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert_eq!(running.load(Ordering::SeqCst), 1);
        release.store(1, Ordering::SeqCst);
        second.await.unwrap().unwrap();
        assert_eq!(peak.load(Ordering::SeqCst), 1, "never two decodes at once");
        assert_eq!(pool.available(), 1);
    }
}
