//! A bounded soak: 16 sessions over the openpi websocket, HTTP and gRPC for 20 s on the
//! `tiny` model, beside a client sending hostile msgpack bodies and clients that begin
//! request bodies and never finish them (each cut at the body-read timeout and replaced).
//! No request may fail, every session's chunk indices run 0, 1, 2, … with
//! no gap or restart, and the process's resident memory may grow by at most
//! `RSS_GROWTH_BOUND` over the soak and `RSS_STEADY_BOUND` over its last three quarters,
//! once every session has its cache (its own test binary, so the memory is this test's).

mod common;

use base64::Engine as _;
use common::openpi::*;
use common::{proc_memory, TestServer};
use std::time::{Duration, Instant};
use vla_serve::transport::grpc::pb;

const SOAK: Duration = Duration::from_secs(20);
/// Caches are bounded per session and the sessions are fixed, so after warm-up memory
/// should stay flat; the bound leaves room for allocator noise, not for a leak of a few
/// kilobytes per request (thousands of requests run).
const RSS_GROWTH_BOUND: u64 = 48 << 20;
/// With every session and connection set up, a quarter into the soak.
const RSS_STEADY_BOUND: u64 = 16 << 20;

/// Request bodies begun and never finished kept open at once.
const STALLED: usize = 8;

/// Keeps `STALLED` bodies begun on `addr` until `until`, each replaced once the server
/// has cut it; returns how many it cut, every one with a 408.
fn stalled_bodies(addr: std::net::SocketAddr, until: Instant) -> usize {
    use std::io::{ErrorKind, Read, Write};
    let head = "POST /v1/sessions/stalled/act HTTP/1.1\r\nHost: soak\r\n\
                Content-Type: application/json\r\nContent-Length: 100000\r\n\r\n{\"images\"";
    let open = || {
        let mut c = std::net::TcpStream::connect(addr).unwrap();
        c.write_all(head.as_bytes()).unwrap();
        c.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
        c
    };
    let mut conns: Vec<_> = (0..STALLED).map(|_| open()).collect();
    let mut cut = 0;
    while Instant::now() < until {
        for c in &mut conns {
            let mut buf = [0u8; 512];
            match c.read(&mut buf) {
                Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {}
                Ok(n) => {
                    let answer = String::from_utf8_lossy(&buf[..n]);
                    assert!(answer.starts_with("HTTP/1.1 408"), "{answer}");
                    cut += 1;
                    *c = open();
                }
                Err(e) => panic!("a stalled body was reset, not answered: {e}"),
            }
        }
    }
    cut
}

fn rss() -> u64 {
    proc_memory("self", "VmRSS")
}

/// Asserts that `chunks` is 0, 1, 2, …
fn contiguous(who: &str, chunks: &[u64]) {
    assert!(chunks.len() > 10, "{who}: only {} chunks", chunks.len());
    for (i, &c) in chunks.iter().enumerate() {
        assert_eq!(c, i as u64, "{who}: chunk {i} has index {c}: {chunks:?}");
    }
}

fn http_session(base: String, id: String, until: Instant) -> Vec<u64> {
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .build()
        .into();
    let url = format!("{base}/v1/sessions/{id}/act");
    let mut chunks = Vec::new();
    let mut frame = 0u8;
    while Instant::now() < until {
        frame = frame.wrapping_add(1);
        let data = base64::engine::general_purpose::STANDARD.encode(vec![frame; 32 * 32 * 3]);
        let body = serde_json::json!({
            "images": {"base_0_rgb": {"height": 32, "width": 32, "data": data}},
            "state": [0.1], "prompt": "soak",
        });
        let mut r = agent
            .post(&url)
            .header("content-type", "application/json")
            .send(body.to_string())
            .unwrap();
        let text = r.body_mut().read_to_string().unwrap();
        assert_eq!(r.status().as_u16(), 200, "{id}: {text}");
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        chunks.push(v["chunk_index"].as_u64().unwrap());
    }
    chunks
}

/// A hostile msgpack body beside the robots: one 600 KB key over a map of 4,000 short
/// keys. Each must be refused with a short error, at the cost of its own bytes (spelling
/// out every leaf's path would take 2.4 GB a body). Returns how many were sent.
fn long_key_attacker(base: String, until: Instant) -> usize {
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .build()
        .into();
    let mut leaves = Vec::new();
    for i in 0..4000u32 {
        let k = format!("{i:x}");
        leaves.push(0xa0 | k.len() as u8);
        leaves.extend(k.as_bytes());
        leaves.push(0xc0);
    }
    let long = vec![b'k'; 600_000];
    let mut body = vec![0x81, 0xdb];
    body.extend((long.len() as u32).to_be_bytes());
    body.extend(&long);
    body.push(0xde);
    body.extend(4000u16.to_be_bytes());
    body.extend(&leaves);
    let url = format!("{base}/v1/sessions/attacker/act");
    let mut sent = 0;
    while Instant::now() < until {
        let mut r = agent
            .post(&url)
            .header("content-type", "application/msgpack")
            .send(&body[..])
            .unwrap();
        let text = r.body_mut().read_to_string().unwrap();
        assert_eq!(r.status().as_u16(), 400, "{}", &text[..text.len().min(200)]);
        assert!(text.len() < 4096, "a {} byte error", text.len());
        sent += 1;
        std::thread::sleep(Duration::from_millis(50));
    }
    sent
}

