//! The HTTP API end to end: a server on an ephemeral loopback port, the `tiny` model.

mod common;

use base64::Engine as _;
use common::{agent, post_text, TestServer};
use serde_json::{json, Value};

fn start(extra: &[&str]) -> TestServer {
    TestServer::start(extra)
}

fn post(url: &str, body: &str) -> (u16, Value) {
    let (status, text) = post_text(url, body);
    (
        status,
        serde_json::from_str(&text).unwrap_or(Value::String(text)),
    )
}

/// Status of a POST whose body is over the size cap. The server answers 413 and closes
/// before reading everything, so the body is written from another thread that may see a
/// broken pipe, while this one reads the status.
fn status_of_oversized_post(base: &str, path: &str, len: usize) -> u16 {
    use std::io::{Read, Write};
    let mut stream = std::net::TcpStream::connect(base.trim_start_matches("http://")).unwrap();
    stream
        .set_read_timeout(Some(std::time::Duration::from_secs(20)))
        .unwrap();
    let mut writer = stream.try_clone().unwrap();
    let head = format!("POST {path} HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\nContent-Length: {len}\r\n\r\n");
    let sending = std::thread::spawn(move || {
        let _ = writer
            .write_all(head.as_bytes())
            .and_then(|_| writer.write_all(&vec![b' '; len]));
    });
    let mut reply = [0u8; 64];
    let n = stream.read(&mut reply).unwrap();
    let _ = sending.join();
    let line = String::from_utf8_lossy(&reply[..n]).to_string();
    line.split(' ')
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or_else(|| panic!("no status in {line:?}"))
}

fn get(url: &str) -> (u16, String) {
    let mut r = agent().get(url).call().unwrap();
    (r.status().as_u16(), r.body_mut().read_to_string().unwrap())
}

fn observation(seed: u8) -> Value {
    let img: Vec<u8> = (0..32 * 32 * 3)
        .map(|i| (i as u8).wrapping_mul(seed))
        .collect();
    let data = base64::engine::general_purpose::STANDARD.encode(&img);
    json!({
        "images": {
            "base_0_rgb": {"height": 32, "width": 32, "data": data},
            "left_wrist_0_rgb": {"height": 32, "width": 32, "encoding": "rgb8", "data": data},
        },
        "state": [0.1, 0.2, 0.3],
        "prompt": "pick up the cube",
        "seed": 7,
    })
}

/// `--dtype bf16` serves (on the CPU through candle's ops), says so in the metadata, and
/// its chunks follow the f32 server's within bf16's rounding.
#[test]
fn a_bf16_server_says_so_and_follows_f32() {
    let chunk = |extra: &[&str]| -> (Value, Vec<f64>) {
        let s = start(extra);
        let (_, meta) = get(&format!("{}/v1/metadata", s.base()));
        let meta: Value = serde_json::from_str(&meta).unwrap();
        let (status, opened) = post(&format!("{}/v1/sessions", s.base()), "");
        assert_eq!(status, 201);
        let id = opened["session_id"].as_str().unwrap();
        let act = format!("{}/v1/sessions/{id}/act", s.base());
        let (status, out) = post(&act, &observation(3).to_string());
        assert_eq!(status, 200, "{out}");
        let actions = out["actions"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|row| row.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))
            .collect();
        (meta, actions)
    };
    let (meta32, a32) = chunk(&[]);
    let (meta16, a16) = chunk(&["--dtype", "bf16"]);
    assert_eq!(meta32["model"]["dtype"], "f32");
    assert_eq!(meta16["model"]["dtype"], "bf16");
    assert_eq!(meta16["model"]["device"], "cpu");
    let scale = a32.iter().fold(0f64, |m, v| m.max(v.abs()));
    let gap = a32
        .iter()
        .zip(&a16)
        .fold(0f64, |m, (x, y)| m.max((x - y).abs()));
    // The bound tests/half_precision.rs explains.
    assert!(
        gap > 0.0 && gap <= 3e-2 * scale,
        "gap {gap} of scale {scale}"
    );
}

