//! What a careless or hostile client can do, end to end on ephemeral ports: bounded work
//! per request and per session, dropped requests of clients that left, answers for every
//! request a drain cannot finish, errors naming the field on every route.
//!
//! Requests are held where the test wants them by taking a session's lock from the
//! test (as a running request does), so every step waits on an event, never on timing.

mod common;

use base64::Engine as _;
use common::openpi::*;
use common::{agent, post_text, proc_memory, rt, wait_for, TestServer};
use futures_util::{SinkExt, StreamExt};
use serde_json::{json, Value};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::Message;

fn post(url: &str, body: &str) -> (u16, Value) {
    let (status, text) = post_text(url, body);
    let json = serde_json::from_str(&text).unwrap_or_else(|_| panic!("not JSON: {text}"));
    (status, json)
}

fn observation() -> Value {
    let data = base64::engine::general_purpose::STANDARD.encode(vec![7u8; 32 * 32 * 3]);
    json!({
        "images": {"base_0_rgb": {"height": 32, "width": 32, "data": data}},
        "state": [0.1],
        "prompt": "go",
    })
}

/// Posts an observation to session `id` from another thread; the answer arrives on `tx`.
fn post_in_background(s: &TestServer, id: &str, tx: &mpsc::Sender<(u16, Value)>) {
    let url = format!("{}/v1/sessions/{id}/act", s.base());
    let tx = tx.clone();
    std::thread::spawn(move || {
        let _ = tx.send(post(&url, &observation().to_string()));
    });
}

/// Takes session `id`'s lock as a running request would: requests for it wait.
fn hold_session(s: &TestServer, id: &str) -> tokio::sync::OwnedMutexGuard<impl Sized> {
    let entry = s.engine.sessions().get_or_open(id).unwrap();
    entry.session.clone().try_lock_owned().unwrap()
}

fn metric(s: &TestServer, series: &str) -> f64 {
    let text = agent()
        .get(&format!("{}/metrics", s.base()))
        .call()
        .unwrap()
        .body_mut()
        .read_to_string()
        .unwrap();
    text.lines()
        .filter(|l| l.starts_with(series))
        .map(|l| l.rsplit(' ').next().unwrap().parse::<f64>().unwrap())
        .sum()
}

#[test]
fn requests_waiting_on_one_session_are_bounded_like_the_queue() {
    // One worker and a queue of 2: three requests admitted in all.
    let s = TestServer::start(&["--queue-depth", "2"]);
    let held = hold_session(&s, "s");
    let (tx, rx) = mpsc::channel();
    for _ in 0..10 {
        post_in_background(&s, "s", &tx);
    }
    // Three wait on the session; the other seven are refused at once.
    for _ in 0..7 {
        let (status, body) = rx.recv_timeout(Duration::from_secs(20)).unwrap();
        assert_eq!(status, 429, "{body}");
        assert!(body["error"]
            .as_str()
            .unwrap()
            .contains("waiting or running"));
    }
    assert_eq!(s.engine.stats().inflight, 3);
    // The bound covers every session, not only the busy one.
    let other = post(
        &format!("{}/v1/sessions/t/act", s.base()),
        &observation().to_string(),
    );
    assert_eq!(other.0, 429);
    drop(held);
    for _ in 0..3 {
        assert_eq!(rx.recv_timeout(Duration::from_secs(20)).unwrap().0, 200);
    }
}

#[test]
fn a_websocket_waits_for_room_and_a_client_that_left_never_reaches_the_model() {
    let s = TestServer::start(&["--queue-depth", "1", "--max-request-bytes", "1000000"]);
    // Two HTTP requests fill the admission (one worker, a queue of one), held on "s".
    let held = hold_session(&s, "s");
    let (tx, rx) = mpsc::channel();
    post_in_background(&s, "s", &tx);
    post_in_background(&s, "s", &tx);
    wait_for("two admitted requests", || s.engine.stats().inflight == 2);
    rt().block_on(async {
        // Ten robots send an observation and hang up while it waits for room.
        for i in 0..10 {
            let mut ws = connect(&s, None).await.unwrap();
            binary(&mut ws).await;
            ws.send(Message::Binary(pack(&libero(i)).into()))
                .await
                .unwrap();
            drop(ws);
        }
        // One that stays waits its turn instead of being closed.
        let mut ws = connect(&s, None).await.unwrap();
        binary(&mut ws).await;
        ws.send(Message::Binary(pack(&libero(1)).into()))
            .await
            .unwrap();
        // Each connection frees its session when it closes: only "s" and this one left.
        wait_for("the ten connections to close", || {
            s.engine.stats().store.sessions == 2
        });
        drop(held);
        let reply = binary(&mut ws).await;
        assert_eq!(get(&reply, "chunk_index").as_u64(), Some(0));
    });
    for _ in 0..2 {
        assert_eq!(rx.recv_timeout(Duration::from_secs(20)).unwrap().0, 200);
    }
    // The model ran the two HTTP requests and the one websocket request, nothing else.
    assert_eq!(metric(&s, "vla_chunks_total{"), 3.0);
    assert_eq!(
        metric(&s, "vla_requests_total{transport=\"ws\",outcome=\"ok\"}"),
        1.0
    );
}

