//! Real-time chunking end to end over HTTP JSON (and its fields on gRPC): the committed
//! chunk kept per session, the guided prefix, the estimates, the errors and the metric.

mod common;

use common::{rt, TestServer};
use serde_json::{json, Value};
use vla_serve::transport::grpc::pb::{self, policy_service_client::PolicyServiceClient};

fn post(url: &str, body: &Value) -> (u16, Value) {
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .build()
        .into();
    let mut r = agent
        .post(url)
        .header("content-type", "application/json")
        .send(body.to_string())
        .unwrap();
    let status = r.status().as_u16();
    let text = r.body_mut().read_to_string().unwrap();
    (status, serde_json::from_str(&text).unwrap())
}

/// An observation of the tiny model; `seed` sets both the frames and the noise.
fn observation(seed: u8, prompt: &str, rtc: Option<Value>) -> Value {
    let img: Vec<u8> = (0..32 * 32 * 3)
        .map(|i| (i as u8).wrapping_mul(seed))
        .collect();
    let mut o = json!({
        "images": common::tiny_images_json(&img),
        "state": [0.1, 0.2, 0.3],
        "prompt": prompt,
        "seed": seed,
        "sampler": "euler-10",
    });
    if let Some(rtc) = rtc {
        o["rtc"] = rtc;
    }
    o
}

fn actions(reply: &Value) -> Vec<Vec<f32>> {
    serde_json::from_value(reply["actions"].clone()).unwrap()
}

/// Largest L2 over i < d between new[i] and committed[e + i].
fn prefix_distance(new: &[Vec<f32>], committed: &[Vec<f32>], e: usize, d: usize) -> f32 {
    (0..d)
        .map(|i| {
            let (a, b) = (&new[i], &committed[e + i]);
            a.iter()
                .zip(b)
                .map(|(x, y)| (x - y) * (x - y))
                .sum::<f32>()
                .sqrt()
        })
        .fold(0.0, f32::max)
}

#[test]
fn the_committed_chunk_guides_the_next_over_http() {
    let s = TestServer::start(&[]);
    let act = |session: &str, body: Value| {
        post(&format!("{}/v1/sessions/{session}/act", s.base()), &body)
    };
    let counts =
        |guidance: bool| json!({"executed": 2, "delay": 3, "horizon": 5, "guidance": guidance});

    // The first chunk of a session has nothing to follow: cold, and said so.
    let (status, first) = act("rtc", observation(3, "go", Some(json!({"hz": 50}))));
    assert_eq!(status, 200, "{first}");
    assert_eq!(first["rtc"]["status"], "cold");
    assert_eq!(first["rtc"]["cold_reason"], "no_committed_chunk");
    assert!(first["rtc"].get("boundary_jump").is_none());
    let committed = actions(&first);

    let (status, guided) = act("rtc", observation(5, "go", Some(counts(true))));
    assert_eq!(status, 200, "{guided}");
    let g = &guided["rtc"];
    assert_eq!(
        (g["status"].as_str(), g["executed"].as_u64()),
        (Some("guided"), Some(2))
    );
    assert_eq!(
        (g["executed_source"].as_str(), g["delay_source"].as_str()),
        (Some("request"), Some("request"))
    );

    // The same two requests on another session, guidance off.
    act("off", observation(3, "go", None));
    let (_, off) = act("off", observation(5, "go", Some(counts(false))));
    assert_eq!(off["rtc"]["status"], "measured");

    let near = prefix_distance(&actions(&guided), &committed, 2, 3);
    let far = prefix_distance(&actions(&off), &committed, 2, 3);
    let jump_on = g["boundary_jump"].as_f64().unwrap();
    let jump_off = off["rtc"]["boundary_jump"].as_f64().unwrap();
    eprintln!("prefix L2 guided {near:.4} off {far:.4}; jump {jump_on:.4} vs {jump_off:.4}");
    assert!(near < 0.25 && far > 0.5, "{near} vs {far}");
    assert!(jump_on < 0.1 * jump_off, "{jump_on} vs {jump_off}");

    // No counts: both estimated, from the time since the last chunk and the latency.
    let (status, est) = act("rtc", observation(6, "go", Some(json!({"hz": 10}))));
    assert_eq!(status, 200, "{est}");
    assert_eq!(est["rtc"]["executed_source"], "estimated");
    assert_eq!(est["rtc"]["delay_source"], "estimated");
    // ... and without a rate they cannot be: the error says what to send.
    let (status, err) = act("rtc", observation(6, "go", Some(json!({}))));
    assert_eq!(status, 400);
    assert!(err["error"].as_str().unwrap().contains("rtc.hz"), "{err}");

    // d > H - d (H = 10): refused, naming the field.
    let (status, err) = act(
        "rtc",
        observation(7, "go", Some(json!({"executed": 0, "delay": 6}))),
    );
    assert_eq!(status, 400);
    let msg = err["error"].as_str().unwrap();
    assert!(msg.contains("rtc.delay") && msg.contains("H - d"), "{msg}");
    let (status, err) = act(
        "rtc",
        observation(7, "go", Some(json!({"delay": 1, "lag": 2}))),
    );
    assert_eq!(status, 400, "{err}");

    // A new prompt: the old chunk is another task's, so the chunk is cold.
    let (_, other) = act("rtc", observation(8, "stop", Some(counts(true))));
    assert_eq!(other["rtc"]["cold_reason"], "prompt_changed");
    // Without rtc the reply has no rtc field.
    let (_, plain) = act("rtc", observation(8, "stop", None));
    assert!(plain.get("rtc").is_none());

    let mut r = ureq::get(&format!("{}/metrics", s.base())).call().unwrap();
    let text = r.body_mut().read_to_string().unwrap();
    assert!(text.contains("# HELP vla_rtc_boundary_jump"), "{text}");
    assert!(
        text.contains("vla_rtc_boundary_jump_count{status=\"guided\"} 2"),
        "{text}"
    );
    assert!(
        text.contains("vla_rtc_boundary_jump_count{status=\"measured\"} 1"),
        "{text}"
    );
    assert!(
        text.contains("vla_rtc_chunks_total{status=\"cold\"} 2"),
        "{text}"
    );
}