/// A LeRobot policy directory served as it is: its cameras, robot-unit state and actions.
#[test]
fn a_lerobot_directory_serves_in_robot_units() {
    let root = env!("CARGO_MANIFEST_DIR");
    let model = format!("{root}/tests/fixtures/lerobot/pi0");
    let tokenizer = format!("{root}/tests/fixtures/lerobot/tokenizer.json");
    let s = start(&["--model", &model, "--tokenizer", &tokenizer]);
    let (_, meta) = get(&format!("{}/v1/metadata", s.base()));
    let meta: Value = serde_json::from_str(&meta).unwrap();
    let m = &meta["model"];
    assert_eq!(
        m["cameras"],
        json!(["observation.images.top", "observation.images.wrist"])
    );
    assert_eq!(
        (m["state_dim"].as_u64(), m["action_dim"].as_u64()),
        (Some(6), Some(7))
    );
    assert_eq!(m["action_steps"], 5);

    let mut obs = observation(3);
    let images = obs["images"].as_object_mut().unwrap();
    let img = images.remove("base_0_rgb").unwrap();
    images.clear();
    images.insert("top".into(), img.clone());
    images.insert("observation.images.wrist".into(), img);
    obs["state"] = json!([0.5, -0.2, 1.0, 0.0, 2.0, -1.0]);
    let act = format!("{}/v1/sessions/robot/act", s.base());
    let (status, out) = post(&act, &obs.to_string());
    assert_eq!(status, 200, "{out}");
    assert_eq!(out["actions"].as_array().unwrap().len(), 10);
    assert_eq!(out["actions"][0].as_array().unwrap().len(), 7);

    obs["state"] = json!([0.5, -0.2, 1.0]);
    let (status, err) = post(&act, &obs.to_string());
    assert_eq!(status, 400);
    assert!(err.to_string().contains("observation.state has 6"), "{err}");
}

#[test]
fn health_metadata_and_session_lifecycle() {
    let s = start(&[]);
    assert_eq!(get(&format!("{}/healthz", s.base())), (200, "OK\n".into()));
    assert_eq!(get(&format!("{}/readyz", s.base())).0, 200);
    let (status, meta) = get(&format!("{}/v1/metadata", s.base()));
    assert_eq!(status, 200);
    let meta: Value = serde_json::from_str(&meta).unwrap();
    assert_eq!(meta["model"]["name"], "tiny");
    assert_eq!(meta["model"]["action_horizon"], 10);
    assert_eq!(meta["reuse"]["rho"], 0.4);
    assert_eq!(meta["model"]["two_step_mid_time"], 0.3);

    let (status, opened) = post(&format!("{}/v1/sessions", s.base()), "");
    assert_eq!(status, 201);
    let id = opened["session_id"].as_str().unwrap().to_string();
    let act = format!("{}/v1/sessions/{id}/act", s.base());
    let (status, first) = post(&act, &observation(3).to_string());
    assert_eq!(status, 200, "{first}");
    assert_eq!(first["reuse"]["kind"], "full");
    assert_eq!(first["actions"].as_array().unwrap().len(), 10);
    assert_eq!(first["actions"][0].as_array().unwrap().len(), 8);
    let (_, second) = post(&act, &observation(3).to_string());
    assert_eq!(
        (
            second["reuse"]["kind"].as_str(),
            second["chunk_index"].as_u64()
        ),
        (Some("reuse"), Some(1))
    );
    assert!(second["timings_ms"]["total"].as_f64().unwrap() > 0.0);
    assert_eq!(second["batch"]["size"], 1, "one client: its Act ran alone");
    assert!(second["batch"]["wait_ms"].as_f64().unwrap() < 1000.0);
    let mut no_reuse = observation(3);
    no_reuse["reuse"] = json!(false);
    let (_, third) = post(&act, &no_reuse.to_string());
    assert_eq!(third["reuse"]["kind"], "full", "reuse off for this request");

    // Another session fed the same frames starts with its own full chunk.
    let (_, other) = post(
        &format!("{}/v1/sessions/other/act", s.base()),
        &observation(3).to_string(),
    );
    assert_eq!(other["reuse"]["kind"], "full");
    assert_eq!(other["actions"], first["actions"], "same frames and seed");

    let del = |id: &str| {
        agent()
            .delete(&format!("{}/v1/sessions/{id}", s.base()))
            .call()
            .unwrap()
            .status()
            .as_u16()
    };
    assert_eq!(del(&id), 204);
    assert_eq!(del(&id), 404);
    assert_eq!(s.engine.stats().store.sessions, 1);
}

