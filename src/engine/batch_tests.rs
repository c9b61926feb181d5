//! Cross-session batching in the engine: what forms a batch (requests of different
//! sessions waiting at once, at most `max_batch`, held open for `batch_wait`), what each
//! reply says of it, a panic that fails only its own request, and chunks through the
//! engine on the `tiny` model equal with batching on and off.

use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::engine::runner::tests::{frames_request, poll_once, request, until, Scripted};
use crate::engine::{ActResponse, Backend, Engine, EngineConfig, EngineError};
use crate::model::{LoadOptions, Policy, Sampler};
use candle_core::Device;

fn batching(backend: Arc<dyn Backend>, max_batch: usize, batch_wait: Duration) -> Arc<Engine> {
    let config = EngineConfig {
        max_batch,
        batch_wait,
        ..EngineConfig::default()
    };
    Arc::new(Engine::new(backend, config).unwrap())
}

/// Acts on sessions `ids` admitted while the model is held on session "first", so they
/// wait in the queue together; returns every reply once the model is let go.
async fn queued_behind_one(
    e: &Arc<Engine>,
    backend: &Scripted,
    ids: &[&'static str],
) -> Vec<ActResponse> {
    let mut first = Box::pin(e.act(Some("first"), request("first"), None));
    assert!(poll_once(&mut first).await.is_pending());
    backend.wait_for_runs(1).await;
    let mut waiting = Vec::new();
    for id in ids {
        let mut act = Box::pin(e.act(Some(id), request(id), None));
        assert!(poll_once(&mut act).await.is_pending());
        waiting.push(act);
    }
    until(
        || e.stats().queue_depth == ids.len(),
        "the requests to queue",
    )
    .await;
    backend.release();
    let mut replies = vec![first.await.unwrap()];
    for act in waiting {
        replies.push(act.await.unwrap());
    }
    replies
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn requests_of_different_sessions_waiting_together_run_as_one_batch() {
    let backend = Scripted::closed();
    let e = batching(backend.clone(), 8, Duration::ZERO);
    let replies = queued_behind_one(&e, &backend, &["a", "b", "c"]).await;
    let sizes: Vec<usize> = replies.iter().map(|r| r.batch.size).collect();
    assert_eq!(sizes, [1, 3, 3, 3]);
    assert!(replies
        .iter()
        .all(|r| r.batch.wait < Duration::from_secs(1)));
    // Each reply is its own session's.
    let ids: Vec<&str> = replies.iter().map(|r| r.session_id.as_str()).collect();
    assert_eq!(ids, ["first", "a", "b", "c"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_batch_takes_at_most_max_batch_requests_in_arrival_order() {
    let backend = Scripted::closed();
    let e = batching(backend.clone(), 2, Duration::ZERO);
    let replies = queued_behind_one(&e, &backend, &["a", "b", "c", "d", "e"]).await;
    let sizes: Vec<usize> = replies.iter().map(|r| r.batch.size).collect();
    assert_eq!(sizes, [1, 2, 2, 2, 2, 1]);
    assert_eq!(backend.ran(), ["first", "a", "b", "c", "d", "e"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn max_batch_one_runs_every_request_alone() {
    let backend = Scripted::closed();
    let e = batching(backend.clone(), 1, Duration::ZERO);
    let replies = queued_behind_one(&e, &backend, &["a", "b"]).await;
    assert!(replies.iter().all(|r| r.batch.size == 1));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn batch_wait_holds_a_batch_open_for_a_later_request() {
    let backend = Scripted::opened();
    let e = batching(backend.clone(), 4, Duration::from_millis(500));
    let first = {
        let e = e.clone();
        tokio::spawn(async move { e.act(Some("a"), request("a"), None).await })
    };
    until(
        || e.stats().queue_depth == 0 && e.stats().inflight == 1,
        "the worker to take a",
    )
    .await;
    tokio::time::sleep(Duration::from_millis(20)).await;
    let second = e.act(Some("b"), request("b"), None).await.unwrap();
    let first = first.await.unwrap().unwrap();
    assert_eq!((first.batch.size, second.batch.size), (2, 2));
    assert!(
        first.batch.wait >= Duration::from_millis(15),
        "{:?}",
        first.batch.wait
    );
    assert!(first.queue >= first.batch.wait);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_that_panics_fails_alone_and_its_batch_is_served() {
    let backend = Scripted::closed();
    let e = batching(backend.clone(), 8, Duration::ZERO);
    let mut first = Box::pin(e.act(Some("first"), request("first"), None));
    assert!(poll_once(&mut first).await.is_pending());
    backend.wait_for_runs(1).await;
    let mut acts = Vec::new();
    for (id, prompt) in [("a", "ok"), ("b", "panic"), ("c", "ok")] {
        let mut act = Box::pin(e.act(Some(id), request(prompt), None));
        assert!(poll_once(&mut act).await.is_pending());
        acts.push(act);
    }
    until(|| e.stats().queue_depth == 3, "the requests to queue").await;
    backend.release();
    assert!(first.await.is_ok());
    let mut out = Vec::new();
    for act in acts {
        out.push(act.await);
    }
    assert!(
        out[0].is_ok() && out[2].is_ok(),
        "{:?} {:?}",
        out[0].as_ref().err(),
        out[2].as_ref().err()
    );
    assert!(matches!(&out[1], Err(EngineError::Internal(m)) if m.contains("panicked")));
    // The batch stopped at the panic; then each request ran again alone.
    assert_eq!(backend.ran(), ["first", "ok", "panic", "ok", "panic", "ok"]);
    assert!(e.act(Some("b"), request("after"), None).await.is_ok());
}

/// Many robots at once on the real model: every chunk is the one it gets with batching
/// off, and batches did form.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn chunks_through_a_batching_engine_equal_those_with_batching_off() {
    let run = |max_batch: usize| async move {
        let policy = Policy::load("tiny", &LoadOptions::default(), &Device::Cpu).unwrap();
        let e = batching(Arc::new(policy), max_batch, Duration::from_millis(2));
        let mut tasks = Vec::new();
        for robot in 0..6u8 {
            let e = e.clone();
            tasks.push(tokio::spawn(async move {
                let id = format!("robot-{robot}");
                let mut out = Vec::new();
                for round in 0..4u8 {
                    let mut req = frames_request(robot * 7 + round % 2);
                    req.seed = Some(u64::from(robot) * 100 + u64::from(round));
                    req.sampler = Some(match robot % 3 {
                        0 => Sampler::TwoStep,
                        1 => Sampler::Euler { steps: 3 },
                        _ => Sampler::Warm { steps: 2 },
                    });
                    req.executed = Some(2);
                    let r = e.act(Some(&id), req, None).await.unwrap();
                    out.push((r.output.actions, r.batch.size));
                }
                out
            }));
        }
        let started = Instant::now();
        let mut all = Vec::new();
        for t in tasks {
            all.push(t.await.unwrap());
        }
        assert!(started.elapsed() < Duration::from_secs(60));
        all
    };
    let alone = run(1).await;
    let batched = run(8).await;
    let mut largest = 1;
    for (a, b) in alone.iter().zip(&batched) {
        for ((x, size_alone), (y, size)) in a.iter().zip(b) {
            assert_eq!(*size_alone, 1);
            largest = largest.max(*size);
            let scale = x.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
            let diff = x.iter().zip(y).fold(0f32, |m, (p, q)| m.max((p - q).abs()));
            assert!(diff / scale <= 1e-5, "{diff}");
        }
    }
    assert!(largest > 1, "no batch formed");
}
