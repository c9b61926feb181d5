//! The openpi websocket protocol and msgpack bodies end to end. Frames are built here
//! with plain `rmpv` in openpi's msgpack-numpy form (bin keys), independently of the
//! server's own encoder.

mod common;

use common::openpi::*;
use common::{rt, TestServer};
use futures_util::{SinkExt, StreamExt};
use rmpv::Value;
use tokio_tungstenite::tungstenite::{protocol::frame::coding::CloseCode, Message};

/// LIBERO frames are 2 x 150 kB: a 1 MB cap.
fn start(extra: &[&str]) -> TestServer {
    let mut args = vec!["--max-request-bytes", "1000000"];
    args.extend_from_slice(extra);
    TestServer::start(&args)
}

#[test]
fn openpi_libero_loop_metadata_actions_timings_and_reuse() {
    let s = start(&[]);
    rt().block_on(async {
        let mut ws = connect(&s, None).await.unwrap();
        let meta = binary(&mut ws).await;
        assert_eq!(get(&meta, "model").as_str(), Some("tiny"));
        assert_eq!(
            s.engine.stats().store.sessions,
            1,
            "one session per connection"
        );

        let first = infer(&mut ws, &libero(3)).await;
        let actions = get(&first, "actions");
        assert_eq!(get(actions, "dtype").as_str(), Some("<f4"));
        let shape: Vec<u64> = get(actions, "shape")
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d.as_u64().unwrap())
            .collect();
        assert_eq!(shape, [10, 7], "LIBERO's 7-D actions from the 8-D model");
        assert_eq!(get(actions, "data").as_slice().unwrap().len(), 10 * 7 * 4);
        assert!(
            get(get(&first, "policy_timing"), "infer_ms")
                .as_f64()
                .unwrap()
                > 0.0
        );
        // One client: its Act ran alone, in a batch not held open.
        let timing = get(&first, "policy_timing");
        assert_eq!(get(timing, "batch_size").as_u64(), Some(1));
        assert!(get(timing, "batch_wait_ms").as_f64().unwrap() < 1000.0);
        let server = get(&first, "server_timing");
        assert!(get(server, "infer_ms").as_f64().unwrap() > 0.0);
        assert!(server
            .as_map()
            .unwrap()
            .iter()
            .all(|(k, _)| k.as_str() != Some("prev_total_ms")));
        assert_eq!(get(get(&first, "reuse"), "kind").as_str(), Some("full"));

        let second = infer(&mut ws, &libero(3)).await;
        assert!(
            get(get(&second, "server_timing"), "prev_total_ms")
                .as_f64()
                .unwrap()
                > 0.0
        );
        assert_eq!(get(get(&second, "reuse"), "kind").as_str(), Some("reuse"));
        assert_eq!(get(&second, "chunk_index").as_u64(), Some(1));

        ws.close(None).await.unwrap();
        while ws.next().await.is_some() {}
        // The connection's session is freed with it.
        for _ in 0..100 {
            if s.engine.stats().store.sessions == 0 {
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(10)).await;
        }
        assert_eq!(s.engine.stats().store.sessions, 0);
    });
}

