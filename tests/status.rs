//! The status page and its data end to end: `GET /` answers a browser with the page and an
//! openpi client with the websocket; `/v1/stats` has the documented fields, counts what
//! `/metrics` counts, and honours the API key. (The page drawn in a browser:
//! tests/browser.)

mod common;

use base64::Engine as _;
use common::openpi::{connect, get as field, infer, libero};
use common::{rt, TestServer};
use serde_json::{json, Value};
use std::io::{Read, Write};
use std::time::{Duration, Instant};

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .build()
        .into()
}

/// Status, content type and body of a GET with an optional `authorization` header.
fn get(url: &str, auth: Option<&str>) -> (u16, String, String) {
    let mut req = agent().get(url);
    if let Some(a) = auth {
        req = req.header("authorization", a);
    }
    let mut r = req.call().unwrap();
    let ctype = r
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap().to_string())
        .unwrap_or_default();
    (
        r.status().as_u16(),
        ctype,
        r.body_mut().read_to_string().unwrap(),
    )
}

fn stats(s: &TestServer, auth: Option<&str>) -> Value {
    let (status, ctype, body) = get(&format!("{}/v1/stats", s.base()), auth);
    assert_eq!(status, 200, "{body}");
    assert!(ctype.starts_with("application/json"), "{ctype}");
    serde_json::from_str(&body).unwrap()
}