#[test]
fn prefix_reuse_is_switched_per_request_and_reported() {
    let s = start(&[]);
    let (_, meta) = get(&format!("{}/v1/metadata", s.base()));
    let meta: Value = serde_json::from_str(&meta).unwrap();
    assert_eq!(meta["reuse"]["llm_reuse"], false);
    // Off by default, yet a request that turns prefix reuse on gets the drift rule.
    assert_eq!(
        meta["reuse"]["drift"],
        json!({"metric": "changed-fraction", "threshold": 0.8, "applies_to": "prefix_reuse"})
    );
    let act = format!("{}/v1/sessions/llm/act", s.base());
    let mut o = observation(3);
    o["llm_reuse"] = json!(true);
    let (status, first) = post(&act, &o.to_string());
    assert_eq!(status, 200, "{first}");
    assert_eq!(first["reuse"]["full_reason"], "cold");
    let total = first["reuse"]["prefix_tokens_total"].as_u64().unwrap();
    assert_eq!(first["reuse"]["prefix_tokens_recomputed"], total);
    let (_, second) = post(&act, &o.to_string());
    assert_eq!(second["reuse"]["kind"], "reuse");
    assert!(second["reuse"].get("full_reason").is_none());
    let lang = total - 128;
    assert_eq!(second["reuse"]["prefix_tokens_recomputed"], 52 + lang);
    let (_, third) = post(&act, &o.to_string());
    assert_eq!(third["reuse"]["full_reason"], "periodic");
    // Without the override the server's default (off) applies: a reuse chunk whose
    // prefix runs whole.
    let (_, fourth) = post(&act, &observation(3).to_string());
    assert_eq!(fourth["reuse"]["kind"], "reuse");
    assert_eq!(fourth["reuse"]["prefix_tokens_recomputed"], total);
    let (_, fifth) = post(&act, &o.to_string());
    assert_eq!(fifth["reuse"]["full_reason"], "periodic");
    // A scene cut on a prefix-reuse chunk: the default drift rule runs it in full.
    let mut cut = observation(90);
    cut["llm_reuse"] = json!(true);
    let (_, sixth) = post(&act, &cut.to_string());
    assert_eq!(sixth["reuse"]["full_reason"], "drift", "{sixth}");
    assert!(
        sixth["reuse"]["drift"]["changed_fraction"]
            .as_f64()
            .unwrap()
            > 0.8
    );
    o["llm_reuse"] = json!("yes");
    let (status, err) = post(&act, &o.to_string());
    assert_eq!(status, 400, "{err}");
}

