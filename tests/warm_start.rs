//! The warm-start sampler end to end: its fields and replies over HTTP JSON and gRPC, the
//! server's `--warm-executed` default, the errors naming their field, and the metric.

mod common;

use common::{rt, TestServer};
use serde_json::{json, Value};
use vla_serve::transport::grpc::pb::{self, policy_service_client::PolicyServiceClient};

fn post(url: &str, body: &Value) -> (u16, Value) {
    let (status, text) = common::post_text(url, &body.to_string());
    (status, serde_json::from_str(&text).unwrap())
}

/// An observation of the tiny model asking for `sampler`; `seed` sets the noise.
fn observation(seed: u64, prompt: &str, sampler: &str) -> Value {
    let img: Vec<u8> = (0..32 * 32 * 3).map(|i| (i % 251) as u8).collect();
    json!({
        "images": common::tiny_images_json(&img),
        "state": [0.1, 0.2, 0.3],
        "prompt": prompt,
        "seed": seed,
        "sampler": sampler,
    })
}

#[test]
fn a_session_starts_cold_then_warm_over_http() {
    let s = TestServer::start(&[]);
    let act = |body: Value| post(&format!("{}/v1/sessions/w/act", s.base()), &body);
    let with = |mut o: Value, executed: u64| {
        o["executed"] = json!(executed);
        o
    };
    let (status, first) = act(with(observation(1, "go", "warm-1"), 0));
    assert_eq!(status, 200, "{first}");
    let w = &first["warm"];
    assert_eq!(w["warm"], false);
    assert_eq!(w["cold_reason"], "no_previous_chunk");
    assert_eq!(w["evaluations"], 2);
    assert_eq!(w["start_time"], 1.0);

    let (status, next) = act(with(observation(2, "go", "warm-1"), 2));
    assert_eq!(status, 200, "{next}");
    let w = &next["warm"];
    assert_eq!(w["warm"], true, "{next}");
    assert!(w.get("cold_reason").is_none());
    assert_eq!(
        (w["executed"].as_u64(), w["evaluations"].as_u64()),
        (Some(2), Some(1))
    );
    assert!(
        (w["start_time"].as_f64().unwrap() - 0.7).abs() < 1e-6,
        "{w}"
    );

    // Another instruction starts cold; a request of another sampler says nothing of it.
    let (_, other) = act(with(observation(3, "stop", "warm-2"), 2));
    assert_eq!(other["warm"]["cold_reason"], "prompt_changed");
    let (_, plain) = act(observation(4, "stop", "two-step"));
    assert!(plain.get("warm").is_none(), "{plain}");

    // Without a count, or with one past the chunk, the request names the field.
    let (status, e) = act(observation(5, "stop", "warm-1"));
    assert_eq!(status, 400, "{e}");
    assert!(e.to_string().contains("executed"), "{e}");
    let (status, e) = act(with(observation(5, "stop", "warm-1"), 99));
    assert_eq!(status, 400, "{e}");
    assert!(e.to_string().contains("executed"), "{e}");
    let (status, e) = act(observation(5, "stop", "warm-9"));
    assert_eq!(status, 400, "{e}");
    assert!(e.to_string().contains("sampler"), "{e}");

    let mut r = ureq::get(&format!("{}/metrics", s.base())).call().unwrap();
    let text = r.body_mut().read_to_string().unwrap();
    let count = |outcome: &str| {
        let key = format!("vla_warm_start_chunks_total{{outcome=\"{outcome}\"}} ");
        text.lines()
            .find_map(|l| l.strip_prefix(key.as_str()))
            .unwrap_or_else(|| panic!("no {key} in the metrics"))
            .trim()
            .parse::<f64>()
            .unwrap()
    };
    assert_eq!(count("warm"), 1.0);
    assert_eq!(count("no_previous_chunk"), 1.0);
    assert_eq!(count("prompt_changed"), 1.0);
    assert_eq!(
        count("scene_cut"),
        0.0,
        "every outcome is exported from the start"
    );
}

#[test]
fn the_servers_replan_interval_and_start_time_serve_requests_that_do_not_say() {
    let s = TestServer::start(&[
        "--sampler",
        "warm-2",
        "--warm-executed",
        "3",
        "--warm-start-time",
        "0.4",
    ]);
    let act = |body: Value| post(&format!("{}/v1/sessions/d/act", s.base()), &body);
    let mut o = observation(1, "go", "warm-2");
    o.as_object_mut().unwrap().remove("sampler");
    let (status, first) = act(o.clone());
    assert_eq!(status, 200, "{first}");
    assert_eq!(first["warm"]["warm"], false);
    let (_, next) = act(o);
    let w = &next["warm"];
    assert_eq!(w["warm"], true, "{next}");
    assert_eq!(
        (w["executed"].as_u64(), w["evaluations"].as_u64()),
        (Some(3), Some(2))
    );
    assert!((w["start_time"].as_f64().unwrap() - 0.4).abs() < 1e-6);
    let mut r = ureq::get(&format!("{}/v1/metadata", s.base()))
        .call()
        .unwrap();
    let meta: Value = serde_json::from_str(&r.body_mut().read_to_string().unwrap()).unwrap();
    assert_eq!(
        meta["sampler"],
        json!({"kind": "warm", "steps": 2}),
        "{meta}"
    );
}

#[test]
fn grpc_carries_the_warm_start_fields() {
    let s = TestServer::start(&[]);
    rt().block_on(async {
        let mut c = PolicyServiceClient::connect(format!("http://{}", s.grpc))
            .await
            .unwrap();
        let warm = |steps| {
            Some(pb::SamplerOverride {
                kind: Some(pb::sampler_override::Kind::WarmSteps(steps)),
            })
        };
        let request = |steps, executed| pb::ActRequest {
            executed,
            ..common::grpc_act("g", warm(steps))
        };
        let first = c.act(request(1, Some(0))).await.unwrap().into_inner();
        let f = first.warm.unwrap();
        assert!(!f.warm);
        assert_eq!(f.cold_reason, "no_previous_chunk");
        let next = c.act(request(1, Some(1))).await.unwrap().into_inner();
        let f = next.warm.unwrap();
        assert!(f.warm);
        assert_eq!((f.executed, f.evaluations), (1, 1));
        assert!(f.cold_reason.is_empty());
        for (steps, executed, field) in [(1, None, "executed"), (5, Some(1), "sampler.warm_steps")]
        {
            let err = c.act(request(steps, executed)).await.unwrap_err();
            assert_eq!(err.code(), tonic::Code::InvalidArgument);
            assert!(err.message().contains(field), "{}", err.message());
        }
        let plain = c
            .act(common::grpc_act("g", None))
            .await
            .unwrap()
            .into_inner();
        assert!(plain.warm.is_none());
    });
}