#[test]
fn an_open_websocket_keeps_its_session_through_the_ttl() {
    let s = TestServer::start(&["--session-ttl-secs", "0", "--max-request-bytes", "1000000"]);
    rt().block_on(async {
        let mut ws = connect(&s, None).await.unwrap();
        binary(&mut ws).await;
        assert_eq!(
            get(&infer(&mut ws, &libero(1)).await, "chunk_index").as_u64(),
            Some(0)
        );
        // An HTTP session left idle is swept: the sweeper has run since the first chunk.
        let url = format!("{}/v1/sessions/idle/act", s.base());
        assert_eq!(post(&url, &observation().to_string()).0, 200);
        let ttl = "vla_sessions_evicted_total{reason=\"ttl\"}";
        wait_for("a TTL sweep", || metric(&s, ttl) >= 1.0);
        let second = infer(&mut ws, &libero(1)).await;
        assert_eq!(get(&second, "chunk_index").as_u64(), Some(1), "not evicted");
        assert_eq!(get(&second, "prompt_truncated").as_bool(), Some(false));
    });
}

#[test]
fn the_drain_answers_every_accepted_request_by_its_deadline() {
    let mut s = TestServer::start(&["--drain-secs", "1"]);
    let _held = hold_session(&s, "s");
    let (tx, rx) = mpsc::channel();
    for _ in 0..4 {
        post_in_background(&s, "s", &tx);
    }
    wait_for("four admitted requests", || s.engine.stats().inflight == 4);
    let began = Instant::now();
    s.begin_shutdown();
    for _ in 0..4 {
        let (status, body) = rx.recv_timeout(Duration::from_secs(20)).unwrap();
        assert_eq!(status, 503, "{body}");
        assert!(body["error"].as_str().unwrap().contains("shutting down"));
    }
    s.wait().unwrap();
    let took = began.elapsed();
    assert!(took < Duration::from_millis(1500), "shutdown took {took:?}");
}

#[test]
fn every_error_is_json_naming_the_field() {
    let s = TestServer::start(&[]);
    let act = format!("{}/v1/sessions/a/act", s.base());
    let check = |body: Value, field: &str| {
        let (status, reply) = post(&act, &body.to_string());
        assert_eq!(status, 400, "{reply}");
        let msg = reply["error"].as_str().unwrap();
        assert!(
            msg.starts_with(&format!("invalid {field}:")),
            "{field}: {msg}"
        );
    };
    let mut o = observation();
    o["images"]["base_0_rgb"]["height"] = json!("32");
    check(o, "images.base_0_rgb.height");
    let mut o = observation();
    o["seed"] = json!(-1);
    check(o, "seed");
    let mut o = observation();
    o["state"] = json!("a");
    check(o, "state");
    let mut o = observation();
    o["images"]["base_0_rgb"]["data"] = json!("AAAA");
    check(o, "images.base_0_rgb.data");
    let mut o = observation();
    o["images"]["front"] = o["images"]["base_0_rgb"].clone();
    check(o, "images.front");
    // Routes, methods and bodies axum refuses itself answer JSON too.
    let mut r = agent().get(&format!("{}/nope", s.base())).call().unwrap();
    assert_eq!(r.status().as_u16(), 404);
    let v: Value = serde_json::from_str(&r.body_mut().read_to_string().unwrap()).unwrap();
    assert!(v["error"].is_string());
    let mut r = agent().get(&act).call().unwrap();
    assert_eq!(r.status().as_u16(), 405);
    let v: Value = serde_json::from_str(&r.body_mut().read_to_string().unwrap()).unwrap();
    assert!(v["error"].is_string());
    let (status, v) = post(&act, &" ".repeat(300_000));
    assert_eq!(status, 413, "{v}");
    assert!(v["error"].is_string());
}

#[test]
fn openpi_errors_name_the_clients_key() {
    let s = TestServer::start(&["--max-request-bytes", "1000000"]);
    rt().block_on(async {
        let mut ws = connect(&s, None).await.unwrap();
        binary(&mut ws).await;
        let obs = map(vec![
            ("observation/image", nd("|u1", &[0, 224, 3], vec![])),
            ("observation/state", nd("<f8", &[1], vec![0; 8])),
        ]);
        ws.send(Message::Binary(pack(&obs).into())).await.unwrap();
        match ws.next().await.unwrap().unwrap() {
            Message::Text(t) => assert!(t.contains("observation/image.shape"), "{t}"),
            other => panic!("expected the error text, got {other:?}"),
        }
        // An error the model finds is named by the client's key too.
        let mut ws = connect(&s, None).await.unwrap();
        binary(&mut ws).await;
        let obs = map(vec![
            ("observation/image", nd("|u1", &[4, 4, 3], vec![0; 48])),
            ("observation/state", nd("<f8", &[40], vec![0; 320])),
        ]);
        ws.send(Message::Binary(pack(&obs).into())).await.unwrap();
        match ws.next().await.unwrap().unwrap() {
            Message::Text(t) => assert!(t.starts_with("invalid observation/state:"), "{t}"),
            other => panic!("expected the error text, got {other:?}"),
        }
    });
}