#[test]
fn bad_requests_name_the_field_and_the_server_keeps_serving() {
    let s = start(&[]);
    let act = format!("{}/v1/sessions/a/act", s.base());
    let check = |body: &str, status: u16, needle: &str| {
        let (got, reply) = post(&act, body);
        assert_eq!(got, status, "{body}: {reply}");
        assert!(
            reply["error"].as_str().unwrap_or_default().contains(needle),
            "{needle} not in {reply}"
        );
    };
    check("{not json", 400, "invalid body");
    check(r#"{"images": {}}"#, 400, "invalid images");
    let mut o = observation(3);
    o["images"]["base_0_rgb"]["data"] = json!("***");
    check(&o.to_string(), 400, "images.base_0_rgb.data");
    let mut o = observation(3);
    o["images"]["base_0_rgb"]["height"] = json!(31);
    check(&o.to_string(), 400, "images.base_0_rgb");
    let mut o = observation(3);
    o["images"]["top"] = o["images"]["base_0_rgb"].clone();
    check(&o.to_string(), 400, "images.top");
    let mut o = observation(3);
    o["state"] = json!(vec![0.0; 9]);
    check(&o.to_string(), 400, "invalid state");
    let mut o = observation(3);
    o["reuse"] = json!("sometimes");
    check(&o.to_string(), 400, "invalid reuse");
    let mut o = observation(3);
    o["reuse"] = json!(0.0);
    check(&o.to_string(), 400, "invalid reuse.rho");
    let mut o = observation(3);
    o["sampler"] = json!("rk4");
    check(&o.to_string(), 400, "invalid sampler");
    let mut o = observation(3);
    o["images"]["base_0_rgb"]["encoding"] = json!("jpeg");
    check(&o.to_string(), 400, "cannot decode JPEG");
    let mut o = observation(3);
    o["images"]["base_0_rgb"]["encoding"] = json!("webp");
    check(&o.to_string(), 400, "images.base_0_rgb.encoding");
    assert_eq!(
        status_of_oversized_post(&s.base(), "/v1/sessions/a/act", 300_000),
        413
    );
    // Still serving.
    let (status, ok) = post(&act, &observation(3).to_string());
    assert_eq!(status, 200, "{ok}");
    let mut o = observation(3);
    o["sampler"] = json!("euler-4");
    assert_eq!(post(&act, &o.to_string()).0, 200);
}

/// The value of the first exposition line that starts with `prefix`.
fn sample(text: &str, prefix: &str) -> Option<f64> {
    text.lines()
        .find(|l| l.starts_with(prefix))?
        .rsplit(' ')
        .next()?
        .parse()
        .ok()
}

#[test]
fn metrics_expose_every_series_and_counts_grow() {
    let s = start(&[]);
    let act = format!("{}/v1/sessions/metrics-a/act", s.base());
    for _ in 0..2 {
        assert_eq!(post(&act, &observation(3).to_string()).0, 200);
    }
    assert_eq!(post(&act, "{").0, 400);
    let (status, text) = get(&format!("{}/metrics", s.base()));
    assert_eq!(status, 200);
    for name in [
        "vla_stage_duration_seconds_bucket{stage=\"queue\"",
        "vla_stage_duration_seconds_bucket{stage=\"decode\"",
        "vla_stage_duration_seconds_bucket{stage=\"vit\"",
        "vla_stage_duration_seconds_bucket{stage=\"llm\"",
        "vla_stage_duration_seconds_bucket{stage=\"action\"",
        "vla_stage_duration_seconds_bucket{stage=\"total\"",
        "vla_requests_total{transport=\"http\",outcome=\"ok\"}",
        "vla_requests_total{transport=\"http\",outcome=\"invalid\"}",
        "vla_chunks_total{kind=\"full\",reason=\"cold\"}",
        "vla_chunks_total{kind=\"full\",reason=\"drift\"}",
        "vla_chunks_total{kind=\"reuse\",reason=\"none\"}",
        "vla_sessions_evicted_total{reason=\"ttl\"}",
        "vla_sessions_active",
        "vla_session_cache_bytes",
        "vla_inflight_requests",
        "vla_queue_depth",
        "vla_tokens_recomputed_ratio_bucket",
        "vla_model_info{model=\"tiny\",variant=\"pi0\",sampler=\"two-step\"}",
    ] {
        assert!(text.contains(name), "{name} missing from /metrics:\n{text}");
    }
    assert!(!text.contains("metrics-a"), "no session id in any label");
    // The registry is this server's own, so the counts are exactly this test's traffic:
    // two served Acts (a full chunk, then a reuse chunk at refresh 2) and one refusal.
    let value = |t: &str, series: &str| {
        sample(t, series).unwrap_or_else(|| panic!("no {series} in /metrics:\n{t}"))
    };
    let ok = "vla_requests_total{transport=\"http\",outcome=\"ok\"}";
    assert_eq!(value(&text, ok), 2.0);
    assert_eq!(
        value(
            &text,
            "vla_requests_total{transport=\"http\",outcome=\"invalid\"}"
        ),
        1.0
    );
    assert_eq!(
        value(
            &text,
            "vla_requests_total{transport=\"grpc\",outcome=\"ok\"}"
        ),
        0.0
    );
    assert_eq!(
        value(&text, "vla_chunks_total{kind=\"full\",reason=\"cold\"}"),
        1.0
    );
    assert_eq!(
        value(&text, "vla_chunks_total{kind=\"reuse\",reason=\"none\"}"),
        1.0
    );
    assert_eq!(
        value(&text, "vla_stage_duration_seconds_count{stage=\"total\"}"),
        2.0
    );
    assert_eq!(post(&act, &observation(3).to_string()).0, 200);
    let (_, after) = get(&format!("{}/metrics", s.base()));
    assert_eq!(value(&after, ok), 3.0);
    assert_eq!(
        value(
            &after,
            "vla_chunks_total{kind=\"full\",reason=\"periodic\"}"
        ),
        1.0
    );
    assert_eq!(value(&after, "vla_sessions_active"), 1.0);
}

#[test]
fn an_api_key_guards_the_api_but_not_health_or_metrics() {
    let s = start(&["--api-key", "s3cret"]);
    let with = |key: Option<&str>| {
        let mut req = agent().get(&format!("{}/v1/metadata", s.base()));
        if let Some(k) = key {
            req = req.header("authorization", k);
        }
        req.call().unwrap().status().as_u16()
    };
    assert_eq!(with(None), 401);
    assert_eq!(with(Some("Bearer wrong")), 401);
    assert_eq!(with(Some("Bearer s3cre")), 401);
    assert_eq!(with(Some("s3cret")), 401);
    assert_eq!(with(Some("Bearer s3cret")), 200);
    let (status, reply) = post(
        &format!("{}/v1/sessions/k/act", s.base()),
        &observation(3).to_string(),
    );
    assert_eq!(status, 401);
    assert!(reply["error"].as_str().unwrap().contains("API key"));
    let mut r = agent()
        .post(&format!("{}/v1/sessions/k/act", s.base()))
        .header("content-type", "application/json")
        .header("authorization", "Bearer s3cret")
        .send(&observation(3).to_string())
        .unwrap();
    assert_eq!(
        r.status().as_u16(),
        200,
        "{}",
        r.body_mut().read_to_string().unwrap()
    );
    assert_eq!(get(&format!("{}/healthz", s.base())).0, 200);
    assert_eq!(get(&format!("{}/readyz", s.base())).0, 200);
    let (status, text) = get(&format!("{}/metrics", s.base()));
    assert_eq!(status, 200);
    assert!(text.contains("outcome=\"unauthenticated\""));
}

fn encoded(format: image::ImageFormat, w: u32, h: u32) -> String {
    let img =
        image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 5) as u8, (y * 3) as u8, 128]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, format).unwrap();
    base64::engine::general_purpose::STANDARD.encode(out.into_inner())
}