/// Polls `/v1/stats` until `done` holds (the window counts only complete seconds).
fn stats_when(s: &TestServer, auth: Option<&str>, done: impl Fn(&Value) -> bool) -> Value {
    let until = Instant::now() + Duration::from_secs(20);
    loop {
        let v = stats(s, auth);
        if done(&v) {
            return v;
        }
        assert!(Instant::now() < until, "timed out; last stats: {v:#}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn act_body(seed: u8) -> String {
    let img: Vec<u8> = (0..32 * 32 * 3)
        .map(|i| (i as u8).wrapping_mul(seed))
        .collect();
    let data = base64::engine::general_purpose::STANDARD.encode(&img);
    json!({
        "images": {"base_0_rgb": {"height": 32, "width": 32, "data": data}},
        "state": [0.1, 0.2],
        "prompt": "pick up the cube",
    })
    .to_string()
}

fn post_act(s: &TestServer, session: &str, body: &str, auth: Option<&str>) -> u16 {
    let mut req = agent()
        .post(format!("{}/v1/sessions/{session}/act", s.base()))
        .header("content-type", "application/json");
    if let Some(a) = auth {
        req = req.header("authorization", a);
    }
    req.send(body).unwrap().status().as_u16()
}

/// The raw response head of `request` sent on a fresh connection.
fn raw(s: &TestServer, request: &str) -> String {
    let mut c = std::net::TcpStream::connect(s.http).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    c.write_all(request.as_bytes()).unwrap();
    let mut buf = vec![0; 4096];
    let n = c.read(&mut buf).unwrap();
    String::from_utf8_lossy(&buf[..n]).to_string()
}

/// `name{labels} value` from the Prometheus text.
fn metric(text: &str, series: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(series)?.strip_prefix(' ')?.parse().ok())
        .unwrap_or_else(|| panic!("{series} not in /metrics"))
}

#[test]
fn root_is_the_page_for_a_browser_and_the_openpi_websocket_for_its_clients() {
    let s = TestServer::start(&["--max-request-bytes", "1000000"]);
    let (status, ctype, page) = get(&format!("{}/", s.base()), None);
    assert_eq!(status, 200);
    assert_eq!(ctype, "text/html; charset=utf-8");
    assert!(page.starts_with("<!doctype html>") && page.contains("v1/stats"));
    // One self-contained file: nothing is loaded from elsewhere.
    for external in ["<link", "src=", "@import", "url("] {
        assert!(
            !page.contains(external),
            "the page loads something: {external}"
        );
    }
    let (status, ctype, same) = get(&format!("{}/status", s.base()), None);
    assert_eq!((status, ctype.as_str()), (200, "text/html; charset=utf-8"));
    assert_eq!(same, page);
    let head = raw(&s, "GET / HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n");
    assert!(
        head.contains("content-security-policy: default-src 'none'"),
        "{head}"
    );

    // A websocket handshake done wrong is refused as it always was, never given the page.
    let refused = raw(
        &s,
        "GET / HTTP/1.1\r\nHost: x\r\nConnection: upgrade\r\nUpgrade: websocket\r\nSec-WebSocket-Version: 13\r\n\r\n",
    );
    assert!(refused.starts_with("HTTP/1.1 400"), "{refused}");
    assert!(refused.contains("application/json") && !refused.contains("<html"));

    // The same path still speaks openpi's protocol.
    rt().block_on(async {
        let mut ws = connect(&s, None).await.unwrap();
        let meta = common::openpi::binary(&mut ws).await;
        assert_eq!(field(&meta, "model").as_str(), Some("tiny"));
        let reply = infer(&mut ws, &libero(2)).await;
        assert!(field(&reply, "actions").is_map());
        ws.close(None).await.unwrap();
    });
}

#[test]
fn stats_have_the_documented_fields_and_count_what_metrics_count() {
    let s = TestServer::start(&["--max-request-bytes", "1000000"]);
    for seed in 1..=3 {
        assert_eq!(post_act(&s, "cam-robot", &act_body(seed), None), 200);
    }
    assert_eq!(post_act(&s, "cam-robot", "{\"images\": 5}", None), 400);
    let runtime = rt();
    let mut ws = runtime.block_on(async {
        let mut ws = connect(&s, None).await.unwrap();
        common::openpi::binary(&mut ws).await;
        for seed in 1..=2 {
            infer(&mut ws, &libero(seed)).await;
        }
        ws
    });

    // Once the last Act's second is over, the window holds all five.
    let v = stats_when(&s, None, |v| v["window"]["acts"] == 5);
    assert_eq!(v["model"]["name"], "tiny");
    assert_eq!(
        v["model"]["cameras"],
        json!(["base_0_rgb", "left_wrist_0_rgb"])
    );
    assert_eq!(v["model"]["action_horizon"], 10);
    assert!(v["model"]["weights"]
        .as_str()
        .unwrap()
        .starts_with("seeded"));
    assert_eq!(
        (&v["model"]["device"], &v["model"]["dtype"]),
        (&json!("cpu"), &json!("f32"))
    );
    assert_eq!(v["sampler"], json!({"kind": "two_step"}));
    assert_eq!(v["reuse"]["rho"], 0.4);
    assert_eq!(v["reuse"]["refresh_every"], 2);
    assert_eq!(v["accepting"], true);
    assert!(v["uptime_secs"].as_f64().unwrap() >= 1.0);
    assert_eq!(v["engine"]["queue_capacity"], 64);
    assert_eq!(v["engine"]["queue_depth"], 0);
    assert_eq!(v["engine"]["inflight"], 0);

    let w = &v["window"];
    assert_eq!(w["span_secs"], 60);
    let covered = w["covered_secs"].as_u64().unwrap();
    assert!((1..=60).contains(&covered));
    let fps = &w["fps"];
    let per_sec = |n: f64| (n / covered as f64 * 1e3).round() / 1e3;
    assert_eq!(fps["total"].as_f64(), Some(per_sec(5.0)));
    assert_eq!(fps["http"].as_f64(), Some(per_sec(3.0)));
    assert_eq!(fps["ws"].as_f64(), Some(per_sec(2.0)));
    assert_eq!(fps["grpc"].as_f64(), Some(0.0));
    assert_eq!(w["requests"]["ok"], 5);
    assert_eq!(w["requests"]["invalid"], 1);
    for stage in ["queue", "decode", "vit", "llm", "action", "total"] {
        let st = &w["stages_ms"][stage];
        let (p50, p99, max) = (
            st["p50"].as_f64().unwrap(),
            st["p99"].as_f64().unwrap(),
            st["max"].as_f64().unwrap(),
        );
        assert!(p50 <= p99 && p99 <= max, "{stage}: {st}");
        assert!(st["mean"].as_f64().unwrap() <= max);
        let series = &w["series"]["stages_ms"][stage];
        assert_eq!(series["p50"].as_array().unwrap().len() as u64, covered);
        assert_eq!(series["p99"].as_array().unwrap().len() as u64, covered);
    }
    assert!(w["stages_ms"]["total"]["p50"].as_f64().unwrap() > 0.0);
    let fps_series = &w["series"]["fps"];
    let summed = |k: &str| -> u64 {
        fps_series[k]
            .as_array()
            .unwrap()
            .iter()
            .map(|n| n.as_u64().unwrap())
            .sum()
    };
    assert_eq!((summed("total"), summed("http"), summed("ws")), (5, 3, 2));
    let errors: u64 = w["series"]["errors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n.as_u64().unwrap())
        .sum();
    assert_eq!(errors, 1);
    // Two sessions, each full then reuse: 3 + 2 chunks, 2 of them reuse chunks (the
    // third HTTP chunk refreshes).
    assert_eq!(w["reuse"]["chunks"], 5);
    assert_eq!(w["reuse"]["reuse_chunks"], 2);
    assert_eq!(w["reuse"]["reuse_share"], 0.4);
    let share = w["reuse"]["tokens_recomputed_share"].as_f64().unwrap();
    assert!(share > 0.4 && share < 1.0, "{share}");
    assert_eq!(w["reuse"]["prefix_tokens_recomputed_share"], 1.0);
    assert_eq!(
        w["series"]["reuse_share"].as_array().unwrap().len() as u64,
        covered
    );

    // The totals are /metrics' counters.
    let text = get(&format!("{}/metrics", s.base()), None).2;
    for transport in ["grpc", "http", "ws", "lerobot"] {
        for outcome in ["ok", "invalid", "unauthenticated", "overloaded", "error"] {
            let series =
                format!("vla_requests_total{{transport=\"{transport}\",outcome=\"{outcome}\"}}");
            assert_eq!(
                v["totals"]["requests"][transport][outcome].as_f64(),
                Some(metric(&text, &series)),
                "{series}"
            );
        }
    }
    assert_eq!(v["totals"]["requests"]["http"]["ok"], 3);
    assert_eq!(v["totals"]["requests"]["http"]["invalid"], 1);
    assert_eq!(v["totals"]["requests"]["ws"]["ok"], 2);
    let chunks = |kind: &str| -> f64 {
        text.lines()
            .filter(|l| l.starts_with(&format!("vla_chunks_total{{kind=\"{kind}\"")))
            .map(|l| l.rsplit(' ').next().unwrap().parse::<f64>().unwrap())
            .sum()
    };
    assert_eq!(v["totals"]["chunks"]["full"].as_f64(), Some(chunks("full")));
    assert_eq!(
        v["totals"]["chunks"]["reuse"].as_f64(),
        Some(chunks("reuse"))
    );
    assert_eq!(chunks("full") + chunks("reuse"), 5.0);

    // Sessions: no ids without an API key; each row its transport, chunks and cache.
    let ss = &v["sessions"];
    assert_eq!(
        (ss["active"].as_u64(), ss["listed"].as_u64()),
        (Some(2), Some(2))
    );
    assert_eq!(ss["ids_shown"], false);
    assert_eq!(ss["max"], 1024);
    assert_eq!(ss["ttl_secs"], 300);
    assert_eq!(ss["max_cache_bytes"], 2u64 << 30);
    assert_eq!(ss["evicted"], json!({"ttl": 0, "capacity": 0, "closed": 0}));
    let rows = ss["list"].as_array().unwrap();
    assert!(rows.iter().all(|r| r.get("id").is_none()), "{rows:?}");
    assert!(!v.to_string().contains("cam-robot"), "an id leaked: {v}");
    let row = |t: &str| rows.iter().find(|r| r["transport"] == t).unwrap();
    let (http, wsr) = (row("http"), row("ws"));
    assert_eq!(
        (http["chunks"].as_u64(), http["connected"].as_bool()),
        (Some(3), Some(false))
    );
    assert_eq!(
        (wsr["chunks"].as_u64(), wsr["connected"].as_bool()),
        (Some(2), Some(true))
    );
    let cache: u64 = rows
        .iter()
        .map(|r| r["cache_bytes"].as_u64().unwrap())
        .sum();
    assert!(http["cache_bytes"].as_u64().unwrap() > 0);
    assert_eq!(Some(cache), ss["cache_bytes"].as_u64());
    assert_ne!(http["serial"], wsr["serial"]);
    assert!(http["age_secs"].as_f64().unwrap() >= http["idle_secs"].as_f64().unwrap());
    // The websocket's row goes with its connection, counted as closed.
    runtime.block_on(async { ws.close(None).await.unwrap() });
    let v = stats_when(&s, None, |v| v["sessions"]["active"] == 1);
    assert_eq!(v["sessions"]["evicted"]["closed"], 1);
    assert_eq!(v["sessions"]["list"][0]["transport"], "http");
}

#[test]
fn stats_need_the_api_key_and_then_name_the_sessions() {
    let s = TestServer::start(&["--api-key", "k3y"]);
    let url = format!("{}/v1/stats", s.base());
    for auth in [None, Some("Bearer nope"), Some("Api-Key k3y")] {
        let (status, ctype, body) = get(&url, auth);
        assert_eq!(status, 401, "{auth:?}");
        assert!(ctype.starts_with("application/json"));
        let err: Value = serde_json::from_str(&body).unwrap();
        assert!(err["error"].is_string());
    }
    // The page holds no data: it opens without the key and asks for it.
    for path in ["/", "/status"] {
        let (status, ctype, _) = get(&format!("{}{path}", s.base()), None);
        assert_eq!((status, ctype.as_str()), (200, "text/html; charset=utf-8"));
    }
    let key = Some("Bearer k3y");
    assert_eq!(post_act(&s, "cam-robot", &act_body(1), None), 401);
    assert_eq!(post_act(&s, "cam-robot", &act_body(1), key), 200);
    let v = stats(&s, key);
    assert_eq!(v["sessions"]["ids_shown"], true);
    let row = &v["sessions"]["list"][0];
    assert_eq!(
        (row["id"].as_str(), row["chunks"].as_u64()),
        (Some("cam-robot"), Some(1))
    );
    assert_eq!(v["totals"]["requests"]["http"]["unauthenticated"], 1);
}

/// The session rows, as `(label, chunks)` in the order listed.
fn labelled(v: &Value) -> Vec<(String, u64)> {
    v["sessions"]["list"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            (
                r["label"].as_str().unwrap().to_string(),
                r["chunks"].as_u64().unwrap(),
            )
        })
        .collect()
}

#[test]
fn sessions_keep_anonymous_labels_in_opening_order_while_they_live() {
    let s = TestServer::start(&["--max-request-bytes", "1000000"]);
    // Three robots, seen in this order; each a different number of chunks.
    for (id, acts) in [("robot-a", 1), ("robot-b", 2), ("robot-c", 3)] {
        for seed in 0..acts {
            assert_eq!(post_act(&s, id, &act_body(seed + 1), None), 200);
        }
    }
    let v = stats(&s, None);
    let first = labelled(&v);
    assert_eq!(
        first,
        [
            ("session 1".to_string(), 1),
            ("session 2".to_string(), 2),
            ("session 3".to_string(), 3)
        ]
    );
    // A row holds its display fields and nothing of the id: no id, hash or prefix of it.
    for row in v["sessions"]["list"].as_array().unwrap() {
        let mut keys: Vec<&str> = row
            .as_object()
            .unwrap()
            .keys()
            .map(|k| k.as_str())
            .collect();
        keys.sort_unstable();
        assert_eq!(
            keys,
            [
                "age_secs",
                "cache_bytes",
                "chunks",
                "connected",
                "idle_secs",
                "label",
                "serial",
                "transport"
            ]
        );
    }
    assert!(!v.to_string().contains("robot-"), "an id leaked: {v}");

    // The oldest becomes the most recently used: its label and its place stay.
    for seed in 0..3 {
        assert_eq!(post_act(&s, "robot-a", &act_body(seed + 4), None), 200);
    }
    let again = labelled(&stats(&s, None));
    assert_eq!(again[0], ("session 1".to_string(), 4));
    assert_eq!(again[1..], first[1..]);

    // A session closed and opened again under the same id is a new session, with a new
    // label; the others keep theirs, and no two rows share one.
    let closed = agent()
        .delete(format!("{}/v1/sessions/robot-b", s.base()))
        .call()
        .unwrap()
        .status()
        .as_u16();
    assert!((200..300).contains(&closed), "closing: {closed}");
    assert_eq!(post_act(&s, "robot-b", &act_body(9), None), 200);
    let after = labelled(&stats(&s, None));
    let labels: Vec<&str> = after.iter().map(|(l, _)| l.as_str()).collect();
    assert_eq!(labels, ["session 1", "session 3", "session 4"]);
    assert_eq!(after[2].1, 1, "the reopened session starts over");
}