#[test]
fn aloha_chw_and_droid_float_layouts_are_served() {
    let s = start(&[]);
    rt().block_on(async {
        let mut ws = connect(&s, None).await.unwrap();
        binary(&mut ws).await;
        // ALOHA: nested images, CHW uint8, 14-D state; a 2-camera model takes two of them.
        let chw = nd("|u1", &[3, 48, 64], vec![77; 3 * 48 * 64]);
        let state: Vec<u8> = (0..8).flat_map(|_| 0.5f32.to_le_bytes()).collect();
        let aloha = map(vec![
            (
                "images",
                map(vec![
                    ("cam_high", chw.clone()),
                    ("cam_low", chw.clone()),
                    ("cam_left_wrist", chw),
                ]),
            ),
            ("state", nd("<f4", &[8], state)),
            ("prompt", Value::from("fold the towel")),
        ]);
        let r = infer(&mut ws, &aloha).await;
        let shape = get(get(&r, "actions"), "shape").as_array().unwrap().clone();
        assert_eq!(shape, [Value::from(10), Value::from(8)]);
        assert_eq!(get(get(&r, "reuse"), "tokens_total").as_u64(), Some(128));
        // DROID with float images in [0, 1], HWC.
        let float_img: Vec<u8> = (0..40 * 40 * 3)
            .flat_map(|_| 0.25f32.to_le_bytes())
            .collect();
        let joints: Vec<u8> = (0..7).flat_map(|_| 0.1f64.to_le_bytes()).collect();
        let droid = map(vec![
            (
                "observation/exterior_image_1_left",
                nd("<f4", &[40, 40, 3], float_img),
            ),
            ("observation/joint_position", nd("<f8", &[7], joints)),
            (
                "observation/gripper_position",
                nd("<f8", &[1], 1.0f64.to_le_bytes().to_vec()),
            ),
            ("prompt", Value::from("open the drawer")),
        ]);
        let r = infer(&mut ws, &droid).await;
        assert_eq!(
            get(get(&r, "reuse"), "tokens_total").as_u64(),
            Some(64),
            "one camera given"
        );
    });
}

/// Sends `obs` on a fresh connection and returns the error text and close code.
async fn expect_error(s: &TestServer, frame: Message) -> (String, Option<CloseCode>) {
    let mut ws = connect(s, None).await.unwrap();
    binary(&mut ws).await;
    ws.send(frame).await.unwrap();
    let text = match ws.next().await.unwrap().unwrap() {
        Message::Text(t) => t.to_string(),
        other => panic!("expected the error text frame, got {other:?}"),
    };
    let code = match ws.next().await {
        Some(Ok(Message::Close(frame))) => frame.map(|f| f.code),
        other => panic!("expected a close frame, got {other:?}"),
    };
    (text, code)
}

#[test]
fn bad_observations_get_a_text_frame_and_close_1011() {
    let s = start(&[]);
    rt().block_on(async {
        let mut wrong_dtype = libero(1);
        if let Value::Map(m) = &mut wrong_dtype {
            m[2].1 = nd("|b1", &[8], vec![1; 8]);
        }
        let mut short_data = libero(1);
        if let Value::Map(m) = &mut short_data {
            m[0].1 = nd("|u1", &[224, 224, 3], vec![0; 100]);
        }
        let mut four_channels = libero(1);
        if let Value::Map(m) = &mut four_channels {
            m[0].1 = nd("|u1", &[2, 2, 4], vec![0; 16]);
        }
        let mut nan_state = libero(1);
        if let Value::Map(m) = &mut nan_state {
            m[2].1 = nd(
                "<f4",
                &[2],
                [0.0f32, f32::NAN]
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
            );
        }
        let mut long_state = libero(1);
        if let Value::Map(m) = &mut long_state {
            m[2].1 = nd("<f4", &[9], vec![0; 36]);
        }
        let no_camera = map(vec![(
            "observation/front",
            nd("|u1", &[2, 2, 3], vec![0; 12]),
        )]);
        let cases = [
            (
                Message::Binary(vec![0x92, 0x01].into()),
                "malformed msgpack",
            ),
            (Message::Text("hello".into()), "binary"),
            (
                Message::Binary(pack(&wrong_dtype).into()),
                "observation/state.dtype",
            ),
            (
                Message::Binary(pack(&short_data).into()),
                "observation/image.shape",
            ),
            (
                Message::Binary(pack(&four_channels).into()),
                "3 colour channels",
            ),
            (Message::Binary(pack(&nan_state).into()), "state"),
            (Message::Binary(pack(&long_state).into()), "state"),
            (
                Message::Binary(pack(&no_camera).into()),
                "no recognised camera",
            ),
        ];
        for (frame, needle) in cases {
            let (text, code) = expect_error(&s, frame).await;
            assert!(text.contains(needle), "`{needle}` not in `{text}`");
            assert_eq!(code, Some(CloseCode::Error), "close 1011 after `{text}`");
        }
        // A frame over the 1 MB cap: the error text comes first (the server stops reading
        // mid-frame, so what follows it may be a close frame or a connection reset).
        let mut ws = connect(&s, None).await.unwrap();
        binary(&mut ws).await;
        let _ = ws.send(Message::Binary(vec![0u8; 1_200_000].into())).await;
        match ws.next().await {
            Some(Ok(Message::Text(t))) => assert!(t.contains("invalid frame"), "{t}"),
            other => panic!("expected the error text frame, got {other:?}"),
        }
        // Still serving.
        let mut ws = connect(&s, None).await.unwrap();
        binary(&mut ws).await;
        infer(&mut ws, &libero(2)).await;
    });
}