#[test]
fn the_server_option_selects_the_form_of_guidance() {
    // The same two requests against a server per `--rtc-guidance`: both guided and
    // close to the committed chunk, with different chunks (the option reaches the model).
    let run = |extra: &[&str]| {
        let s = TestServer::start(extra);
        let act = |body: Value| post(&format!("{}/v1/sessions/a/act", s.base()), &body);
        let committed = actions(&act(observation(3, "go", None)).1);
        let rtc = json!({"executed": 2, "delay": 3, "horizon": 5});
        let (status, next) = act(observation(5, "go", Some(rtc)));
        assert_eq!(status, 200, "{next}");
        assert_eq!(next["rtc"]["status"], "guided");
        let jump = next["rtc"]["boundary_jump"].as_f64().unwrap();
        (
            prefix_distance(&actions(&next), &committed, 2, 3),
            jump,
            actions(&next),
        )
    };
    let (near_c, jump_c, constant) = run(&[]);
    let (near_v, jump_v, vjp) = run(&["--rtc-guidance", "vjp"]);
    eprintln!("prefix L2 constant {near_c:.4} vjp {near_v:.4}; jump {jump_c:.4} vs {jump_v:.4}");
    assert!(near_c < 0.25 && near_v < 0.5, "{near_c} {near_v}");
    assert_ne!(constant, vjp);
    let (_, _, same) = run(&["--rtc-guidance", "constant"]);
    assert_eq!(same, constant);
}

#[test]
fn grpc_carries_the_rtc_fields() {
    let s = TestServer::start(&[]);
    rt().block_on(async {
        let mut c = PolicyServiceClient::connect(format!("http://{}", s.grpc))
            .await
            .unwrap();
        let request = |rtc| pb::ActRequest {
            session_id: "g".into(),
            observation: Some(pb::Observation {
                images: [(
                    "base_0_rgb".to_string(),
                    pb::Image {
                        height: 32,
                        width: 32,
                        encoding: pb::ImageEncoding::Rgb8 as i32,
                        data: vec![90; 32 * 32 * 3],
                    },
                )]
                .into_iter()
                .collect(),
                state: vec![0.1],
                prompt: "go".into(),
            }),
            seed: Some(1),
            rtc,
            ..Default::default()
        };
        let first = c.act(request(None)).await.unwrap().into_inner();
        assert!(first.rtc.is_none());
        let rtc = pb::RtcRequest {
            executed: Some(1),
            delay: Some(2),
            ..Default::default()
        };
        let r = c.act(request(Some(rtc))).await.unwrap().into_inner();
        let f = r.rtc.unwrap();
        assert_eq!(
            (f.status.as_str(), f.executed, f.delay, f.horizon),
            ("guided", 1, 2, 5)
        );
        assert!(f.boundary_jump.is_some_and(|j| j.is_finite()));
        let bad = pb::RtcRequest {
            delay: Some(6),
            ..Default::default()
        };
        let err = c.act(request(Some(bad))).await.unwrap_err();
        assert_eq!(err.code(), tonic::Code::InvalidArgument);
        assert!(err.message().contains("rtc.delay"), "{}", err.message());
    });
}
