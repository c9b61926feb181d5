//! Connection limits on both listeners: the header-read timeout, the keep-alive idle
//! timeout and the connection cap, with raw sockets where a client library would hide
//! when the server closed a connection.

mod common;

use bytes::Bytes;
use common::{rt, TestServer};
use futures_util::{SinkExt, StreamExt};
use http_body_util::{BodyExt, Full};
use hyper_util::rt::{TokioExecutor, TokioIo};
use std::net::SocketAddr;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::Message;
use tonic_health::pb::{health_client::HealthClient, HealthCheckRequest};
use vla_serve::transport::grpc::pb::{self, policy_service_client::PolicyServiceClient};

/// Generous: the tests run beside other builds on two cores.
const PATIENCE: Duration = Duration::from_secs(10);
/// How often a test looks again while it polls for a state.
const POLL: Duration = Duration::from_millis(10);

/// Waits until the server closes `stream` (end of file or reset), discarding what it
/// sends; `None` if it is still open after `PATIENCE`.
async fn closed_within(stream: &mut TcpStream) -> Option<Instant> {
    let mut buf = [0u8; 4096];
    let until = tokio::time::Instant::now() + PATIENCE;
    loop {
        match tokio::time::timeout_at(until, stream.read(&mut buf)).await {
            Err(_) => return None,
            Ok(Ok(0)) | Ok(Err(_)) => return Some(Instant::now()),
            Ok(Ok(_)) => continue,
        }
    }
}

/// Sends `head` one byte every 50 ms, forever, until the server closes the connection;
/// returns how long after the first byte that was.
async fn trickle(addr: SocketAddr, head: Vec<u8>) -> Option<Duration> {
    let mut stream = TcpStream::connect(addr).await.unwrap();
    let start = Instant::now();
    let mut buf = [0u8; 256];
    for byte in head.iter().cycle() {
        if stream.write_all(&[*byte]).await.is_err() {
            return Some(start.elapsed());
        }
        match tokio::time::timeout(Duration::from_millis(50), stream.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) => return Some(start.elapsed()),
            // Whatever the server sends (its HTTP/2 settings) is read and ignored.
            Ok(Ok(_)) | Err(_) => {}
        }
        if start.elapsed() > PATIENCE {
            return None;
        }
    }
    unreachable!("the head cycles")
}

/// One HTTP/1.1 keep-alive request on `stream`; returns the status line once the whole
/// response (headers and `content-length` body) has arrived.
async fn request(stream: &mut TcpStream, path: &str) -> String {
    let head = format!("GET {path} HTTP/1.1\r\nHost: test\r\n\r\n");
    stream.write_all(head.as_bytes()).await.unwrap();
    read_response(stream).await
}

async fn read_response(stream: &mut TcpStream) -> String {
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        let n = tokio::time::timeout(PATIENCE, stream.read(&mut buf))
            .await
            .expect("a response in time")
            .unwrap();
        assert!(
            n > 0,
            "closed mid-response: {:?}",
            String::from_utf8_lossy(&got)
        );
        got.extend_from_slice(&buf[..n]);
        let text = String::from_utf8_lossy(&got).to_string();
        if let Some(end) = text.find("\r\n\r\n") {
            let len: usize = text[..end]
                .lines()
                .find_map(|l| {
                    let (k, v) = l.split_once(':')?;
                    k.eq_ignore_ascii_case("content-length")
                        .then(|| v.trim().parse().unwrap())
                })
                .expect("a content-length");
            if got.len() >= end + 4 + len {
                return text.lines().next().unwrap().to_string();
            }
        }
    }
}