#[test]
fn the_websocket_takes_openpis_api_key_header() {
    let s = start(&["--api-key", "s3cret"]);
    rt().block_on(async {
        assert!(connect(&s, None).await.is_err());
        assert!(connect(&s, Some("Api-Key nope")).await.is_err());
        for auth in ["Api-Key s3cret", "Bearer s3cret"] {
            let mut ws = connect(&s, Some(auth)).await.unwrap();
            binary(&mut ws).await;
            infer(&mut ws, &libero(4)).await;
        }
    });
}

#[test]
fn http_act_takes_msgpack_bodies() {
    let s = start(&[]);
    let url = format!("{}/v1/sessions/mp/act", s.base());
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .build()
        .into();
    let post = |body: Vec<u8>| {
        let mut r = agent
            .post(&url)
            .header("content-type", "application/msgpack")
            .send(&body[..])
            .unwrap();
        let ct = r
            .headers()
            .get("content-type")
            .map(|v| v.to_str().unwrap().to_string());
        (r.status().as_u16(), ct, r.body_mut().read_to_vec().unwrap())
    };
    let (status, ct, body) = post(pack(&libero(5)));
    assert_eq!((status, ct.as_deref()), (200, Some("application/msgpack")));
    let reply = unpack(&body);
    assert_eq!(get(&reply, "session_id").as_str(), Some("mp"));
    assert_eq!(
        get(get(&reply, "actions"), "shape")
            .as_array()
            .unwrap()
            .len(),
        2
    );
    let (status, _, body) = post(vec![0xdc, 0xff]);
    assert_eq!(status, 400);
    let err: serde_json::Value = serde_json::from_slice(&body).unwrap();
    assert!(
        err["error"].as_str().unwrap().contains("malformed msgpack"),
        "{err}"
    );
    let (_, _, body) = post(pack(&libero(5)));
    assert_eq!(get(&unpack(&body), "chunk_index").as_u64(), Some(1));
}

fn requests_total(s: &TestServer, transport: &str, outcome: &str) -> f64 {
    let mut r = ureq::get(&format!("{}/metrics", s.base())).call().unwrap();
    let text = r.body_mut().read_to_string().unwrap();
    let prefix = format!("vla_requests_total{{transport=\"{transport}\",outcome=\"{outcome}\"}} ");
    text.lines()
        .find_map(|l| l.strip_prefix(&prefix))
        .unwrap_or_else(|| panic!("no {prefix} in /metrics"))
        .parse()
        .unwrap()
}

