//! A LeRobot SmolVLA directory served end to end, on ephemeral loopback ports: the parity
//! fixture LeRobot 0.6.1 wrote (tests/reference/make_smolvla_fixtures.py), its raw
//! observation and the noise LeRobot's `predict_action_chunk(batch, noise=...)` was given,
//! sent over HTTP, gRPC and the openpi websocket, each answer LeRobot's chunk in robot
//! units (within the parity tests' tolerance). (LeRobot's own `robot_client` against it:
//! tests/lerobot_client/test_smolvla.py.)

mod common;

use base64::Engine as _;
use candle_core::Tensor;
use common::model::{lerobot_fixtures, lerobot_reference, relative_gap_of};
use common::{agent, post_text, rt, TestServer};
use serde_json::{json, Value};
use std::collections::HashMap;
use vla_serve::transport::grpc::pb::{
    self, policy_service_client::PolicyServiceClient, sampler_override::Kind,
};

const PROMPT: &str = "pick up the cube";
const TOLERANCE: f32 = 1e-4;

fn serve_with(extra: &[&str]) -> TestServer {
    let model = lerobot_fixtures().join("smolvla");
    let mut args = vec!["--model", model.to_str().unwrap()];
    args.extend_from_slice(extra);
    TestServer::start(&args)
}

fn serve() -> TestServer {
    serve_with(&[])
}

fn flat(r: &HashMap<String, Tensor>, k: &str) -> Vec<f32> {
    r[k].flatten_all().unwrap().to_vec1().unwrap()
}

/// A reference frame: (height, width, RGB8 bytes).
fn frame(r: &HashMap<String, Tensor>, cam: &str) -> (usize, usize, Vec<u8>) {
    let t = &r[&format!("image.{cam}")];
    let (h, w, _) = t.dims3().unwrap();
    (h, w, t.flatten_all().unwrap().to_vec1().unwrap())
}

#[test]
fn http_metadata_names_smolvla_and_an_act_answers_lerobots_chunk() {
    let s = serve();
    let r = lerobot_reference("smolvla");
    let text = agent()
        .get(&format!("{}/v1/metadata", s.base()))
        .call()
        .unwrap()
        .body_mut()
        .read_to_string()
        .unwrap();
    let meta: Value = serde_json::from_str(&text).unwrap();
    let m = &meta["model"];
    assert_eq!(m["variant"], "smolvla");
    assert_eq!(
        m["cameras"],
        json!(["observation.images.top", "observation.images.wrist"])
    );
    assert_eq!(
        (m["state_dim"].as_u64(), m["action_dim"].as_u64()),
        (Some(5), Some(6))
    );
    assert_eq!(m["noise_shape"], json!([10, 8]));

    let image = |cam: &str| {
        let (h, w, rgb) = frame(&r, cam);
        json!({"height": h, "width": w,
               "data": base64::engine::general_purpose::STANDARD.encode(rgb)})
    };
    let body = json!({
        "images": {"top": image("top"), "wrist": image("wrist")},
        "state": flat(&r, "state_raw"),
        "prompt": PROMPT,
        "sampler": "euler-10",
        "reuse": false,
        "noise": flat(&r, "noise").chunks(8).collect::<Vec<_>>(),
    });
    let (status, reply) = post_text(
        &format!("{}/v1/sessions/robot/act", s.base()),
        &body.to_string(),
    );
    assert_eq!(status, 200, "{reply}");
    let reply: Value = serde_json::from_str(&reply).unwrap();
    let actions: Vec<f32> = reply["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|row| row.as_array().unwrap().iter())
        .map(|v| v.as_f64().unwrap() as f32)
        .collect();
    let gap = relative_gap_of(&actions, &flat(&r, "actions"));
    assert!(gap <= TOLERANCE, "{gap}");
}

#[test]
fn grpc_act_answers_lerobots_chunk() {
    let s = serve();
    let r = lerobot_reference("smolvla");
    let image = |cam: &str| {
        let (h, w, data) = frame(&r, cam);
        pb::Image {
            height: h as u32,
            width: w as u32,
            encoding: pb::ImageEncoding::Rgb8 as i32,
            data,
        }
    };
    rt().block_on(async {
        let mut c = PolicyServiceClient::connect(format!("http://{}", s.grpc))
            .await
            .unwrap();
        let meta = c
            .get_metadata(pb::GetMetadataRequest {})
            .await
            .unwrap()
            .into_inner();
        assert_eq!(meta.variant, "smolvla");
        let req = pb::ActRequest {
            observation: Some(pb::Observation {
                images: [
                    ("top".to_string(), image("top")),
                    ("wrist".to_string(), image("wrist")),
                ]
                .into_iter()
                .collect(),
                state: flat(&r, "state_raw"),
                prompt: PROMPT.into(),
            }),
            sampler: Some(pb::SamplerOverride {
                kind: Some(Kind::EulerSteps(10)),
            }),
            reuse: Some(pb::ReuseOverride {
                enabled: false,
                rho: None,
            }),
            noise: flat(&r, "noise"),
            ..Default::default()
        };
        let reply = c.act(req).await.unwrap().into_inner();
        let actions: Vec<f32> = reply
            .actions
            .chunks(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        let gap = relative_gap_of(&actions, &flat(&r, "actions"));
        assert!(gap <= TOLERANCE, "{gap}");
    });
}

/// openpi's LIBERO layout maps `observation/image` and `observation/wrist_image` onto the
/// policy's first two cameras; the reply is the robot's 6 action values a step. (An
/// openpi observation names no sampler: the server's default is LeRobot's 10 steps here.)
#[test]
fn the_openpi_websocket_answers_lerobots_chunk() {
    use common::openpi::{binary, connect, get, infer, map, nd};
    use rmpv::Value as Mp;
    let s = serve_with(&["--sampler", "euler-10", "--no-reuse"]);
    let r = lerobot_reference("smolvla");
    let u8_frame = |cam: &str| {
        let (h, w, rgb) = frame(&r, cam);
        nd("|u1", &[h, w, 3], rgb)
    };
    let f4 = |k: &str, shape: &[usize]| {
        nd(
            "<f4",
            shape,
            flat(&r, k).iter().flat_map(|v| v.to_le_bytes()).collect(),
        )
    };
    let obs = map(vec![
        ("observation/image", u8_frame("top")),
        ("observation/wrist_image", u8_frame("wrist")),
        ("observation/state", f4("state_raw", &[5])),
        ("prompt", Mp::from(PROMPT)),
        ("noise", f4("noise", &[10, 8])),
    ]);
    rt().block_on(async {
        let mut ws = connect(&s, None).await.unwrap();
        let _meta = binary(&mut ws).await;
        let reply = infer(&mut ws, &obs).await;
        let actions = get(&reply, "actions");
        let bytes = get(actions, "data").as_slice().unwrap().to_vec();
        let values: Vec<f32> = bytes
            .chunks(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        assert_eq!(values.len(), 10 * 6, "{reply}");
        let gap = relative_gap_of(&values, &flat(&r, "actions"));
        assert!(gap <= TOLERANCE, "{gap}");
    });
}