/// The server binary as its own process, so its memory is its own to read.
struct Child {
    child: std::process::Child,
    http: String,
}

impl Child {
    fn start(extra: &[&str]) -> Child {
        use std::io::BufRead;
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_vla-serve"))
            .args(["serve", "--model", "tiny", "--http-addr", "127.0.0.1:0"])
            .args(["--grpc-addr", "127.0.0.1:0"])
            .args(extra)
            .env("NO_COLOR", "1")
            .env("RUST_LOG", "info")
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let stderr = std::io::BufReader::new(child.stderr.take().unwrap());
        let mut lines = stderr.lines().map_while(Result::ok);
        let http = lines
            .find_map(|l| {
                let rest = l.split("HTTP listening on ").nth(1)?;
                Some(rest.split_whitespace().next()?.to_string())
            })
            .expect("the server never said where it listens");
        std::thread::spawn(move || lines.for_each(drop));
        Child { child, http }
    }

    /// Peak resident memory so far (Linux's VmHWM), in bytes.
    fn peak_rss(&self) -> u64 {
        proc_memory(&self.child.id().to_string(), "VmHWM")
    }
}

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A PNG of `side` x `side` black pixels: a few kilobytes that decode to side² x 3 bytes.
fn black_png(side: u32) -> String {
    let img = image::RgbImage::new(side, side);
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    base64::engine::general_purpose::STANDARD.encode(png)
}

#[test]
fn small_bodies_that_decode_to_gigabytes_are_refused_before_decoding() {
    let s = Child::start(&[]);
    let act = format!("http://{}/v1/sessions/a/act", s.http);
    assert_eq!(post(&act, &observation().to_string()).0, 200);
    let before = s.peak_rss();
    let png = black_png(4096);
    let image = json!({"encoding": "png", "height": 4096, "width": 4096, "data": png});
    // 32 images under names the model does not have: 1.6 GB decoded, refused by name.
    let images: serde_json::Map<String, Value> = (0..32)
        .map(|i| (format!("cam{i}"), image.clone()))
        .collect();
    let body = json!({"images": images, "prompt": "go"}).to_string();
    assert!(
        body.len() < 16 << 20,
        "{} bytes, over the default cap",
        body.len()
    );
    let (status, reply) = post(&act, &body);
    assert_eq!(status, 400, "{reply}");
    assert!(
        reply["error"].as_str().unwrap().contains("images.cam"),
        "{reply}"
    );
    // The model's two cameras at 4096 x 4096: 100 MB decoded, over the 32 MiB budget.
    let body = json!({
        "images": {"base_0_rgb": image.clone(), "left_wrist_0_rgb": image},
        "prompt": "go",
    });
    let (status, reply) = post(&act, &body.to_string());
    assert_eq!(status, 400, "{reply}");
    assert!(
        reply["error"]
            .as_str()
            .unwrap()
            .starts_with("invalid images:"),
        "{reply}"
    );
    // Neither was decoded: one 4096 x 4096 image alone would take 50 MB (what grows is
    // the 11 MB body and its parsed strings).
    let grew = s.peak_rss().saturating_sub(before);
    eprintln!(
        "peak RSS {} MB before, grew {} kB",
        before >> 20,
        grew >> 10
    );
    assert!(grew < 40 << 20, "peak RSS grew by {} MB", grew >> 20);
    // Still serving.
    assert_eq!(post(&act, &observation().to_string()).0, 200);
}

#[test]
fn an_open_grpc_stream_keeps_its_session_through_the_ttl() {
    use vla_serve::transport::grpc::pb;
    let s = TestServer::start(&["--session-ttl-secs", "0"]);
    rt().block_on(async {
        let mut c =
            pb::policy_service_client::PolicyServiceClient::connect(format!("http://{}", s.grpc))
                .await
                .unwrap();
        let act = || {
            let img = pb::Image {
                height: 8,
                width: 8,
                encoding: 0,
                data: vec![3; 192],
            };
            pb::ActRequest {
                session_id: "streamed".into(),
                observation: Some(pb::Observation {
                    images: [("base_0_rgb".to_string(), img)].into_iter().collect(),
                    ..Default::default()
                }),
                ..Default::default()
            }
        };
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let mut replies = c
            .stream_act(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
            .unwrap()
            .into_inner();
        tx.send(act()).await.unwrap();
        assert_eq!(replies.message().await.unwrap().unwrap().chunk_index, 0);
        // An HTTP session left idle is swept: the sweeper has run since the first chunk.
        let url = format!("{}/v1/sessions/idle/act", s.base());
        assert_eq!(post(&url, &observation().to_string()).0, 200);
        let ttl = "vla_sessions_evicted_total{reason=\"ttl\"}";
        wait_for("a TTL sweep", || metric(&s, ttl) >= 1.0);
        tx.send(act()).await.unwrap();
        assert_eq!(replies.message().await.unwrap().unwrap().chunk_index, 1);
    });
}