/// An HTTP/2 connection that has answered one gRPC health check: its request handle
/// (the client closes the connection once that is dropped) and its connection task,
/// which ends when the server closes the connection.
async fn grpc_health_h2(addr: SocketAddr) -> H2 {
    let tcp = TcpStream::connect(addr).await.unwrap();
    let (mut send, conn) =
        hyper::client::conn::http2::handshake(TokioExecutor::new(), TokioIo::new(tcp))
            .await
            .unwrap();
    let conn = tokio::spawn(conn);
    // An empty HealthCheckRequest: no compression flag, zero length.
    let req = hyper::Request::post(format!("http://{addr}/grpc.health.v1.Health/Check"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(Full::new(Bytes::from_static(&[0, 0, 0, 0, 0])))
        .unwrap();
    let res = send.send_request(req).await.unwrap();
    assert_eq!(res.status(), 200);
    let body = res.into_body().collect().await.unwrap();
    let trailers = body.trailers().expect("gRPC trailers");
    assert_eq!(trailers["grpc-status"], "0");
    (send, conn)
}

type H2 = (
    hyper::client::conn::http2::SendRequest<Full<Bytes>>,
    tokio::task::JoinHandle<Result<(), hyper::Error>>,
);

async fn grpc_serving(addr: SocketAddr) -> bool {
    let endpoint = tonic::transport::Endpoint::from_shared(format!("http://{addr}")).unwrap();
    let Ok(channel) = endpoint.connect().await else {
        return false;
    };
    let mut h = HealthClient::new(channel);
    let check = h.check(HealthCheckRequest {
        service: String::new(),
    });
    matches!(tokio::time::timeout(PATIENCE, check).await, Ok(Ok(_)))
}

#[test]
fn trickled_request_heads_are_closed_after_the_header_read_timeout() {
    let header = Duration::from_millis(500);
    let s = TestServer::start(&[
        "--header-read-timeout-secs",
        "0.5",
        "--idle-timeout-secs",
        "60",
    ]);
    let (http, grpc) = (s.http, s.grpc);
    rt().block_on(async {
        // A head that never ends: more header lines, one byte every 50 ms.
        let mut h1 = b"GET /healthz HTTP/1.1\r\nHost: test\r\n".to_vec();
        h1.extend(b"X-Slow: 1\r\n".repeat(100));
        let h2 = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n".to_vec();
        let mut tricklers = Vec::new();
        for _ in 0..10 {
            tricklers.push(tokio::spawn(trickle(http, h1.clone())));
            tricklers.push(tokio::spawn(trickle(grpc, h1.clone())));
            tricklers.push(tokio::spawn(trickle(grpc, h2.clone())));
        }
        // A slow but whole head inside the timeout is served, on the same listener.
        let mut ok = TcpStream::connect(http).await.unwrap();
        for part in ["GET /hea", "lthz HTTP/1.1\r\n", "Host: test\r\n", "\r\n"] {
            ok.write_all(part.as_bytes()).await.unwrap();
            tokio::time::sleep(Duration::from_millis(40)).await;
        }
        assert_eq!(read_response(&mut ok).await, "HTTP/1.1 200 OK");
        for t in tricklers {
            let after = t.await.unwrap().expect("a trickling connection stays open");
            // Still sending bytes, so only the header-read timeout can have closed it.
            assert!(
                after >= header - Duration::from_millis(50) && after < header * 8,
                "closed after {after:?}"
            );
        }
        // The served connection is idle now, well under the idle timeout: still open.
        assert_eq!(request(&mut ok, "/healthz").await, "HTTP/1.1 200 OK");
    });
}

#[test]
fn idle_keep_alive_connections_are_closed_after_the_idle_timeout() {
    let idle = Duration::from_millis(400);
    let s = TestServer::start(&[
        "--idle-timeout-secs",
        "0.4",
        "--header-read-timeout-secs",
        "60",
    ]);
    let (http, grpc) = (s.http, s.grpc);
    rt().block_on(async {
        // HTTP/1.1: two requests keep the connection; then it idles out.
        let mut c = TcpStream::connect(http).await.unwrap();
        assert_eq!(request(&mut c, "/healthz").await, "HTTP/1.1 200 OK");
        assert_eq!(request(&mut c, "/readyz").await, "HTTP/1.1 200 OK");
        let answered = Instant::now();
        let closed = closed_within(&mut c).await.expect("idle HTTP/1.1 closed");
        let after = closed - answered;
        assert!(after >= idle / 2, "{after:?}");

        // A socket that never sends a byte.
        let mut silent = TcpStream::connect(http).await.unwrap();
        let opened = Instant::now();
        let closed = closed_within(&mut silent)
            .await
            .expect("silent socket closed");
        assert!(closed - opened >= idle / 2, "{:?}", closed - opened);

        // HTTP/2 (gRPC): one call, then nothing; the connection task ends when the
        // server closes it.
        let (_send, conn) = grpc_health_h2(grpc).await;
        let answered = Instant::now();
        tokio::time::timeout(PATIENCE, conn)
            .await
            .expect("idle HTTP/2 closed")
            .unwrap()
            .ok();
        let after = answered.elapsed();
        assert!(after >= idle / 2, "{after:?}");
    });
}

#[test]
fn at_the_cap_the_longest_idle_connection_makes_room_for_a_good_request() {
    let s = TestServer::start(&[
        "--max-connections",
        "4",
        "--idle-timeout-secs",
        "60",
        "--header-read-timeout-secs",
        "60",
    ]);
    let (http, grpc) = (s.http, s.grpc);
    rt().block_on(async {
        // HTTP: four idle connections fill the cap: one silent, three kept alive.
        let mut idle = vec![TcpStream::connect(http).await.unwrap()];
        for _ in 0..3 {
            let mut c = TcpStream::connect(http).await.unwrap();
            assert_eq!(request(&mut c, "/healthz").await, "HTTP/1.1 200 OK");
            idle.push(c);
        }
        let mut fresh = TcpStream::connect(http).await.unwrap();
        assert_eq!(request(&mut fresh, "/healthz").await, "HTTP/1.1 200 OK");
        // The one idle the longest (the silent one) was closed for it; the others serve.
        assert!(closed_within(&mut idle[0]).await.is_some());
        for c in &mut idle[1..] {
            assert_eq!(request(c, "/healthz").await, "HTTP/1.1 200 OK");
        }
        // Each new connection, kept open, closes the next idle one.
        let mut kept = Vec::new();
        for _ in 0..3 {
            let mut c = TcpStream::connect(http).await.unwrap();
            assert_eq!(request(&mut c, "/readyz").await, "HTTP/1.1 200 OK");
            kept.push(c);
        }

        // gRPC: two silent sockets and two HTTP/2 connections after a call.
        let mut silent = [
            TcpStream::connect(grpc).await.unwrap(),
            TcpStream::connect(grpc).await.unwrap(),
        ];
        let h2 = [grpc_health_h2(grpc).await, grpc_health_h2(grpc).await];
        assert!(grpc_serving(grpc).await, "a new gRPC client is served");
        assert!(closed_within(&mut silent[0]).await.is_some());
        assert!(!h2[0].1.is_finished() && !h2[1].1.is_finished());
        // The other silent one is still open: it gets an answer (gRPC's, to HTTP/1.1).
        let answer = request(&mut silent[1], "/healthz").await;
        assert!(answer.starts_with("HTTP/1.1 "), "{answer}");
    });
}

#[test]
fn at_the_cap_with_every_connection_busy_a_new_one_is_closed_at_once() {
    let s = TestServer::start(&["--max-connections", "2", "--max-request-bytes", "1000000"]);
    let http = s.http;
    rt().block_on(async {
        // Two open websockets: not evicted before the idle timeout (60 s here).
        let url = format!("ws://{http}/");
        let (mut ws1, _) = tokio_tungstenite::connect_async(&url).await.unwrap();
        let (mut ws2, _) = tokio_tungstenite::connect_async(&url).await.unwrap();
        ws1.next().await.unwrap().unwrap(); // metadata
        ws2.next().await.unwrap().unwrap();
        let mut refused = TcpStream::connect(http).await.unwrap();
        let sent = Instant::now();
        let _ = refused
            .write_all(b"GET /healthz HTTP/1.1\r\nHost: test\r\n\r\n")
            .await;
        let mut buf = Vec::new();
        let read = tokio::time::timeout(PATIENCE, refused.read_to_end(&mut buf)).await;
        assert!(read.is_ok(), "refused promptly, not left hanging");
        assert!(
            sent.elapsed() < Duration::from_secs(2),
            "{:?}",
            sent.elapsed()
        );
        assert!(
            buf.is_empty(),
            "no answer: {:?}",
            String::from_utf8_lossy(&buf)
        );
        // The websockets still work, and one closing frees a slot.
        ws1.send(Message::Ping(Bytes::from_static(b"x")))
            .await
            .unwrap();
        assert!(matches!(ws1.next().await, Some(Ok(Message::Pong(_)))));
        ws2.close(None).await.unwrap();
        while let Some(Ok(_)) = ws2.next().await {}
        let until = Instant::now() + PATIENCE;
        loop {
            let mut c = TcpStream::connect(http).await.unwrap();
            let head = b"GET /healthz HTTP/1.1\r\nHost: test\r\n\r\n";
            let mut first = [0u8; 12];
            if c.write_all(head).await.is_ok() && c.read_exact(&mut first).await.is_ok() {
                assert_eq!(&first, b"HTTP/1.1 200");
                break;
            }
            assert!(Instant::now() < until, "the slot never came back");
            tokio::time::sleep(POLL).await;
        }
    });
}

#[test]
fn at_the_cap_a_websocket_that_only_pings_makes_room_after_the_idle_timeout() {
    let s = TestServer::start(&["--max-connections", "2", "--idle-timeout-secs", "1"]);
    let http = s.http;
    rt().block_on(async {
        let url = format!("ws://{http}/");
        let (mut ws1, _) = tokio_tungstenite::connect_async(&url).await.unwrap();
        ws1.next().await.unwrap().unwrap(); // metadata
        let (mut ws2, _) = tokio_tungstenite::connect_async(&url).await.unwrap();
        ws2.next().await.unwrap().unwrap();
        // Both ping (their sockets are never quiet), neither sends an observation, for
        // longer than the idle timeout.
        let until = Instant::now() + Duration::from_millis(1500);
        while Instant::now() < until {
            for ws in [&mut ws1, &mut ws2] {
                ws.send(Message::Ping(Bytes::from_static(b"x")))
                    .await
                    .unwrap();
                assert!(matches!(ws.next().await, Some(Ok(Message::Pong(_)))));
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        // A new client gets a slot: the websocket that went longest without an
        // observation is closed for it.
        let mut c = TcpStream::connect(http).await.unwrap();
        c.write_all(b"GET /healthz HTTP/1.1\r\nHost: test\r\n\r\n")
            .await
            .unwrap();
        let mut first = [0u8; 12];
        tokio::time::timeout(PATIENCE, c.read_exact(&mut first))
            .await
            .expect("answered")
            .unwrap();
        assert_eq!(&first, b"HTTP/1.1 200");
        let closed = tokio::time::timeout(PATIENCE, async {
            loop {
                match ws1.next().await {
                    Some(Ok(Message::Pong(_) | Message::Ping(_))) => continue,
                    other => break other,
                }
            }
        })
        .await
        .expect("the oldest websocket is closed");
        assert!(
            !matches!(closed, Some(Ok(Message::Binary(_)))),
            "{closed:?}"
        );
        ws2.send(Message::Ping(Bytes::from_static(b"y")))
            .await
            .unwrap();
        assert!(
            matches!(ws2.next().await, Some(Ok(Message::Pong(_)))),
            "the other lives"
        );
    });
}

fn act(session: &str, euler_steps: Option<u32>) -> pb::ActRequest {
    let sampler = euler_steps.map(|n| pb::SamplerOverride {
        kind: Some(pb::sampler_override::Kind::EulerSteps(n)),
    });
    common::grpc_act(session, sampler)
}

#[test]
fn requests_streams_and_websockets_in_use_outlive_the_idle_timeout() {
    let idle = Duration::from_millis(300);
    let s = TestServer::start(&[
        "--idle-timeout-secs",
        "0.3",
        "--max-request-bytes",
        "1000000",
    ]);
    let grpc = format!("http://{}", s.grpc);
    // Slow gRPC calls (100 Euler steps), each on its own connection, queue on the one
    // model worker: the later ones wait several idle periods without a byte.
    let blockers = 32;
    let calls: Vec<_> = (0..blockers)
        .map(|i| {
            let grpc = grpc.clone();
            std::thread::spawn(move || {
                rt().block_on(async {
                    let mut c = PolicyServiceClient::connect(grpc).await.unwrap();
                    let started = Instant::now();
                    let r = c.act(act(&format!("slow-{i}"), Some(100))).await;
                    (r.map(|r| r.into_inner().chunk_index), started.elapsed())
                })
            })
        })
        .collect();
    let until = Instant::now() + PATIENCE;
    while s.engine.stats().inflight < blockers {
        assert!(Instant::now() < until, "the slow calls never queued");
        std::thread::sleep(POLL);
    }
    // An HTTP/1.1 Act behind them, on a kept-alive connection...
    let base = s.base();
    let http = std::thread::spawn(move || {
        let agent: ureq::Agent = ureq::Agent::config_builder().build().into();
        let mut r = agent
            .post(&format!("{base}/v1/sessions"))
            .send_empty()
            .unwrap();
        let body: serde_json::Value =
            serde_json::from_str(&r.body_mut().read_to_string().unwrap()).unwrap();
        let id = body["session_id"].as_str().unwrap();
        let obs = serde_json::json!({
            "images": {"base_0_rgb": {"height": 32, "width": 32, "data": base64_rgb()}},
            "state": [0.1],
            "prompt": "stack",
            "sampler": "euler-100",
        });
        let started = Instant::now();
        let status = agent
            .post(&format!("{base}/v1/sessions/{id}/act"))
            .header("content-type", "application/json")
            .send(obs.to_string())
            .unwrap()
            .status();
        (status, started.elapsed())
    });
    // ...and a websocket exchange: one frame, then a long wait for its actions; then a
    // control loop with pauses shorter than the idle timeout lives on past it; left
    // silent, it is closed.
    rt().block_on(async {
        let url = format!("ws://{}/", s.http);
        let (mut ws, _) = tokio_tungstenite::connect_async(&url).await.unwrap();
        ws.next().await.unwrap().unwrap(); // metadata
        let frame = libero_frame();
        let pause = idle / 3;
        for pause in [Duration::ZERO, pause, pause, pause, pause, pause] {
            tokio::time::sleep(pause).await;
            let sent = Instant::now();
            ws.send(Message::Binary(frame.clone().into()))
                .await
                .unwrap();
            match ws.next().await {
                Some(Ok(Message::Binary(_))) => {}
                other => panic!("expected actions, got {other:?}"),
            }
            if pause.is_zero() {
                let took = sent.elapsed();
                assert!(took > idle * 2, "needs a longer wait: {took:?}");
            }
        }
        let silent = Instant::now();
        let end = tokio::time::timeout(PATIENCE, async {
            loop {
                match ws.next().await {
                    Some(Ok(Message::Ping(_) | Message::Pong(_))) => continue,
                    other => return other,
                }
            }
        })
        .await
        .expect("a silent websocket is closed");
        assert!(!matches!(end, Some(Ok(Message::Binary(_)))), "{end:?}");
        assert!(silent.elapsed() >= idle / 2, "{:?}", silent.elapsed());
    });
    let (status, http_wait) = http.join().unwrap();
    assert_eq!(status, 200);
    assert!(http_wait > idle * 2, "needs a longer wait: {http_wait:?}");
    let mut longest = Duration::ZERO;
    for c in calls {
        let (r, took) = c.join().unwrap();
        assert_eq!(r.unwrap(), 0);
        longest = longest.max(took);
    }
    assert!(longest > idle * 2, "needs a longer wait: {longest:?}");

    rt().block_on(async {
        // A gRPC stream open across two idle periods without a byte.
        let mut c = PolicyServiceClient::connect(grpc.clone()).await.unwrap();
        let (tx, rx) = tokio::sync::mpsc::channel(1);
        let mut stream = c
            .stream_act(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
            .unwrap()
            .into_inner();
        tx.send(act("stream", None)).await.unwrap();
        assert_eq!(stream.message().await.unwrap().unwrap().chunk_index, 0);
        tokio::time::sleep(idle * 2).await;
        tx.send(act("stream", None)).await.unwrap();
        assert_eq!(stream.message().await.unwrap().unwrap().chunk_index, 1);
    });
}

fn base64_rgb() -> String {
    use base64::Engine as _;
    let img: Vec<u8> = (0..32 * 32 * 3).map(|i| (i % 253) as u8).collect();
    base64::engine::general_purpose::STANDARD.encode(img)
}

/// An openpi LIBERO observation frame (msgpack-numpy, 224 x 224 images).
fn libero_frame() -> Vec<u8> {
    use rmpv::Value;
    let nd = |dtype: &str, shape: &[u64], data: Vec<u8>| {
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (Value::Binary(b"data".to_vec()), Value::Binary(data)),
            (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(shape.iter().map(|&d| Value::from(d)).collect()),
            ),
        ])
    };
    let img: Vec<u8> = (0..224 * 224 * 3).map(|i| (i / 7) as u8).collect();
    let state: Vec<u8> = (0..8)
        .flat_map(|i| (i as f64 * 0.1).to_le_bytes())
        .collect();
    let obs = Value::Map(vec![
        (
            Value::from("observation/image"),
            nd("|u1", &[224, 224, 3], img.clone()),
        ),
        (
            Value::from("observation/wrist_image"),
            nd("|u1", &[224, 224, 3], img),
        ),
        (Value::from("observation/state"), nd("<f8", &[8], state)),
        (
            Value::from("prompt"),
            Value::from("put the bowl on the plate"),
        ),
    ]);
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, &obs).unwrap();
    out
}

#[test]
fn a_grpc_channel_closed_for_idleness_reconnects_on_its_next_call() {
    let idle = Duration::from_millis(200);
    let s = TestServer::start(&["--idle-timeout-secs", "0.2"]);
    rt().block_on(async {
        let mut c = PolicyServiceClient::connect(format!("http://{}", s.grpc))
            .await
            .unwrap();
        assert_eq!(
            c.act(act("idle", None))
                .await
                .unwrap()
                .into_inner()
                .chunk_index,
            0
        );
        // Idle well past the timeout: the server has closed the connection under it.
        tokio::time::sleep(idle * 4).await;
        let again = c.act(act("idle", None)).await;
        assert_eq!(again.unwrap().into_inner().chunk_index, 1);
    });
}

/// Reads until the server closes `stream`: what it sent (nothing for a reset or a
/// close without an answer). Panics if it is still open after `PATIENCE`.
async fn read_until_closed(stream: &mut TcpStream) -> String {
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    let until = tokio::time::Instant::now() + PATIENCE;
    loop {
        match tokio::time::timeout_at(until, stream.read(&mut buf)).await {
            Err(_) => panic!("still open: {:?}", String::from_utf8_lossy(&got)),
            Ok(Ok(0)) | Ok(Err(_)) => return String::from_utf8_lossy(&got).into_owned(),
            Ok(Ok(n)) => got.extend_from_slice(&buf[..n]),
        }
    }
}

/// A JSON Act head announcing `len` body bytes.
fn act_head(len: usize) -> String {
    format!(
        "POST /v1/sessions/s/act HTTP/1.1\r\nHost: test\r\nContent-Type: application/json\r\n\
         Content-Length: {len}\r\n\r\n"
    )
}

#[test]
fn stalled_request_bodies_make_room_at_the_cap_and_are_cut_at_the_body_read_timeout() {
    let timeout = Duration::from_millis(1500);
    let s = TestServer::start(&[
        "--max-connections",
        "4",
        "--body-read-timeout-secs",
        "1.5",
        "--idle-timeout-secs",
        "60",
        "--header-read-timeout-secs",
        "60",
    ]);
    let http = s.http;
    rt().block_on(async {
        // Four bodies begun and never finished fill the cap.
        let began = Instant::now();
        let mut stalled = Vec::new();
        for _ in 0..4 {
            let mut c = TcpStream::connect(http).await.unwrap();
            c.write_all(format!("{}{{\"images\"", act_head(1000)).as_bytes())
                .await
                .unwrap();
            stalled.push(c);
        }
        // They wait on their clients, not the server: a new client closes one for room.
        tokio::time::sleep(Duration::from_millis(200)).await;
        let mut fresh = TcpStream::connect(http).await.unwrap();
        assert_eq!(request(&mut fresh, "/healthz").await, "HTTP/1.1 200 OK");
        // The others are answered 408 at the timeout, and their connections closed.
        let mut answers = Vec::new();
        for c in &mut stalled {
            answers.push(read_until_closed(c).await);
        }
        let late = began.elapsed();
        assert_eq!(
            answers.iter().filter(|a| a.is_empty()).count(),
            1,
            "{answers:?}"
        );
        for a in answers.iter().filter(|a| !a.is_empty()) {
            assert!(a.starts_with("HTTP/1.1 408"), "{a}");
            assert!(a.contains("not received in full within 1.5s"), "{a}");
        }
        assert!(late >= timeout - Duration::from_millis(100), "{late:?}");
        // A body that arrives whole, slowly, inside the timeout is served (400: the
        // JSON is not an Act, but it was read).
        let mut slow = TcpStream::connect(http).await.unwrap();
        slow.write_all(act_head(8).as_bytes()).await.unwrap();
        for part in ["{\"im", "ages", "\":1}"] {
            tokio::time::sleep(Duration::from_millis(200)).await;
            slow.write_all(part.as_bytes()).await.unwrap();
        }
        assert_eq!(read_response(&mut slow).await, "HTTP/1.1 400 Bad Request");
        assert_eq!(request(&mut fresh, "/healthz").await, "HTTP/1.1 200 OK");
    });
}

#[test]
fn a_content_length_over_the_cap_is_refused_before_the_body_is_sent() {
    let s = TestServer::start(&[]);
    rt().block_on(async {
        let mut c = TcpStream::connect(s.http).await.unwrap();
        // 300 MiB announced; not a byte of it sent.
        c.write_all(act_head(300 << 20).as_bytes()).await.unwrap();
        let answer = read_until_closed(&mut c).await;
        assert!(answer.starts_with("HTTP/1.1 413"), "{answer}");
        assert!(
            answer.contains("314572800 bytes is over the 200000-byte limit"),
            "{answer}"
        );
    });
}

#[test]
fn a_client_sending_an_over_size_body_whole_still_reads_the_413() {
    // A client that does not wait for `100 continue` writes the whole body: far more
    // than the socket buffers hold, so a server that closed without reading it would
    // reset the connection under the client's writes, and the answer would be lost.
    let s = TestServer::start(&[]);
    rt().block_on(async {
        let len = 8 << 20;
        let mut c = TcpStream::connect(s.http).await.unwrap();
        c.write_all(act_head(len).as_bytes()).await.unwrap();
        let body = vec![b' '; len];
        let sent = tokio::time::timeout(PATIENCE, c.write_all(&body)).await;
        assert!(matches!(sent, Ok(Ok(()))), "writing the body: {sent:?}");
        let answer = read_until_closed(&mut c).await;
        assert!(answer.starts_with("HTTP/1.1 413"), "{answer}");
        assert!(answer.contains("connection: close"), "{answer}");
    });
}

type Chunks =
    tokio::sync::mpsc::Sender<Result<hyper::body::Frame<Bytes>, std::convert::Infallible>>;
type StreamedBody = http_body_util::StreamBody<
    tokio_stream::wrappers::ReceiverStream<
        Result<hyper::body::Frame<Bytes>, std::convert::Infallible>,
    >,
>;

/// An HTTP/2 (prior knowledge) connection whose request bodies are sent chunk by chunk.
async fn h2_streaming(addr: SocketAddr) -> hyper::client::conn::http2::SendRequest<StreamedBody> {
    let tcp = TcpStream::connect(addr).await.unwrap();
    let (send, conn) =
        hyper::client::conn::http2::handshake(TokioExecutor::new(), TokioIo::new(tcp))
            .await
            .unwrap();
    tokio::spawn(conn);
    send
}

fn streamed() -> (Chunks, StreamedBody) {
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let body = http_body_util::StreamBody::new(tokio_stream::wrappers::ReceiverStream::new(rx));
    (tx, body)
}

async fn send_chunk(tx: &Chunks, bytes: Vec<u8>) {
    let _ = tx
        .send(Ok(hyper::body::Frame::data(Bytes::from(bytes))))
        .await;
}

#[test]
fn one_http2_connection_buffers_no_more_than_the_request_cap_across_its_streams() {
    let s = TestServer::start(&["--max-request-bytes", "100000"]);
    let http = s.http;
    rt().block_on(async {
        let mut send = h2_streaming(http).await;
        // Two bodies of 90 kB each (under the cap alone), 60 kB of each sent and held.
        let mut held = Vec::new();
        let mut answers = Vec::new();
        for _ in 0..2 {
            let (tx, body) = streamed();
            let req = hyper::Request::post(format!("http://{http}/v1/sessions/h2/act"))
                .header("content-type", "application/json")
                .header("content-length", "90000")
                .body(body)
                .unwrap();
            send.ready().await.unwrap();
            answers.push(tokio::spawn(send.send_request(req)));
            send_chunk(&tx, vec![b' '; 60_000]).await;
            held.push(tx);
        }
        // Together they are over the cap: one is refused at once, not at the timeout.
        let (first, second) = (answers.remove(0), answers.remove(0));
        let refused = tokio::select! {
            r = first => r,
            r = second => r,
            _ = tokio::time::sleep(PATIENCE) => panic!("both bodies still buffered"),
        };
        let res = refused.unwrap().unwrap();
        assert_eq!(res.status(), 413);
        let body = res.into_body().collect().await.unwrap().to_bytes();
        let text = String::from_utf8_lossy(&body);
        assert!(text.contains("together exceed 100000 bytes"), "{text}");
        // The connection still serves.
        let (tx, body) = streamed();
        drop(tx);
        let req = hyper::Request::get(format!("http://{http}/healthz"))
            .body(body)
            .unwrap();
        send.ready().await.unwrap();
        assert_eq!(send.send_request(req).await.unwrap().status(), 200);
        drop(held);
    });
}

/// Opens a StreamAct on a raw HTTP/2 connection to `addr` whose request body is sent
/// chunk by chunk: the response's headers arrive at once, its trailers at the end.
async fn raw_stream_act(
    send: &mut hyper::client::conn::http2::SendRequest<StreamedBody>,
    addr: SocketAddr,
) -> (Chunks, hyper::Response<hyper::body::Incoming>) {
    let (tx, body) = streamed();
    let req = hyper::Request::post(format!("http://{addr}/vla.v1.PolicyService/StreamAct"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(body)
        .unwrap();
    send.ready().await.unwrap();
    let res = send.send_request(req).await.unwrap();
    assert_eq!(res.status(), 200);
    (tx, res)
}

/// The grpc-status a stream ended with (in its trailers), within `PATIENCE`.
async fn stream_status(res: hyper::Response<hyper::body::Incoming>) -> Option<String> {
    let body = tokio::time::timeout(PATIENCE, res.into_body().collect()).await;
    let body = body.expect("the stream ended").ok()?;
    let trailers = body.trailers()?;
    Some(trailers["grpc-status"].to_str().unwrap().to_string())
}

#[test]
fn grpc_streams_cut_a_stalled_message_and_yield_to_new_clients_between_messages() {
    let s = TestServer::start(&[
        "--max-connections",
        "2",
        "--body-read-timeout-secs",
        "0.5",
        "--idle-timeout-secs",
        "60",
    ]);
    let grpc = s.grpc;
    rt().block_on(async {
        // A message begun (its prefix says 100 bytes, 10 came) and never finished: the
        // stream ends DEADLINE_EXCEEDED.
        let mut send = h2_streaming(grpc).await;
        let (tx, res) = raw_stream_act(&mut send, grpc).await;
        let began = Instant::now();
        let mut partial = vec![0, 0, 0, 0, 100];
        partial.extend([0u8; 10]);
        send_chunk(&tx, partial).await;
        let code = (tonic::Code::DeadlineExceeded as i32).to_string();
        assert_eq!(stream_status(res).await.as_deref(), Some(code.as_str()));
        assert!(
            began.elapsed() >= Duration::from_millis(400),
            "{:?}",
            began.elapsed()
        );
        drop((tx, send));

        // Two connections, each with a stream open and no message in progress, fill the
        // cap. A robot may pause that long between messages, so neither is timed out;
        // but they wait on their clients, so a new client closes one to get in.
        let mut streams = Vec::new();
        for _ in 0..2 {
            let mut c = PolicyServiceClient::connect(format!("http://{grpc}"))
                .await
                .unwrap();
            let (tx, rx) = tokio::sync::mpsc::channel(1);
            let stream = c
                .stream_act(tokio_stream::wrappers::ReceiverStream::new(rx))
                .await
                .unwrap()
                .into_inner();
            streams.push((c, tx, stream));
        }
        tokio::time::sleep(Duration::from_millis(700)).await;
        assert!(grpc_serving(grpc).await, "a new gRPC client is served");
        let mut ended = 0;
        for (_, tx, stream) in &mut streams {
            // The one still open serves a message; the closed one fails.
            if tx.send(act("paused", None)).await.is_err() {
                ended += 1;
                continue;
            }
            match tokio::time::timeout(PATIENCE, stream.message()).await {
                Ok(Ok(Some(r))) => assert_eq!(r.chunk_index, 0),
                _ => ended += 1,
            }
        }
        assert_eq!(ended, 1, "one stream made room");
    });
}