#[test]
fn metrics_count_requests_of_every_transport() {
    use vla_serve::transport::grpc::pb;
    let s = start(&[]);
    // The server's registry is its own: every count starts at 0 and is this test's.
    for t in ["ws", "grpc", "http"] {
        assert_eq!(requests_total(&s, t, "ok"), 0.0, "{t}");
    }
    rt().block_on(async {
        let mut ws = connect(&s, None).await.unwrap();
        binary(&mut ws).await;
        infer(&mut ws, &libero(6)).await;
        expect_error(&s, Message::Text("x".into())).await;
        let mut c =
            pb::policy_service_client::PolicyServiceClient::connect(format!("http://{}", s.grpc))
                .await
                .unwrap();
        let img = pb::Image {
            height: 8,
            width: 8,
            encoding: 0,
            data: vec![1; 192],
        };
        let obs = pb::Observation {
            images: [("base_0_rgb".to_string(), img)].into_iter().collect(),
            ..Default::default()
        };
        c.act(pb::ActRequest {
            observation: Some(obs),
            ..Default::default()
        })
        .await
        .unwrap();
    });
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .build()
        .into();
    let url = format!("{}/v1/sessions/m/act", s.base());
    let r = agent
        .post(&url)
        .header("content-type", "application/msgpack")
        .send(&pack(&libero(6))[..])
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    for t in ["ws", "grpc", "http"] {
        assert_eq!(requests_total(&s, t, "ok"), 1.0, "{t}");
    }
    assert_eq!(requests_total(&s, "ws", "invalid"), 1.0);
    assert_eq!(requests_total(&s, "grpc", "invalid"), 0.0);
}

/// A client that hangs up without the closing handshake, by a FIN or by a reset, is gone:
/// nothing is answered and nothing counts as a refused frame. (The server tells these
/// apart from a bad frame by the websocket library's own error type, which must be the
/// version axum reads frames with: this test is what notices if the two ever diverge.)
#[test]
fn a_client_that_hangs_up_is_not_counted_as_a_bad_frame() {
    let s = start(&[]);
    rt().block_on(async {
        for reset in [false, true] {
            let mut ws = connect(&s, None).await.unwrap();
            binary(&mut ws).await;
            infer(&mut ws, &libero(3)).await;
            let tokio_tungstenite::MaybeTlsStream::Plain(tcp) = ws.into_inner() else {
                unreachable!("a plain ws:// connection")
            };
            if reset {
                tcp.set_zero_linger().unwrap();
            }
            drop(tcp);
        }
    });
    common::wait_for("both connections to close", || {
        s.engine.stats().store.sessions == 0
    });
    assert_eq!(requests_total(&s, "ws", "ok"), 2.0);
    let text = ureq::get(&format!("{}/metrics", s.base()))
        .call()
        .unwrap()
        .body_mut()
        .read_to_string()
        .unwrap();
    assert!(
        !text.contains("vla_requests_total{transport=\"ws\",outcome=\"invalid\"} 1")
            && !text.contains("vla_requests_total{transport=\"ws\",outcome=\"invalid\"} 2"),
        "a hang-up was counted as a refused frame"
    );
}

/// An observation dict with a top-level `noise` value.
fn with_noise(noise: Value) -> Value {
    let mut o = libero(3);
    if let Value::Map(m) = &mut o {
        m.push((Value::from("noise"), noise));
    }
    o
}

fn f4(values: &[f32], shape: &[usize]) -> Value {
    nd(
        "<f4",
        shape,
        values.iter().flat_map(|v| v.to_le_bytes()).collect(),
    )
}

/// The actions' float32 bytes of an openpi result dict.
fn action_bytes(reply: &Value) -> Vec<u8> {
    get(get(reply, "actions"), "data")
        .as_slice()
        .unwrap()
        .to_vec()
}