#[test]
fn png_and_jpeg_images_are_decoded() {
    let s = start(&[]);
    let act = format!("{}/v1/sessions/codec/act", s.base());
    let body = json!({
        "images": {
            "base_0_rgb": {"encoding": "png", "data": encoded(image::ImageFormat::Png, 40, 30)},
            "left_wrist_0_rgb": {"encoding": "jpeg", "height": 24, "width": 32, "data": encoded(image::ImageFormat::Jpeg, 32, 24)},
        },
        "state": [0.0],
        "prompt": "go",
    });
    let (status, reply) = post(&act, &body.to_string());
    assert_eq!(status, 200, "{reply}");
    assert_eq!(reply["reuse"]["tokens_total"], 128);
    let mut wrong = body.clone();
    wrong["images"]["left_wrist_0_rgb"]["height"] = json!(25);
    let (status, reply) = post(&act, &wrong.to_string());
    assert_eq!(status, 400);
    assert!(
        reply["error"]
            .as_str()
            .unwrap()
            .contains("images.left_wrist_0_rgb.height"),
        "{reply}"
    );
}

#[test]
fn bodies_must_be_json_or_msgpack_so_web_pages_cannot_post_them() {
    let s = start(&[]);
    let act = format!("{}/v1/sessions/ct/act", s.base());
    let body = observation(3).to_string();
    let send = |ct: Option<&str>| {
        let mut req = agent().post(&act);
        if let Some(ct) = ct {
            req = req.header("content-type", ct);
        }
        let mut r = req.send(&body).unwrap();
        let text = r.body_mut().read_to_string().unwrap();
        (r.status().as_u16(), text)
    };
    // What a page may send cross-origin without the browser asking the server first.
    for ct in [
        "text/plain",
        "text/plain;charset=UTF-8",
        "application/x-www-form-urlencoded",
        "multipart/form-data; boundary=x",
    ] {
        let (status, text) = send(Some(ct));
        assert_eq!(status, 415, "{ct}: {text}");
        let error: Value = serde_json::from_str(&text).unwrap();
        assert!(error["error"].as_str().unwrap().contains(ct), "{text}");
    }
    let (status, text) = send(None);
    assert_eq!(status, 415, "{text}");
    assert!(text.contains("needs a content-type"), "{text}");
    // The documented types are served, parameters and case aside.
    assert_eq!(send(Some("application/json")).0, 200);
    assert_eq!(send(Some("Application/JSON; charset=utf-8")).0, 200);
    // Bodiless calls need no type.
    let r = agent()
        .post(&format!("{}/v1/sessions", s.base()))
        .send_empty();
    assert_eq!(r.unwrap().status().as_u16(), 201);
}

