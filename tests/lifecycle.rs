//! Session eviction and graceful shutdown through the running server.

mod common;

use common::{rt, TestServer};
use futures_util::StreamExt;
use std::time::{Duration, Instant};
use vla_serve::transport::grpc::pb::{self, policy_service_client::PolicyServiceClient};

fn request(session: &str, sampler: Option<pb::SamplerOverride>) -> pb::ActRequest {
    common::grpc_act(session, sampler)
}

async fn chunk_index(c: &mut PolicyServiceClient<tonic::transport::Channel>, session: &str) -> u64 {
    c.act(request(session, None))
        .await
        .unwrap()
        .into_inner()
        .chunk_index
}

fn evicted(s: &TestServer, reason: vla_serve::engine::EvictionReason) -> u64 {
    s.engine.stats().store.evicted[reason as usize]
}

#[test]
fn idle_sessions_expire_and_the_caps_evict_the_least_recently_used() {
    use vla_serve::engine::EvictionReason::{Capacity, Ttl};
    // TTL: a session idle past it is swept and its next Act starts cold.
    let s = TestServer::start(&["--session-ttl-secs", "1"]);
    rt().block_on(async {
        let mut c = PolicyServiceClient::connect(format!("http://{}", s.grpc))
            .await
            .unwrap();
        assert_eq!(chunk_index(&mut c, "idle").await, 0);
        assert_eq!(chunk_index(&mut c, "idle").await, 1);
        let until = Instant::now() + Duration::from_secs(10);
        while s.engine.stats().store.sessions > 0 && Instant::now() < until {
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        assert_eq!(s.engine.stats().store.sessions, 0);
        assert!(evicted(&s, Ttl) >= 1);
        assert_eq!(chunk_index(&mut c, "idle").await, 0);
    });
    drop(s);

    // Session cap: a third session evicts the least recently used of two.
    let s = TestServer::start(&["--max-sessions", "2"]);
    let one_cache = rt().block_on(async {
        let mut c = PolicyServiceClient::connect(format!("http://{}", s.grpc))
            .await
            .unwrap();
        for id in ["a", "b", "a", "c"] {
            chunk_index(&mut c, id).await;
        }
        assert_eq!(s.engine.stats().store.sessions, 2);
        assert_eq!(evicted(&s, Capacity), 1);
        assert_eq!(
            chunk_index(&mut c, "a").await,
            2,
            "a was used recently and kept"
        );
        assert_eq!(chunk_index(&mut c, "b").await, 0, "b was evicted");
        s.engine.stats().store.cache_bytes / 2
    });
    drop(s);

    // Byte cap: room for one session's cache; the second evicts the first.
    let cap = (one_cache + one_cache / 2).to_string();
    let s = TestServer::start(&["--max-cache-bytes", &cap]);
    rt().block_on(async {
        let mut c = PolicyServiceClient::connect(format!("http://{}", s.grpc))
            .await
            .unwrap();
        chunk_index(&mut c, "x").await;
        chunk_index(&mut c, "y").await;
        let stats = s.engine.stats().store;
        assert!(stats.cache_bytes <= one_cache + one_cache / 2, "{stats:?}");
        assert_eq!(evicted(&s, Capacity), 1);
        assert_eq!(chunk_index(&mut c, "x").await, 0, "x was evicted");
    });
}

fn readyz(base: &str) -> Option<u16> {
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .build()
        .into();
    agent
        .get(&format!("{base}/readyz"))
        .call()
        .ok()
        .map(|r| r.status().as_u16())
}

#[test]
fn shutdown_drains_in_flight_requests_and_closes_streams() {
    let mut s = TestServer::start(&["--drain-secs", "30"]);
    let base = s.base();
    let grpc = format!("http://{}", s.grpc);
    let ws_url = format!("ws://{}/", s.http);
    let runtime = rt();
    let (mut stream, mut ws) = runtime.block_on(async {
        let mut c = PolicyServiceClient::connect(grpc.clone()).await.unwrap();
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let mut stream = c
            .stream_act(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
            .unwrap()
            .into_inner();
        tx.send(request("", None)).await.unwrap();
        assert_eq!(stream.message().await.unwrap().unwrap().chunk_index, 0);
        std::mem::forget(tx); // keep the stream open from the client's side
        let (mut ws, _) = tokio_tungstenite::connect_async(&ws_url).await.unwrap();
        ws.next().await.unwrap().unwrap(); // metadata
        (stream, ws)
    });
    // Slow requests (100 Euler steps each) on four sessions keep the model busy.
    let slow = pb::SamplerOverride {
        kind: Some(pb::sampler_override::Kind::EulerSteps(100)),
    };
    let workers: Vec<_> = (0..4)
        .map(|i| {
            let (grpc, slow) = (grpc.clone(), slow);
            std::thread::spawn(move || {
                rt().block_on(async {
                    let mut c = PolicyServiceClient::connect(grpc).await.unwrap();
                    c.act(request(&format!("slow-{i}"), Some(slow)))
                        .await
                        .map(|r| r.into_inner().chunk_index)
                })
            })
        })
        .collect();
    let until = Instant::now() + Duration::from_secs(20);
    while s.engine.stats().inflight < 4 && Instant::now() < until {
        std::thread::sleep(Duration::from_millis(2));
    }
    assert_eq!(readyz(&base), Some(200));
    s.begin_shutdown();
    // Readiness goes false while the in-flight requests finish.
    let until = Instant::now() + Duration::from_secs(5);
    let mut ready = readyz(&base);
    while ready == Some(200) && Instant::now() < until {
        std::thread::sleep(Duration::from_millis(5));
        ready = readyz(&base);
    }
    assert_eq!(ready, Some(503), "readiness while draining");
    assert!(
        s.engine.stats().inflight > 0,
        "the drain test needs requests still in flight"
    );
    for w in workers {
        assert_eq!(w.join().unwrap().unwrap(), 0, "in-flight requests finish");
    }
    s.wait().unwrap();
    runtime.block_on(async {
        let end = stream.message().await.unwrap_err();
        assert_eq!(end.code(), tonic::Code::Unavailable, "{}", end.message());
        match ws.next().await {
            Some(Ok(tokio_tungstenite::tungstenite::Message::Close(Some(f)))) => {
                assert_eq!(u16::from(f.code), 1001)
            }
            other => panic!("expected close 1001, got {other:?}"),
        }
    });
    assert_eq!(readyz(&base), None, "the server has stopped listening");
}

#[test]
fn a_full_queue_answers_resource_exhausted_at_once() {
    let s = TestServer::start(&["--queue-depth", "1"]);
    let grpc = format!("http://{}", s.grpc);
    let slow = pb::SamplerOverride {
        kind: Some(pb::sampler_override::Kind::EulerSteps(100)),
    };
    let spawn = |session: &'static str| {
        let grpc = grpc.clone();
        std::thread::spawn(move || {
            rt().block_on(async {
                let mut c = PolicyServiceClient::connect(grpc).await.unwrap();
                c.act(request(session, Some(slow))).await.map(|_| ())
            })
        })
    };
    let wait_for = |what: &dyn Fn() -> bool| {
        let until = Instant::now() + Duration::from_secs(20);
        while !what() && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(1));
        }
        what()
    };
    // One request on the model, one waiting: the queue (depth 1) is full.
    let running = spawn("q-1");
    assert!(wait_for(
        &|| s.engine.stats().inflight == 1 && s.engine.stats().queue_depth == 0
    ));
    let queued = spawn("q-2");
    assert!(wait_for(&|| s.engine.stats().queue_depth == 1));
    let refused = rt().block_on(async {
        let mut c = PolicyServiceClient::connect(grpc.clone()).await.unwrap();
        c.act(request("q-3", None)).await.unwrap_err()
    });
    assert_eq!(
        refused.code(),
        tonic::Code::ResourceExhausted,
        "{}",
        refused.message()
    );
    // The admission bound (queue depth plus the worker) refuses it before the queue could.
    assert!(
        refused
            .message()
            .contains("2 requests are already waiting or running"),
        "{}",
        refused.message()
    );
    let still_busy = s.engine.stats().inflight >= 2;
    assert!(
        still_busy,
        "refused while the others were still being served"
    );
    running.join().unwrap().unwrap();
    queued.join().unwrap().unwrap();
}