/// An observation's `noise` (a numpy array or nested list, [horizon, the model's action
/// dim]) is the sampler's starting point: the same noise gives the same chunk on any
/// connection, in every form, and on msgpack HTTP bodies, and the chunk is
/// `Policy::infer`'s; another noise another chunk. The metadata frame states the shape.
/// A bad noise is the error text and close 1011, naming `noise`, and the server serves on.
#[test]
fn an_observations_noise_decides_the_chunk_and_a_bad_one_is_refused() {
    use common::model::{test_noise, tiny_chunk};
    let s = start(&[]);
    let (a, b) = (test_noise(5, 80), test_noise(6, 80));
    let first = rt().block_on(async {
        let fresh = || async {
            let mut ws = connect(&s, None).await.unwrap();
            let meta = binary(&mut ws).await;
            (ws, meta)
        };
        let (mut ws, meta) = fresh().await;
        let shape = get(&meta, "noise_shape").as_array().unwrap().clone();
        assert_eq!(shape, [Value::from(10u64), Value::from(8u64)]);
        let first = infer(&mut ws, &with_noise(f4(&a, &[10, 8]))).await;

        let list = Value::Array(
            a.chunks(8)
                .map(|r| Value::Array(r.iter().map(|&v| Value::F32(v)).collect()))
                .collect(),
        );
        let f8: Vec<u8> = a.iter().flat_map(|&v| (v as f64).to_le_bytes()).collect();
        for same in [list, nd("<f8", &[10, 8], f8), f4(&a, &[80])] {
            let (mut ws, _) = fresh().await;
            let reply = infer(&mut ws, &with_noise(same)).await;
            assert_eq!(action_bytes(&reply), action_bytes(&first));
        }
        for other in [with_noise(f4(&b, &[10, 8])), libero(3)] {
            let (mut ws, _) = fresh().await;
            assert_ne!(
                action_bytes(&infer(&mut ws, &other).await),
                action_bytes(&first)
            );
        }

        let img: Vec<u8> = (0..224 * 224 * 3)
            .map(|i| ((i / 7) as u8).wrapping_mul(3))
            .collect();
        let obs = vla_serve::model::OwnedObservation {
            images: vec![
                ("base_0_rgb".into(), 224, 224, img.clone()),
                ("left_wrist_0_rgb".into(), 224, 224, img),
            ],
            state: (0..8).map(|i| (i as f64 * 0.1) as f32).collect(),
            prompt: "put the bowl on the plate".into(),
        };
        let here = tiny_chunk(&obs, &s.engine.config().defaults, &a);
        let trimmed: Vec<u8> = here
            .chunks(8)
            .flat_map(|row| row[..7].iter().flat_map(|v| v.to_le_bytes()))
            .collect();
        assert_eq!(
            action_bytes(&first),
            trimmed,
            "the server's chunk is Policy::infer's"
        );

        let mut nan = a.clone();
        nan[9] = f32::NAN;
        for (noise, needle) in [
            (f4(&a[..79], &[79]), "expected 10 x 8 = 80 values"),
            (f4(&a, &[8, 10]), "got 8 x 10"),
            (f4(&a, &[1, 10, 8]), "noise.shape"),
            (nd("<i4", &[2], vec![0; 8]), "noise.dtype"),
            (f4(&nan, &[10, 8]), "value 9 (row 1, column 1) is NaN"),
            (Value::from("noise"), "invalid noise"),
            (
                Value::Array(vec![Value::Array(vec![1.into()]), Value::Array(vec![])]),
                "noise[1]",
            ),
        ] {
            let frame = Message::Binary(pack(&with_noise(noise)).into());
            let (text, code) = expect_error(&s, frame).await;
            assert!(text.contains("noise") && text.contains(needle), "{text}");
            assert_eq!(code, Some(CloseCode::Error));
        }
        let (mut ws, _) = fresh().await;
        let again = infer(&mut ws, &with_noise(f4(&a, &[10, 8]))).await;
        assert_eq!(action_bytes(&again), action_bytes(&first));
        action_bytes(&first)
    });

    // A msgpack HTTP body is the same observation dict.
    let mut r = common::agent()
        .post(&format!("{}/v1/sessions/mp-noise/act", s.base()))
        .header("content-type", "application/msgpack")
        .send(&pack(&with_noise(f4(&a, &[10, 8])))[..])
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let reply = unpack(&r.body_mut().read_to_vec().unwrap());
    assert_eq!(action_bytes(&reply), first);
}