async fn grpc_session(addr: String, id: String, until: Instant) -> Vec<u64> {
    let mut c = pb::policy_service_client::PolicyServiceClient::connect(addr)
        .await
        .unwrap();
    let mut chunks = Vec::new();
    let mut frame = 0u8;
    while Instant::now() < until {
        frame = frame.wrapping_add(1);
        let img = pb::Image {
            height: 32,
            width: 32,
            encoding: 0,
            data: vec![frame; 32 * 32 * 3],
        };
        let obs = pb::Observation {
            images: [("base_0_rgb".to_string(), img)].into_iter().collect(),
            state: vec![0.1],
            prompt: "soak".into(),
        };
        let r = c
            .act(pb::ActRequest {
                session_id: id.clone(),
                observation: Some(obs),
                ..Default::default()
            })
            .await
            .unwrap_or_else(|e| panic!("{id}: {e}"));
        chunks.push(r.into_inner().chunk_index);
    }
    chunks
}

async fn ws_session(s: &TestServer, until: Instant) -> Vec<u64> {
    let mut ws = connect(s, None).await.unwrap();
    binary(&mut ws).await;
    let mut chunks = Vec::new();
    let mut frame = 0u8;
    while Instant::now() < until {
        frame = frame.wrapping_add(1);
        let reply = infer(&mut ws, &libero(frame)).await;
        chunks.push(get(&reply, "chunk_index").as_u64().unwrap());
    }
    chunks
}

#[test]
fn sixteen_sessions_over_every_transport_for_twenty_seconds() {
    let s = TestServer::start(&[
        "--max-request-bytes",
        "1000000",
        "--body-read-timeout-secs",
        "1",
    ]);
    let warm = Instant::now() + Duration::from_secs(2);
    let _ = http_session(s.base(), "warm-up".into(), warm);
    let before = rss();
    let until = Instant::now() + SOAK;
    let steady = std::thread::spawn(move || {
        std::thread::sleep(SOAK / 4);
        rss()
    });
    let addr = s.http;
    let stalled = std::thread::spawn(move || stalled_bodies(addr, until));
    let http: Vec<_> = (0..5)
        .map(|i| {
            let (base, id) = (s.base(), format!("http-{i}"));
            std::thread::spawn(move || http_session(base, id, until))
        })
        .collect();
    let base = s.base();
    let attacker = std::thread::spawn(move || long_key_attacker(base, until));
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let (grpc, ws) = rt.block_on(async {
        let grpc: Vec<_> = (0..5)
            .map(|i| {
                let addr = format!("http://{}", s.grpc);
                tokio::spawn(grpc_session(addr, format!("grpc-{i}"), until))
            })
            .collect();
        let ws = futures_util::future::join_all((0..6).map(|_| ws_session(&s, until))).await;
        let mut done = Vec::new();
        for g in grpc {
            done.push(g.await.unwrap());
        }
        (done, ws)
    });
    let mut requests = 0;
    for (i, h) in http.into_iter().enumerate() {
        let chunks = h.join().unwrap();
        requests += chunks.len();
        contiguous(&format!("http-{i}"), &chunks);
    }
    for (i, chunks) in grpc.iter().enumerate() {
        requests += chunks.len();
        contiguous(&format!("grpc-{i}"), chunks);
    }
    for (i, chunks) in ws.iter().enumerate() {
        requests += chunks.len();
        contiguous(&format!("ws-{i}"), chunks);
    }
    // Sixteen sessions at once: their Acts ran in batches (the default --max-batch), and
    // every session's chunks above still came in order, none lost.
    let metrics = ureq::get(format!("{}/metrics", s.base()))
        .call()
        .unwrap()
        .body_mut()
        .read_to_string()
        .unwrap();
    let series = |name: &str| -> f64 {
        let line = metrics.lines().find(|l| l.starts_with(name));
        line.and_then(|l| l.split_whitespace().last()?.parse().ok())
            .unwrap_or_else(|| panic!("no {name} in /metrics"))
    };
    let mean_batch = series("vla_batch_size_sum") / series("vla_batch_size_count");
    assert!(mean_batch > 1.0, "mean batch {mean_batch}");
    let attacks = attacker.join().unwrap();
    assert!(attacks > 10, "only {attacks} hostile bodies sent");
    let cut = stalled.join().unwrap();
    // Each cut at the timeout: about STALLED a second.
    assert!(cut >= STALLED * 5, "only {cut} stalled bodies cut");
    let after = rss();
    let steady = steady.join().unwrap();
    eprintln!(
        "soak: {requests} requests in {SOAK:?} over 16 sessions (mean batch {mean_batch:.2}) \
         beside {attacks} hostile bodies and {cut} stalled ones; RSS {} MB before, {} MB a \
         quarter in, {} MB after",
        before >> 20,
        steady >> 20,
        after >> 20
    );
    let grew = after.saturating_sub(before);
    assert!(grew < RSS_GROWTH_BOUND, "RSS grew by {} MB", grew >> 20);
    let drift = after.saturating_sub(steady);
    assert!(
        drift < RSS_STEADY_BOUND,
        "RSS grew by {} MB once steady",
        drift >> 20
    );
    // The websockets' sessions close as the server sees each connection go.
    let until = Instant::now() + Duration::from_secs(20);
    while s.engine.stats().store.sessions != 1 + 10 && Instant::now() < until {
        std::thread::sleep(Duration::from_millis(5));
    }
    assert_eq!(
        s.engine.stats().store.sessions,
        1 + 10,
        "warm-up, HTTP and gRPC remain"
    );
}