/// The actions of a JSON reply, flat and row-major.
fn actions_of(reply: &Value) -> Vec<f32> {
    reply["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|row| row.as_array().unwrap().iter())
        .map(|v| v.as_f64().unwrap() as f32)
        .collect()
}

fn rows(noise: &[f32], columns: usize) -> Value {
    json!(noise.chunks(columns).collect::<Vec<_>>())
}

/// A request's `noise` is the sampler's starting point: the same noise gives the same
/// chunk whatever the seed, nested or flat, and the chunk `Policy::infer` gives here;
/// another noise another chunk. A noise of the wrong shape, not numbers or not finite is
/// a 400 naming `noise`, and the server serves on.
#[test]
fn a_given_noise_decides_the_chunk_and_a_bad_one_is_refused() {
    use common::model::{test_noise, tiny_chunk};
    let s = start(&[]);
    let (_, meta) = get(&format!("{}/v1/metadata", s.base()));
    let meta: Value = serde_json::from_str(&meta).unwrap();
    assert_eq!(meta["model"]["noise_shape"], json!([10, 8]));
    let act = |session: &str, body: &Value| {
        post(
            &format!("{}/v1/sessions/{session}/act", s.base()),
            &body.to_string(),
        )
    };
    let (a, b) = (test_noise(1, 80), test_noise(2, 80));
    let with = |noise: Value, seed: u64| {
        let mut o = observation(3);
        o["noise"] = noise;
        o["seed"] = json!(seed);
        o
    };
    let (status, nested) = act("n1", &with(rows(&a, 8), 7));
    assert_eq!(status, 200, "{nested}");
    let (_, flat) = act("n2", &with(json!(a), 8));
    assert_eq!(
        actions_of(&nested),
        actions_of(&flat),
        "the noise, not the seed"
    );
    let (_, other) = act("n3", &with(rows(&b, 8), 7));
    assert_ne!(actions_of(&other), actions_of(&nested));
    let (_, seeded) = act("n4", &observation(3));
    assert_ne!(actions_of(&seeded), actions_of(&nested));

    let img: Vec<u8> = (0..32 * 32 * 3)
        .map(|i| (i as u8).wrapping_mul(3))
        .collect();
    let obs = vla_serve::model::OwnedObservation {
        images: vec![
            ("base_0_rgb".into(), 32, 32, img.clone()),
            ("left_wrist_0_rgb".into(), 32, 32, img),
        ],
        state: vec![0.1, 0.2, 0.3],
        prompt: "pick up the cube".into(),
    };
    let here = tiny_chunk(&obs, &s.engine.config().defaults, &a);
    assert_eq!(
        actions_of(&nested),
        here,
        "the server's chunk is Policy::infer's"
    );

    let refused = |noise: Value, needle: &str| {
        let (status, reply) = act("bad", &with(noise, 7));
        assert_eq!(status, 400, "{reply}");
        let e = reply["error"].as_str().unwrap();
        assert!(e.starts_with("invalid noise") && e.contains(needle), "{e}");
    };
    refused(json!(a[..79]), "expected 10 x 8 = 80 values");
    refused(json!([]), "got 0");
    refused(rows(&a, 10), "got 8 x 10");
    refused(json!([[1.0, 2.0], [3.0]]), "row 1 has 1 values");
    refused(json!([1.0, [2.0]]), "mixes numbers and rows");
    refused(json!(["a"]), "invalid type");
    refused(json!(3), "invalid type");
    let mut huge = a.iter().map(|&v| json!(v)).collect::<Vec<_>>();
    huge[5] = json!(1e39);
    refused(json!(huge), "value 5 (row 0, column 5) is inf");
    let (status, again) = act("n1", &with(rows(&a, 8), 9));
    assert_eq!(status, 200, "{again}");
    assert_eq!(again["chunk_index"], 1);
}

/// The use the noise is for: a LeRobot policy served over HTTP, sent the raw observation
/// and the noise LeRobot's `predict_action_chunk(batch, noise=...)` was given, answers
/// LeRobot's chunk (in robot units, within the parity tests' tolerance). The noise has
/// the model's padded action dim (8), not the robot's (7).
#[test]
fn a_lerobot_policy_answers_lerobots_chunk_for_lerobots_noise() {
    use common::model::{lerobot_fixtures, lerobot_reference, relative_gap_of};
    let fixtures = lerobot_fixtures();
    let model = fixtures.join("pi0");
    let tokenizer = fixtures.join("tokenizer.json");
    let s = start(&[
        "--model",
        model.to_str().unwrap(),
        "--tokenizer",
        tokenizer.to_str().unwrap(),
    ]);
    let (_, meta) = get(&format!("{}/v1/metadata", s.base()));
    let meta: Value = serde_json::from_str(&meta).unwrap();
    assert_eq!(meta["model"]["action_dim"], 7);
    assert_eq!(meta["model"]["noise_shape"], json!([10, 8]));

    let r = lerobot_reference("pi0");
    let flat = |k: &str| -> Vec<f32> { r[k].flatten_all().unwrap().to_vec1().unwrap() };
    let image = |k: &str| {
        let rgb: Vec<u8> = r[k].flatten_all().unwrap().to_vec1().unwrap();
        json!({"height": 32, "width": 32, "data": base64::engine::general_purpose::STANDARD.encode(rgb)})
    };
    let body = |noise: Value| {
        json!({
            "images": {"top": image("image_0"), "wrist": image("image_1")},
            "state": flat("state_raw"),
            "prompt": "pick up the cube",
            "sampler": "euler-10",
            "reuse": false,
            "noise": noise,
        })
        .to_string()
    };
    let url = format!("{}/v1/sessions/lerobot/act", s.base());
    let noise = flat("noise");
    let (status, reply) = post(&url, &body(rows(&noise, 8)));
    assert_eq!(status, 200, "{reply}");
    let gap = relative_gap_of(&actions_of(&reply), &flat("actions_robot"));
    assert!(gap <= 1e-4, "{gap}");
    // Shaped by the robot's 7 joints instead: refused, naming the shape it must have.
    let (status, reply) = post(&url, &body(rows(&noise[..70], 7)));
    assert_eq!(status, 400, "{reply}");
    assert!(
        reply["error"]
            .as_str()
            .unwrap()
            .contains("10 x 8 = 80 values")
            && reply["error"].as_str().unwrap().ends_with("got 10 x 7"),
        "{reply}"
    );
}
