//! Engine tests: ordering, queueing, cancellation and eviction with a scripted backend,
//! and sessions on the real `tiny` model.

use super::*;
use crate::engine::{RequestNoise, ReuseOverride, SessionLimits, SessionState};
use crate::model::reuse::ChunkKind;
use crate::model::OwnedObservation;
use crate::model::{
    InferOutput, LoadOptions, ModelMetadata, Observation, Policy, ReuseFacts, StageTimings,
};
use candle_core::{Device, Tensor};
use std::sync::Condvar;

/// Waits for `done`, failing the test if it has not happened within 30 s (a hang here is
/// a bug to report, not a test to wait on forever).
pub(crate) async fn until(done: impl Fn() -> bool, what: &str) {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    while !done() {
        assert!(
            tokio::time::Instant::now() < deadline,
            "timed out waiting for {what}"
        );
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
}

/// A backend that records the prompts it ran and can be held closed.
#[derive(Default)]
pub(crate) struct Scripted {
    ran: Mutex<Vec<String>>,
    /// The RTC latency estimate each request that asked for RTC came with.
    rtc_latency: Mutex<Vec<(String, Option<Duration>)>>,
    /// The initial noise each request came with.
    noises: Mutex<Vec<Option<Vec<f32>>>>,
    open: Mutex<bool>,
    cv: Condvar,
}

impl Scripted {
    pub(crate) fn closed() -> Arc<Self> {
        Arc::new(Scripted::default())
    }
    pub(crate) fn opened() -> Arc<Self> {
        let s = Scripted::closed();
        s.release();
        s
    }
    pub(crate) fn release(&self) {
        *self.open.lock().unwrap() = true;
        self.cv.notify_all();
    }
    pub(crate) fn ran(&self) -> Vec<String> {
        self.ran.lock().unwrap().clone()
    }
    pub(crate) async fn wait_for_runs(&self, n: usize) {
        until(|| self.ran.lock().unwrap().len() >= n, "the backend to run").await;
    }
}

/// The scripted backend's own state per session, opaque to the engine: chunks served.
#[derive(Default)]
struct Served(u64);

impl SessionState for Served {
    fn size_bytes(&self) -> usize {
        0
    }
    fn clear(&mut self) {}
}

impl Backend for Scripted {
    fn new_state(&self) -> Box<dyn SessionState> {
        Box::new(Served::default())
    }
    fn infer(
        &self,
        state: &mut dyn SessionState,
        obs: &Observation,
        opts: &InferOptions,
    ) -> crate::model::Result<InferOutput> {
        let served = (state as &mut dyn std::any::Any)
            .downcast_mut::<Served>()
            .expect("the engine hands a backend the states it made");
        self.ran.lock().unwrap().push(obs.prompt.to_string());
        let noise = opts.noise.as_ref().map(|n| n.to_vec());
        self.noises.lock().unwrap().push(noise);
        if let Some(r) = &opts.rtc {
            let seen = (obs.prompt.to_string(), r.latency);
            self.rtc_latency.lock().unwrap().push(seen);
        }
        if obs.prompt == "slow" {
            std::thread::sleep(Duration::from_millis(300));
        }
        drop(
            self.cv
                .wait_while(self.open.lock().unwrap(), |open| !*open)
                .unwrap(),
        );
        if obs.prompt == "panic" {
            panic!("scripted panic");
        }
        let chunk_index = served.0;
        served.0 += 1;
        Ok(InferOutput {
            actions: vec![chunk_index as f32],
            horizon: 1,
            action_dim: 1,
            timings: StageTimings::default(),
            reuse: ReuseFacts {
                kind: ChunkKind::Full,
                full_reason: None,
                tokens_recomputed: 0,
                tokens_total: 0,
                prefix_tokens_recomputed: 0,
                prefix_tokens_total: 0,
                drift: None,
            },
            chunk_index,
            prompt_tokens: 0,
            prompt_truncated: false,
            image_tokens: Tensor::zeros(1, candle_core::DType::F32, &Device::Cpu).unwrap(),
            rtc: None,
            warm: None,
        })
    }
    fn metadata(&self) -> ModelMetadata {
        unreachable!("not used by these tests")
    }
    fn noise_shape(&self) -> [usize; 2] {
        [1, 1]
    }
}

pub(crate) fn request(prompt: &str) -> ActRequest {
    ActRequest {
        observation: OwnedObservation {
            images: vec![("base_0_rgb".into(), 1, 1, vec![0; 3])],
            state: vec![],
            prompt: prompt.into(),
        },
        sampler: None,
        seed: None,
        noise: None,
        reuse: Default::default(),
        llm_reuse: None,
        rtc: None,
        executed: None,
    }
}

/// One Act on session `id` with prompt `prompt`, running in its own task.
fn spawn_act(
    e: &Arc<Engine>,
    id: &'static str,
    prompt: &'static str,
    deadline: Option<Instant>,
) -> tokio::task::JoinHandle<Result<ActResponse, EngineError>> {
    let e = e.clone();
    tokio::spawn(async move { e.act(Some(id), request(prompt), deadline).await })
}

/// Polls `fut` once from the calling task: it runs as far as it can without waiting, so a
/// request has taken its place in its session's line (the lock is fair, and a waiter's
/// place is fixed at its first poll) or in the queue. The tests order events with this,
/// not with sleeps.
pub(crate) async fn poll_once<F: std::future::Future + Unpin>(
    fut: &mut F,
) -> std::task::Poll<F::Output> {
    std::future::poll_fn(|cx| std::task::Poll::Ready(std::pin::Pin::new(&mut *fut).poll(cx))).await
}

fn engine(backend: Arc<dyn Backend>, queue_depth: usize) -> Arc<Engine> {
    Arc::new(
        Engine::new(
            backend,
            EngineConfig {
                queue_depth,
                ..EngineConfig::default()
            },
        )
        .unwrap(),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn requests_of_one_session_run_in_arrival_order() {
    let backend = Scripted::closed();
    let e = engine(backend.clone(), 8);
    let mut waiting = Vec::new();
    for i in 0..5 {
        let mut act = Box::pin(e.act(Some("s"), request(&i.to_string()), None));
        // The first runs (and blocks in the model); each later one waits on the session.
        assert!(poll_once(&mut act).await.is_pending());
        waiting.push(act);
    }
    assert_eq!(e.stats().inflight, 5);
    backend.release();
    let mut chunks = Vec::new();
    for act in waiting {
        chunks.push(act.await.unwrap().output.chunk_index);
    }
    assert_eq!(chunks, vec![0, 1, 2, 3, 4]);
    assert_eq!(backend.ran(), vec!["0", "1", "2", "3", "4"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_workers_run_two_sessions_at_once_and_one_session_in_order() {
    let backend = Scripted::closed();
    let e = Arc::new(
        Engine::new(
            backend.clone(),
            EngineConfig {
                queue_depth: 8,
                workers: 2,
                ..EngineConfig::default()
            },
        )
        .unwrap(),
    );
    let act = |s: &'static str, p: &'static str| {
        let e = e.clone();
        tokio::spawn(async move { e.act(Some(s), request(p), None).await })
    };
    let a1 = act("a", "a1");
    backend.wait_for_runs(1).await;
    let (a2, b1) = (act("a", "a2"), act("b", "b1"));
    // With the model held closed, the second worker takes `b`; `a2` waits on its session.
    backend.wait_for_runs(2).await;
    until(|| e.stats().inflight == 3, "all three admitted").await;
    assert_eq!(backend.ran(), vec!["a1", "b1"]);
    backend.release();
    for h in [a1, a2, b1] {
        h.await.unwrap().unwrap();
    }
    assert_eq!(backend.ran(), vec!["a1", "b1", "a2"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_queue_is_refused_at_once() {
    let backend = Scripted::closed();
    let e = engine(backend.clone(), 1);
    let running = spawn_act(&e, "a", "a", None);
    backend.wait_for_runs(1).await;
    let mut queued = Box::pin(e.act(Some("b"), request("b"), None));
    assert!(poll_once(&mut queued).await.is_pending());
    assert_eq!(e.stats().queue_depth, 1);
    let refused = e.act(Some("c"), request("c"), None).await;
    assert!(
        matches!(refused, Err(EngineError::Overloaded(_))),
        "{:?}",
        refused.err()
    );
    backend.release();
    assert!(running.await.unwrap().is_ok() && queued.await.is_ok());
    assert_eq!(backend.ran(), vec!["a", "b"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rtc_estimates_a_sessions_delay_from_its_own_acts() {
    let backend = Scripted::opened();
    let e = engine(backend.clone(), 8);
    // Another client's slow Acts...
    for _ in 0..3 {
        e.act(Some("other"), request("slow"), None).await.unwrap();
    }
    // ...do not stretch this robot's estimate, which its own Acts make.
    let rtc = || {
        let mut r = request("robot");
        r.rtc = Some(crate::model::RtcOptions::default());
        r
    };
    for _ in 0..3 {
        e.act(Some("robot"), rtc(), None).await.unwrap();
    }
    let seen = backend.rtc_latency.lock().unwrap().clone();
    assert_eq!(seen.len(), 3);
    assert_eq!(seen[0].1, None, "no Act of its own yet");
    for (_, latency) in &seen[1..] {
        let latency = latency.expect("an estimate from the session's own Acts");
        assert!(latency < Duration::from_millis(300), "{latency:?}");
    }
}

/// A request whose one camera frame is `rows` rows of 1024 pixels: 3 KiB a row.
fn request_of(prompt: &str, rows: usize) -> ActRequest {
    let mut req = request(prompt);
    req.observation.images = vec![("base_0_rgb".into(), rows, 1024, vec![0; rows * 3072])];
    req
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_images_of_waiting_requests_are_bounded_in_bytes() {
    // Room for 64 requests, but only 100 KiB of decoded images among them.
    let backend = Scripted::closed();
    let e = Arc::new(
        Engine::new(
            backend.clone(),
            EngineConfig {
                queue_depth: 64,
                max_queued_image_bytes: 100 << 10,
                ..EngineConfig::default()
            },
        )
        .unwrap(),
    );
    let big = |p: &'static str| {
        let e = e.clone();
        tokio::spawn(async move { e.act(Some(p), request_of(p, 13), None).await })
    };
    let (a, b) = (big("a"), big("b"));
    backend.wait_for_runs(1).await;
    until(|| e.stats().inflight >= 2, "both requests in flight").await;
    // 78 KiB are held: a third 39 KiB request is refused at once, though the queue has
    // room, and says why; a 15 KiB one still fits.
    let refused = e.act(Some("c"), request_of("c", 13), None).await;
    match refused {
        Err(EngineError::Overloaded(m)) => assert!(m.contains("decoded bytes"), "{m}"),
        other => panic!("{:?}", other.map(|r| r.output.chunk_index)),
    }
    let mut small = Box::pin(e.act(Some("d"), request_of("d", 5), None));
    assert!(poll_once(&mut small).await.is_pending());
    // A request larger than the whole budget can never fit.
    let e2 = e.clone();
    let whole = tokio::spawn(async move { e2.act(Some("e"), request_of("e", 34), None).await });
    assert!(matches!(
        whole.await.unwrap(),
        Err(EngineError::Overloaded(_))
    ));
    backend.release();
    assert!(a.await.unwrap().is_ok() && b.await.unwrap().is_ok() && small.await.is_ok());
    // The bytes are given back when the requests are done.
    assert!(e.act(Some("c"), request_of("c", 30), None).await.is_ok());
    assert_eq!(e.stats().inflight, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn abandoned_and_late_requests_never_reach_the_model() {
    let backend = Scripted::closed();
    let e = engine(backend.clone(), 4);
    let running = spawn_act(&e, "a", "a", None);
    backend.wait_for_runs(1).await;
    let mut abandoned = Box::pin(e.act(Some("b"), request("b"), None));
    // Due already: its deadline has passed by the time a worker takes it.
    let mut late = Box::pin(e.act(Some("c"), request("c"), Some(Instant::now())));
    assert!(poll_once(&mut abandoned).await.is_pending());
    assert!(poll_once(&mut late).await.is_pending());
    assert_eq!(e.stats().queue_depth, 2);
    drop(abandoned); // the client goes away while its request is queued
    backend.release();
    assert!(running.await.unwrap().is_ok());
    assert!(matches!(late.await, Err(EngineError::DeadlineExceeded)));
    assert_eq!(
        e.act(Some("d"), request("d"), None)
            .await
            .unwrap()
            .output
            .chunk_index,
        0
    );
    assert_eq!(backend.ran(), vec!["a", "d"]);
    assert_eq!(e.stats().inflight, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panicking_request_is_an_error_and_the_engine_keeps_serving() {
    let e = engine(Scripted::opened(), 4);
    assert!(matches!(
        e.act(Some("a"), request("panic"), None).await,
        Err(EngineError::Internal(_))
    ));
    assert!(e.act(Some("a"), request("fine"), None).await.is_ok());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_noise_of_another_shape_is_refused_before_the_queue() {
    let backend = Scripted::opened();
    let e = engine(backend.clone(), 4);
    let with = |values: Vec<f32>, shape| ActRequest {
        noise: Some(RequestNoise { values, shape }),
        ..request("n")
    };
    for bad in [with(vec![0.1, 0.2], None), with(vec![0.1], Some([1, 2]))] {
        let err = e.act(Some("a"), bad, None).await.err().unwrap();
        assert!(
            matches!(&err, EngineError::InvalidInput { field, .. } if field == "noise"),
            "{err}"
        );
    }
    assert!(backend.ran().is_empty(), "neither reached the model");
    assert_eq!(e.stats().inflight, 0);
    e.act(Some("a"), with(vec![0.25], Some([1, 1])), None)
        .await
        .unwrap();
    e.act(Some("a"), request("none"), None).await.unwrap();
    let noises = backend.noises.lock().unwrap().clone();
    assert_eq!(noises, vec![Some(vec![0.25]), None]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_drains_in_flight_requests_then_refuses() {
    let backend = Scripted::closed();
    let e = engine(backend.clone(), 4);
    let running = spawn_act(&e, "a", "a", None);
    backend.wait_for_runs(1).await;
    let mut drain = Box::pin(e.shutdown(Duration::from_secs(5)));
    // Shutting down stops intake at once, then waits for the running request.
    assert!(poll_once(&mut drain).await.is_pending());
    assert!(!e.is_accepting());
    assert!(matches!(
        e.act(Some("b"), request("b"), None).await,
        Err(EngineError::ShuttingDown)
    ));
    backend.release();
    assert!(running.await.unwrap().is_ok());
    assert!(drain.await);
}

fn tiny_engine(limits: SessionLimits) -> Engine {
    let policy = Policy::load("tiny", &LoadOptions::default(), &Device::Cpu).unwrap();
    Engine::new(
        Arc::new(policy),
        EngineConfig {
            limits,
            ..EngineConfig::default()
        },
    )
    .unwrap()
}

pub(crate) fn frames_request(seed: u8) -> ActRequest {
    let img: Vec<u8> = (0..32 * 32 * 3)
        .map(|i| (i as u8).wrapping_mul(seed))
        .collect();
    ActRequest {
        observation: OwnedObservation {
            images: vec![
                ("base_0_rgb".into(), 32, 32, img.clone()),
                ("left_wrist_0_rgb".into(), 32, 32, img),
            ],
            state: vec![0.1, 0.2],
            prompt: "pick".into(),
        },
        sampler: None,
        seed: Some(1),
        noise: None,
        reuse: Default::default(),
        llm_reuse: None,
        rtc: None,
        executed: None,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_alternate_full_and_reuse_and_never_share_a_cache() {
    let e = tiny_engine(SessionLimits::default());
    let kind = |r: &ActResponse| r.output.reuse.kind;
    let a1 = e.act(Some("a"), frames_request(3), None).await.unwrap();
    let a2 = e.act(Some("a"), frames_request(3), None).await.unwrap();
    let b1 = e.act(Some("b"), frames_request(3), None).await.unwrap();
    assert_eq!(
        (kind(&a1), kind(&a2), kind(&b1)),
        (ChunkKind::Full, ChunkKind::Reuse, ChunkKind::Full)
    );
    assert_eq!(
        a1.output.actions, b1.output.actions,
        "same frames, same seed, both full chunks"
    );
    // The ViT cache, its key and the committed chunk.
    let per_session = 2 * 3 * 2 * 64 * 32 * 4
        + crate::model::test_util::tiny_key_bytes()
        + crate::model::test_util::tiny_committed_bytes();
    assert_eq!(e.stats().store.cache_bytes, 2 * per_session);
    e.close_session("a").unwrap();
    assert!(matches!(
        e.close_session("a"),
        Err(EngineError::SessionNotFound(_))
    ));
    assert_eq!(e.stats().store.cache_bytes, per_session);
    let bad = ActRequest {
        observation: OwnedObservation {
            images: vec![],
            state: vec![],
            prompt: "x".into(),
        },
        sampler: None,
        seed: None,
        noise: None,
        reuse: Default::default(),
        llm_reuse: None,
        rtc: None,
        executed: None,
    };
    assert!(matches!(
        e.act(Some("b"), bad, None).await,
        Err(EngineError::InvalidInput { .. })
    ));
    // The failed request leaves b's cache in place: its next chunk reuses it.
    assert_eq!(
        kind(&e.act(Some("b"), frames_request(3), None).await.unwrap()),
        ChunkKind::Reuse
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_cache_byte_cap_evicts_the_least_recently_used_session() {
    // The ViT cache, its key and the committed chunk.
    let per_session = 2 * 3 * 2 * 64 * 32 * 4
        + crate::model::test_util::tiny_key_bytes()
        + crate::model::test_util::tiny_committed_bytes();
    let e = tiny_engine(SessionLimits {
        max_cache_bytes: per_session + per_session / 2,
        ..SessionLimits::default()
    });
    e.act(Some("a"), frames_request(3), None).await.unwrap();
    e.act(Some("b"), frames_request(5), None).await.unwrap();
    let stats = e.stats().store;
    assert_eq!((stats.sessions, stats.cache_bytes), (1, per_session));
    assert_eq!(stats.evicted[EvictionReasonIndex::CAPACITY], 1);
    // a starts cold again.
    assert_eq!(
        e.act(Some("a"), frames_request(3), None)
            .await
            .unwrap()
            .output
            .reuse
            .kind,
        ChunkKind::Full
    );
}

struct EvictionReasonIndex;
impl EvictionReasonIndex {
    const CAPACITY: usize = crate::engine::EvictionReason::Capacity as usize;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_sessions_expire_and_come_back_cold() {
    let e = tiny_engine(SessionLimits {
        ttl: Duration::ZERO,
        ..SessionLimits::default()
    });
    e.act(Some("a"), frames_request(3), None).await.unwrap();
    assert_eq!(e.sessions().sweep_expired(), 1);
    let stats = e.stats().store;
    assert_eq!((stats.sessions, stats.cache_bytes), (0, 0));
    assert_eq!(
        stats.evicted[crate::engine::EvictionReason::Ttl as usize],
        1
    );
    let again = e.act(Some("a"), frames_request(3), None).await.unwrap();
    assert_eq!(
        (again.output.reuse.kind, again.output.chunk_index),
        (ChunkKind::Full, 0)
    );
}

#[test]
fn a_reuse_override_reads_the_same_from_every_transport() {
    assert_eq!(
        ReuseOverride::parse(true, None).unwrap(),
        ReuseOverride::Default
    );
    assert_eq!(
        ReuseOverride::parse(false, None).unwrap(),
        ReuseOverride::Off
    );
    assert_eq!(
        ReuseOverride::parse(false, Some(0.3)).unwrap(),
        ReuseOverride::Off
    );
    assert_eq!(
        ReuseOverride::parse(true, Some(1.0)).unwrap(),
        ReuseOverride::Rho(1.0)
    );
    for bad in [0.0, -0.1, 1.5, f32::NAN, f32::INFINITY] {
        match ReuseOverride::parse(true, Some(bad)) {
            Err(EngineError::InvalidInput { field, .. }) => assert_eq!(field, "reuse.rho"),
            other => panic!("rho {bad}: {other:?}"),
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn requests_waiting_on_one_session_count_against_the_queue() {
    let backend = Scripted::closed();
    let e = engine(backend.clone(), 2);
    // One worker and a queue of 2: three requests admitted, all on one session (one
    // running, two waiting on its lock, none in the queue proper).
    let mut admitted = Vec::new();
    for i in 0..3 {
        let mut act = Box::pin(e.act(Some("s"), request(&i.to_string()), None));
        assert!(poll_once(&mut act).await.is_pending());
        admitted.push(act);
    }
    backend.wait_for_runs(1).await;
    assert_eq!(
        e.stats().queue_depth,
        0,
        "the others wait on the session, not the queue"
    );
    let refused = e.act(Some("s"), request("3"), None).await;
    assert!(
        matches!(refused, Err(EngineError::Overloaded(_))),
        "{:?}",
        refused.err()
    );
    let other = e.act(Some("t"), request("t"), None).await;
    assert!(
        matches!(other, Err(EngineError::Overloaded(_))),
        "{:?}",
        other.err()
    );
    backend.release();
    for act in admitted {
        assert!(act.await.is_ok());
    }
    assert!(e.act(Some("s"), request("4"), None).await.is_ok());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_may_wait_for_room_up_to_its_limit() {
    let backend = Scripted::closed();
    let e = engine(backend.clone(), 1);
    let running = spawn_act(&e, "a", "a", None);
    backend.wait_for_runs(1).await;
    let mut queued = Box::pin(e.act(Some("b"), request("b"), None));
    assert!(poll_once(&mut queued).await.is_pending());
    // Full: waiting a moment ends overloaded; waiting long enough gets in once a slot frees.
    let short = Instant::now() + Duration::from_millis(20);
    let late = e
        .act_waiting_for_room(Some("c"), request("c"), None, short)
        .await;
    assert!(
        matches!(late, Err(EngineError::Overloaded(_))),
        "{:?}",
        late.err()
    );
    let long = Instant::now() + Duration::from_secs(30);
    let mut waiting = Box::pin(e.act_waiting_for_room(Some("c"), request("c"), None, long));
    assert!(poll_once(&mut waiting).await.is_pending());
    backend.release();
    assert!(running.await.unwrap().is_ok() && queued.await.is_ok());
    assert_eq!(waiting.await.unwrap().output.chunk_index, 0);
    assert_eq!(backend.ran(), vec!["a", "b", "c"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn requests_unfinished_at_the_drain_deadline_are_answered() {
    let backend = Scripted::closed();
    let e = engine(backend.clone(), 4);
    let running = spawn_act(&e, "a", "a", None);
    backend.wait_for_runs(1).await;
    let mut queued = Box::pin(e.act(Some("b"), request("b"), None));
    assert!(poll_once(&mut queued).await.is_pending());
    assert!(
        !e.shutdown(Duration::from_millis(50)).await,
        "nothing could finish"
    );
    assert!(matches!(
        running.await.unwrap(),
        Err(EngineError::ShuttingDown)
    ));
    assert!(matches!(queued.await, Err(EngineError::ShuttingDown)));
    backend.release(); // the worker's run finishes unheard; b never reaches the model
    assert_eq!(backend.ran(), vec!["a"]);
}

/// Found by the transport property tests: a finite state this large overflows the tiny
/// model's arithmetic, and the engine answered with NaN actions (written as `null` in a
/// JSON reply). It is now an input error naming the state.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_state_that_overflows_the_model_is_refused_not_answered_with_nan() {
    let e = tiny_engine(SessionLimits::default());
    let mut req = frames_request(3);
    req.observation.state = vec![3e38; 8];
    match e.act(Some("a"), req, None).await {
        Err(EngineError::InvalidInput { field, message }) => {
            assert_eq!(field, "state");
            assert!(message.contains("not finite"), "{message}");
        }
        Err(other) => panic!("not an input error: {other}"),
        Ok(r) => panic!("answered with actions {:?}", &r.output.actions[..4]),
    }
    // The session serves its next request.
    let next = e.act(Some("a"), frames_request(3), None).await.unwrap();
    assert!(next.output.actions.iter().all(|a| a.is_finite()));
}
