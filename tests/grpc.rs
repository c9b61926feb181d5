//! The gRPC API end to end: a server on ephemeral loopback ports, the `tiny` model, the
//! tonic client generated from the same proto.

mod common;

use common::{rt, TestServer};
use tonic::{Code, Request};
use vla_serve::transport::grpc::pb::{
    self, policy_service_client::PolicyServiceClient, sampler_override::Kind,
};

type Client = PolicyServiceClient<tonic::transport::Channel>;

async fn client(s: &TestServer) -> Client {
    PolicyServiceClient::connect(format!("http://{}", s.grpc))
        .await
        .unwrap()
}

fn image(seed: u8) -> pb::Image {
    pb::Image {
        height: 32,
        width: 32,
        encoding: pb::ImageEncoding::Rgb8 as i32,
        data: (0..32 * 32 * 3)
            .map(|i| (i as u8).wrapping_mul(seed))
            .collect(),
    }
}

fn act(session: &str, seed: u8) -> pb::ActRequest {
    pb::ActRequest {
        session_id: session.into(),
        observation: Some(pb::Observation {
            images: [
                ("base_0_rgb".to_string(), image(seed)),
                ("left_wrist_0_rgb".to_string(), image(seed)),
            ]
            .into_iter()
            .collect(),
            state: vec![0.1, 0.2],
            prompt: "stack the blocks".into(),
        }),
        sampler: None,
        seed: Some(7),
        reuse: None,
        llm_reuse: None,
        rtc: None,
        noise: vec![],
        executed: None,
    }
}

fn kind(r: &pb::ActResponse) -> pb::ChunkKind {
    r.reuse.as_ref().unwrap().kind()
}

#[test]
fn metadata_sessions_and_alternating_chunks() {
    let s = TestServer::start(&[]);
    rt().block_on(async {
        let mut c = client(&s).await;
        let meta = c
            .get_metadata(pb::GetMetadataRequest {})
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            (meta.model.as_str(), meta.variant.as_str()),
            ("tiny", "pi0")
        );
        assert_eq!(meta.cameras, ["base_0_rgb", "left_wrist_0_rgb"]);
        assert_eq!(
            (meta.action_horizon, meta.action_dim, meta.state_dim),
            (10, 8, 8)
        );
        assert_eq!((meta.dtype.as_str(), meta.device.as_str()), ("f32", "cpu"));
        assert_eq!(
            meta.action_steps, 10,
            "the whole chunk when the model does not say"
        );
        assert_eq!(meta.sampler, "two-step");
        let reuse = meta.reuse.unwrap();
        assert!(reuse.enabled && (reuse.rho - 0.4).abs() < 1e-6 && reuse.refresh_every == 2);

        let id = c
            .open_session(pb::OpenSessionRequest {})
            .await
            .unwrap()
            .into_inner()
            .session_id;
        let mut kinds = Vec::new();
        let mut first = None;
        for i in 0..4 {
            let r = c.act(act(&id, 3)).await.unwrap().into_inner();
            assert_eq!((r.session_id.as_str(), r.chunk_index), (id.as_str(), i));
            assert_eq!((r.horizon, r.action_dim), (10, 8));
            assert_eq!(r.actions.len(), 10 * 8 * 4, "packed f32 [H, D]");
            let t = r.timings.unwrap();
            assert!(t.total_ms >= t.vit_ms + t.llm_ms + t.action_ms && t.total_ms > 0.0);
            let batch = r.batch.unwrap();
            assert_eq!(batch.size, 1, "one client: its Act ran alone");
            assert!(batch.wait_ms >= 0.0 && batch.wait_ms <= t.queue_ms);
            kinds.push(kind(&r));
            first.get_or_insert(r);
        }
        use pb::ChunkKind::{Full, Reuse};
        assert_eq!(kinds, [Full, Reuse, Full, Reuse]);
        let first = first.unwrap();
        assert_eq!(first.reuse.unwrap().full_reason, "cold");
        // Per-request reuse: off forces a full chunk; a rho of 1 recomputes every token.
        let off = pb::ActRequest {
            reuse: Some(pb::ReuseOverride {
                enabled: false,
                rho: None,
            }),
            ..act(&id, 3)
        };
        let r = c.act(off).await.unwrap().into_inner().reuse.unwrap();
        assert_eq!((r.kind(), r.full_reason.as_str()), (Full, "reuse_disabled"));
        // A chunk without reuse keeps no cache, so the next one starts cold.
        let cold = c
            .act(act(&id, 3))
            .await
            .unwrap()
            .into_inner()
            .reuse
            .unwrap();
        assert_eq!(cold.full_reason, "cold");
        let all = pb::ActRequest {
            reuse: Some(pb::ReuseOverride {
                enabled: true,
                rho: Some(1.0),
            }),
            ..act(&id, 3)
        };
        let all = c.act(all).await.unwrap().into_inner();
        let r = all.reuse.unwrap();
        assert_eq!((r.kind(), r.tokens_recomputed), (Reuse, r.tokens_total));
        let bad = pb::ActRequest {
            reuse: Some(pb::ReuseOverride {
                enabled: true,
                rho: Some(1.5),
            }),
            ..act(&id, 3)
        };
        let e = c.act(bad).await.unwrap_err();
        assert!(e.message().contains("reuse.rho"), "{}", e.message());
        // rho 0 set explicitly is the same error as HTTP's `"reuse": 0`, not the default.
        let zero = pb::ActRequest {
            reuse: Some(pb::ReuseOverride {
                enabled: true,
                rho: Some(0.0),
            }),
            ..act(&id, 3)
        };
        let e = c.act(zero).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().contains("reuse.rho"), "{}", e.message());

        // A second session fed identical frames starts with its own full chunk and, with
        // the same seed, the same actions; the session id can come from metadata.
        let mut req = Request::new(act("", 3));
        req.metadata_mut()
            .insert("x-session-id", "robot-2".parse().unwrap());
        let other = c.act(req).await.unwrap().into_inner();
        assert_eq!((other.session_id.as_str(), kind(&other)), ("robot-2", Full));
        assert_eq!(other.actions, first.actions);

        c.close_session(pb::CloseSessionRequest {
            session_id: id.clone(),
        })
        .await
        .unwrap();
        let gone = c
            .close_session(pb::CloseSessionRequest {
                session_id: id.clone(),
            })
            .await
            .unwrap_err();
        assert_eq!(gone.code(), Code::NotFound);
        // A closed session's id starts cold again.
        let again = c.act(act(&id, 3)).await.unwrap().into_inner();
        assert_eq!((again.chunk_index, kind(&again)), (0, Full));
    });
}

#[test]
fn stream_act_keeps_order_on_one_session() {
    let s = TestServer::start(&[]);
    rt().block_on(async {
        let mut c = client(&s).await;
        // Seeds differ per request, so each answer can be matched to its request.
        let requests: Vec<pb::ActRequest> = (0..6)
            .map(|i| pb::ActRequest {
                seed: Some(100 + i),
                ..act("", 5)
            })
            .collect();
        let mut expected = Vec::new();
        for (i, r) in requests.iter().enumerate() {
            // The same requests on a unary session give the reference answers.
            let one = c
                .act(pb::ActRequest {
                    session_id: "reference".into(),
                    ..r.clone()
                })
                .await
                .unwrap()
                .into_inner();
            assert_eq!(one.chunk_index, i as u64);
            expected.push(one.actions);
        }
        let out = c
            .stream_act(tokio_stream::iter(requests))
            .await
            .unwrap()
            .into_inner();
        let got: Vec<pb::ActResponse> = tokio_stream::StreamExt::collect::<Vec<_>>(out)
            .await
            .into_iter()
            .map(Result::unwrap)
            .collect();
        assert_eq!(got.len(), 6);
        let session = &got[0].session_id;
        for (i, r) in got.iter().enumerate() {
            assert_eq!((&r.session_id, r.chunk_index), (session, i as u64));
            assert_eq!(r.actions, expected[i], "answer {i} out of order");
        }
        assert_ne!(session, "reference");

        // A stream ends with the status of a bad request.
        let bad = pb::ActRequest {
            observation: None,
            ..act("", 5)
        };
        let mut out = c
            .stream_act(tokio_stream::iter(vec![act("", 5), bad, act("", 5)]))
            .await
            .unwrap()
            .into_inner();
        assert!(out.message().await.unwrap().is_some());
        let err = out.message().await.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument);
        assert!(err.message().contains("observation"), "{}", err.message());
    });
}

/// A valid request whose `base_0_rgb` image `edit` changed.
fn with_base_image(edit: impl FnOnce(&mut pb::Image)) -> pb::ActRequest {
    let mut r = act("b", 1);
    edit(
        r.observation
            .as_mut()
            .unwrap()
            .images
            .get_mut("base_0_rgb")
            .unwrap(),
    );
    r
}

async fn expect_invalid(c: &mut Client, req: pb::ActRequest, needle: &str) {
    let e = c.act(req).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{needle}: {}", e.message());
    assert!(
        e.message().contains(needle),
        "{needle} not in {}",
        e.message()
    );
}

#[test]
fn bad_input_names_the_field_and_the_server_keeps_serving() {
    let s = TestServer::start(&[]);
    rt().block_on(async {
        let mut c = client(&s).await;
        expect_invalid(
            &mut c,
            pb::ActRequest {
                observation: None,
                ..act("b", 1)
            },
            "observation",
        )
        .await;
        let r = with_base_image(|img| img.height = 31);
        expect_invalid(&mut c, r, "images.base_0_rgb").await;
        let r = with_base_image(|img| img.encoding = pb::ImageEncoding::Jpeg as i32);
        expect_invalid(&mut c, r, "images.base_0_rgb.data").await;
        let r = with_base_image(|img| img.encoding = 9);
        expect_invalid(&mut c, r, "images.base_0_rgb.encoding").await;
        let mut r = act("b", 1);
        let o = r.observation.as_mut().unwrap();
        let img = o.images.remove("base_0_rgb").unwrap();
        o.images.insert("top".into(), img);
        expect_invalid(&mut c, r, "images.top").await;
        let mut r = act("b", 1);
        r.observation.as_mut().unwrap().images.clear();
        expect_invalid(&mut c, r, "images").await;
        let mut r = act("b", 1);
        r.observation.as_mut().unwrap().state = vec![0.0; 9];
        expect_invalid(&mut c, r, "state").await;
        let mut r = act("b", 1);
        r.observation.as_mut().unwrap().state = vec![0.0, f32::NAN];
        expect_invalid(&mut c, r, "state").await;
        let mut r = act("b", 1);
        r.sampler = Some(pb::SamplerOverride {
            kind: Some(Kind::EulerSteps(0)),
        });
        expect_invalid(&mut c, r, "sampler.euler_steps").await;

        // Over the 200 kB cap: RESOURCE_EXHAUSTED, unary and streamed.
        let big = with_base_image(|img| img.data = vec![0; 300_000]);
        assert_eq!(
            c.act(big.clone()).await.unwrap_err().code(),
            Code::ResourceExhausted
        );
        let mut out = c
            .stream_act(tokio_stream::iter(vec![big]))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            out.message().await.unwrap_err().code(),
            Code::ResourceExhausted
        );

        // Still serving, and a prompt over the token limit is truncated, not refused.
        let mut r = act("b", 1);
        r.observation.as_mut().unwrap().prompt = "x".repeat(500);
        r.sampler = Some(pb::SamplerOverride {
            kind: Some(Kind::EulerSteps(3)),
        });
        let ok = c.act(r).await.unwrap().into_inner();
        assert!(ok.prompt_truncated);
    });
}

/// Bytes that do not parse as protobuf (a length-delimited field running past the end).
struct Garbage;
impl prost::Message for Garbage {
    fn encode_raw(&self, buf: &mut impl bytes::BufMut) {
        buf.put_slice(&[0x0a, 0xff, 0x01, 0x00]);
    }
    fn merge_field(
        &mut self,
        _: u32,
        _: prost::encoding::WireType,
        _: &mut impl bytes::Buf,
        _: prost::encoding::DecodeContext,
    ) -> Result<(), prost::DecodeError> {
        unreachable!()
    }
    fn encoded_len(&self) -> usize {
        4
    }
    fn clear(&mut self) {}
}

/// One unary call straight into the gRPC router, bypassing the network and any client
/// that would enforce `grpc-timeout` itself: (grpc-status, response message).
async fn raw_call(
    router: axum::Router,
    path: &str,
    msg: &impl prost::Message,
    timeout: Option<&str>,
) -> (String, Vec<u8>) {
    let payload = msg.encode_to_vec();
    let mut body = vec![0u8];
    body.extend((payload.len() as u32).to_be_bytes());
    body.extend(payload);
    let (status, _, data) = raw_body_call(router, path, body, timeout).await;
    (status, data)
}

/// A call of `body` as sent, framing and all: (grpc-status, grpc-message, the response's
/// first message).
async fn raw_body_call(
    router: axum::Router,
    path: &str,
    body: Vec<u8>,
    timeout: Option<&str>,
) -> (String, String, Vec<u8>) {
    use http_body_util::BodyExt;
    use tower::ServiceExt;
    let mut req = axum::http::Request::post(path)
        .header("content-type", "application/grpc")
        .header("te", "trailers");
    if let Some(t) = timeout {
        req = req.header("grpc-timeout", t);
    }
    let resp = router
        .oneshot(req.body(axum::body::Body::from(body)).unwrap())
        .await
        .unwrap();
    let header = |h: &axum::http::HeaderMap, name: &str| {
        h.get(name).map(|v| v.to_str().unwrap().to_string())
    };
    let (header_status, header_message) = (
        header(resp.headers(), "grpc-status"),
        header(resp.headers(), "grpc-message"),
    );
    let collected = resp.into_body().collect().await.unwrap();
    let trailers = collected.trailers().cloned().unwrap_or_default();
    let bytes = collected.to_bytes().to_vec();
    let data = if bytes.len() > 5 {
        bytes[5..].to_vec()
    } else {
        Vec::new()
    };
    let status = header_status.or(header(&trailers, "grpc-status"));
    let message = header_message.or(header(&trailers, "grpc-message"));
    (
        status.unwrap_or_default(),
        percent_decoded(&message.unwrap_or_default()),
        data,
    )
}

/// A `grpc-message` as written (percent-encoded, as the gRPC spec has it).
fn percent_decoded(s: &str) -> String {
    let mut out = Vec::new();
    let mut bytes = s.bytes();
    while let Some(b) = bytes.next() {
        if b != b'%' {
            out.push(b);
            continue;
        }
        let hex: String = bytes.by_ref().take(2).map(char::from).collect();
        out.push(u8::from_str_radix(&hex, 16).expect("a %XX escape"));
    }
    String::from_utf8(out).unwrap()
}

#[test]
fn malformed_framing_is_refused_as_bad_input_and_counted() {
    let args = common::args(&[]);
    let engine = args.engine().unwrap();
    let app = args.app_state(engine).unwrap();
    let (_, health) = tonic_health::server::health_reporter();
    let router = vla_serve::transport::grpc::router(app.clone(), health);
    let invalid = (Code::InvalidArgument as i32).to_string();
    let cases: [(&[u8], &str, &str); 4] = [
        (&[2, 0, 0, 0, 1, 0], invalid.as_str(), "compressed flag 2"),
        (
            &[0, 0, 0, 0, 100, 1, 2, 3],
            &invalid,
            "97 bytes short of a 100-byte message",
        ),
        (&[0, 0], &invalid, "2 bytes into a 5-byte message prefix"),
        // The gRPC compression spec's code for a compressed flag on a call that
        // declares no grpc-encoding.
        (&[1, 0, 0, 0, 1, 0], "13", "no grpc-encoding"),
    ];
    let counted = || {
        let text = app.metrics.render(&app.engine);
        let series = "vla_requests_total{transport=\"grpc\",outcome=\"invalid\"}";
        text.lines()
            .find(|l| l.starts_with(series))
            .map_or(0.0, |l| l.rsplit(' ').next().unwrap().parse().unwrap())
    };
    rt().block_on(async {
        for path in [
            "/vla.v1.PolicyService/Act",
            "/vla.v1.PolicyService/StreamAct",
        ] {
            for (body, code, needle) in cases {
                let before = counted();
                let (status, message, _) =
                    raw_body_call(router.clone(), path, body.to_vec(), None).await;
                assert_eq!(status, code, "{path} {body:?}: {message}");
                assert!(
                    message.contains(needle),
                    "{path}: {needle:?} not in {message:?}"
                );
                assert_eq!(counted(), before + 1.0, "{path} {body:?} counted once");
            }
        }
        // A message that is not protobuf is counted too; a good one still works.
        let before = counted();
        let path = "/vla.v1.PolicyService/Act";
        let (status, _) = raw_call(router.clone(), path, &Garbage, None).await;
        assert_eq!(status, invalid);
        assert_eq!(counted(), before + 1.0);
        let (status, _) = raw_call(router, path, &act("framing", 2), None).await;
        assert_eq!(status, "0");
        assert_eq!(counted(), before + 1.0);
    });
}

#[test]
fn deadlines_are_honoured_before_the_model_runs() {
    let args = common::args(&[]);
    let engine = args.engine().unwrap();
    let app = args.app_state(engine).unwrap();
    let (_, health) = tonic_health::server::health_reporter();
    let router = vla_serve::transport::grpc::router(app, health);
    rt().block_on(async {
        let path = "/vla.v1.PolicyService/Act";
        let (status, _) = raw_call(router.clone(), path, &act("late", 2), Some("1n")).await;
        assert_eq!(status, (Code::DeadlineExceeded as i32).to_string());
        // The expired request never reached the model: the session is still cold.
        let (status, data) = raw_call(router.clone(), path, &act("late", 2), Some("30S")).await;
        assert_eq!(status, "0");
        let r: pb::ActResponse = prost::Message::decode(data.as_slice()).unwrap();
        assert_eq!(r.chunk_index, 0);
        let (_, data) = raw_call(router.clone(), path, &act("late", 2), None).await;
        let r: pb::ActResponse = prost::Message::decode(data.as_slice()).unwrap();
        assert_eq!(r.chunk_index, 1);
        // A message that is not protobuf at all is bad input, not an internal error.
        let (status, _) = raw_call(router, path, &Garbage, None).await;
        assert_eq!(status, (Code::InvalidArgument as i32).to_string());
    });
}

#[test]
fn api_key_health_and_reflection() {
    let s = TestServer::start(&["--api-key", "s3cret"]);
    rt().block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", s.grpc))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut c = PolicyServiceClient::new(channel.clone());
        let e = c.get_metadata(pb::GetMetadataRequest {}).await.unwrap_err();
        assert_eq!(e.code(), Code::Unauthenticated);
        assert_eq!(
            c.act(act("k", 1)).await.unwrap_err().code(),
            Code::Unauthenticated
        );
        let mut req = Request::new(act("k", 1));
        req.metadata_mut()
            .insert("authorization", "Bearer wrong".parse().unwrap());
        assert_eq!(c.act(req).await.unwrap_err().code(), Code::Unauthenticated);
        let mut req = Request::new(act("k", 1));
        req.metadata_mut()
            .insert("authorization", "Bearer s3cret".parse().unwrap());
        assert_eq!(c.act(req).await.unwrap().into_inner().chunk_index, 0);

        // Health needs no key.
        use tonic_health::pb::{
            health_check_response::ServingStatus, health_client::HealthClient, HealthCheckRequest,
        };
        let mut h = HealthClient::new(channel.clone());
        for service in ["", "vla.v1.PolicyService", "transport.AsyncInference"] {
            let r = h
                .check(HealthCheckRequest {
                    service: service.into(),
                })
                .await
                .unwrap();
            assert_eq!(r.into_inner().status(), ServingStatus::Serving);
        }

        // Reflection describes the API, so it needs the key; with it, it lists the
        // service (what grpcurl relies on).
        use tonic_reflection::pb::v1::{
            server_reflection_client::ServerReflectionClient,
            server_reflection_request::MessageRequest, server_reflection_response::MessageResponse,
            ServerReflectionRequest,
        };
        let mut refl = ServerReflectionClient::new(channel);
        let list = || ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let e = refl
            .server_reflection_info(tokio_stream::iter(vec![list()]))
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::Unauthenticated);
        let mut req = Request::new(tokio_stream::iter(vec![list()]));
        req.metadata_mut()
            .insert("authorization", "Bearer s3cret".parse().unwrap());
        let mut out = refl.server_reflection_info(req).await.unwrap().into_inner();
        let Some(MessageResponse::ListServicesResponse(list)) =
            out.message().await.unwrap().unwrap().message_response
        else {
            panic!("no service list");
        };
        let names: Vec<_> = list.service.iter().map(|s| s.name.as_str()).collect();
        assert!(names.contains(&"vla.v1.PolicyService"), "{names:?}");
        assert!(names.contains(&"transport.AsyncInference"), "{names:?}");
        assert!(names.contains(&"grpc.health.v1.Health"), "{names:?}");
    });
}

/// The README's grpcurl examples, as grpcurl would turn their JSON into protobuf (the
/// proto3 JSON mapping, from the same descriptors reflection serves), answered by the
/// server.
#[test]
fn the_readme_grpcurl_examples_are_valid_requests() {
    use prost::Message;
    use prost_reflect::{DescriptorPool, DynamicMessage};
    let readme =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md")).unwrap();
    let mut pool = DescriptorPool::decode(vla_serve::transport::grpc::FILE_DESCRIPTOR_SET).unwrap();
    pool.decode_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .unwrap();
    let examples: Vec<(String, String)> = readme
        .lines()
        .filter_map(|l| l.strip_prefix("grpcurl -plaintext -d '"))
        .map(|rest| {
            let (json, tail) = rest.split_once("' ").unwrap();
            let method = tail.split_whitespace().nth(1).unwrap();
            (json.to_string(), method.to_string())
        })
        .collect();
    assert!(examples.len() >= 2, "the README lost its grpcurl examples");
    // The README's first command serves the demo policy; its examples are for it.
    let s = TestServer::start(&["--model", "demo"]);
    for (json, method) in examples {
        let (service, name) = method.rsplit_once('/').unwrap();
        let service = pool
            .get_service_by_name(service)
            .unwrap_or_else(|| panic!("no service {service}"));
        let m = service
            .methods()
            .find(|m| m.name() == name)
            .unwrap_or_else(|| panic!("no method {method}"));
        let mut de = serde_json::Deserializer::from_str(&json);
        let msg = DynamicMessage::deserialize(m.input(), &mut de)
            .unwrap_or_else(|e| panic!("{method}: {e}"));
        if method == "vla.v1.PolicyService/Act" {
            let req = pb::ActRequest::decode(msg.encode_to_vec().as_slice()).unwrap();
            rt().block_on(async {
                let r = client(&s).await.act(req).await.unwrap().into_inner();
                assert_eq!((r.session_id.as_str(), r.horizon), ("robot-1", 10));
            });
        }
    }
}

#[test]
fn prefix_reuse_and_the_drift_rule_from_flags_and_per_request() {
    let s = TestServer::start(&[
        "--llm-reuse",
        "--drift-threshold",
        "0.5",
        "--refresh-every",
        "4",
    ]);
    rt().block_on(async {
        let mut c = client(&s).await;
        let meta = c
            .get_metadata(pb::GetMetadataRequest {})
            .await
            .unwrap()
            .into_inner();
        let r = meta.reuse.unwrap();
        assert!(r.llm_reuse);
        assert_eq!(
            (r.drift_metric.as_str(), r.drift_threshold),
            ("changed-fraction", 0.5)
        );

        let facts = |r: pb::ActResponse| r.reuse.unwrap();
        let first = facts(c.act(act("p", 3)).await.unwrap().into_inner());
        assert_eq!(first.prefix_tokens_recomputed, first.prefix_tokens_total);
        let second = facts(c.act(act("p", 3)).await.unwrap().into_inner());
        assert_eq!(second.kind(), pb::ChunkKind::Reuse);
        // The server's prefix reuse: 2 x ceil(0.4 x 64) image tokens plus the prompt's.
        let prompt = second.prefix_tokens_total - 128;
        assert_eq!(second.prefix_tokens_recomputed, 52 + prompt);
        // Switched off by the request: the whole prefix runs.
        let off = pb::ActRequest {
            llm_reuse: Some(false),
            ..act("p", 3)
        };
        let third = facts(c.act(off).await.unwrap().into_inner());
        assert_eq!(third.kind(), pb::ChunkKind::Reuse);
        assert_eq!(third.prefix_tokens_recomputed, third.prefix_tokens_total);
        // A scene cut: the drift rule refreshes the chunk.
        let cut = facts(c.act(act("p", 90)).await.unwrap().into_inner());
        assert_eq!(
            (cut.kind(), cut.full_reason.as_str()),
            (pb::ChunkKind::Full, "drift")
        );
    });
}

fn floats(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

/// `noise` is the sampler's starting point on gRPC too, flat and row-major: the same noise
/// gives bit-identical actions whatever the seed, and `Policy::infer`'s; another noise
/// another chunk; a wrong length or a value that is not finite is INVALID_ARGUMENT naming
/// `noise`, on Act and on a stream, and the server serves on.
#[test]
fn a_given_noise_decides_the_chunk_and_a_bad_one_is_refused() {
    use common::model::{test_noise, tiny_chunk};
    let s = TestServer::start(&[]);
    rt().block_on(async {
        let mut c = client(&s).await;
        let meta = c
            .get_metadata(pb::GetMetadataRequest {})
            .await
            .unwrap()
            .into_inner();
        assert_eq!(meta.noise_shape, [10, 8]);
        let (a, b) = (test_noise(3, 80), test_noise(4, 80));
        let with = |session: &str, noise: &[f32], seed| pb::ActRequest {
            noise: noise.to_vec(),
            seed: Some(seed),
            ..act(session, 3)
        };
        let first = c.act(with("g1", &a, 7)).await.unwrap().into_inner();
        let second = c.act(with("g2", &a, 8)).await.unwrap().into_inner();
        assert_eq!(first.actions, second.actions, "the noise, not the seed");
        let other = c.act(with("g3", &b, 7)).await.unwrap().into_inner();
        assert_ne!(other.actions, first.actions);

        let img = image(3).data;
        let obs = vla_serve::model::OwnedObservation {
            images: vec![
                ("base_0_rgb".into(), 32, 32, img.clone()),
                ("left_wrist_0_rgb".into(), 32, 32, img),
            ],
            state: vec![0.1, 0.2],
            prompt: "stack the blocks".into(),
        };
        let here = tiny_chunk(&obs, &s.engine.config().defaults, &a);
        assert_eq!(
            floats(&first.actions),
            here,
            "the server's chunk is Policy::infer's"
        );

        let mut nan = a.clone();
        nan[79] = f32::NAN;
        let longer = [a.clone(), vec![0.0]].concat();
        for (noise, needle) in [
            (&a[..79], "expected 10 x 8 = 80 values"),
            (&longer[..], "got 81"),
            (&nan[..], "value 79 (row 9, column 7) is NaN"),
        ] {
            let e = c.act(with("bad", noise, 7)).await.unwrap_err();
            assert_eq!(e.code(), Code::InvalidArgument, "{}", e.message());
            let m = e.message();
            assert!(
                m.starts_with("invalid noise: ") && m.contains(needle),
                "{m}"
            );
        }
        // A stream ends with the error, as for any bad request.
        let (tx, rx) = tokio::sync::mpsc::channel(2);
        let mut replies = c
            .stream_act(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
            .unwrap()
            .into_inner();
        tx.send(with("st", &a, 1)).await.unwrap();
        let streamed = replies.message().await.unwrap().unwrap();
        assert_eq!(streamed.actions, first.actions);
        tx.send(with("st", &a[..8], 1)).await.unwrap();
        let e = replies.message().await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument);
        assert!(e.message().starts_with("invalid noise"), "{}", e.message());

        let again = c.act(with("g1", &a, 9)).await.unwrap().into_inner();
        assert_eq!(again.chunk_index, 1);
    });
}

/// A LeRobot pi0.5 served over gRPC, sent the raw observation and the noise LeRobot's
/// `predict_action_chunk(batch, noise=...)` was given (flat), answers LeRobot's chunk
/// within the parity tests' tolerance.
#[test]
fn a_lerobot_pi05_answers_lerobots_chunk_for_lerobots_noise() {
    use common::model::{lerobot_fixtures, lerobot_reference, relative_gap_of};
    let fixtures = lerobot_fixtures();
    let (model, tokenizer) = (fixtures.join("pi05"), fixtures.join("tokenizer.json"));
    let s = TestServer::start(&[
        "--model",
        model.to_str().unwrap(),
        "--tokenizer",
        tokenizer.to_str().unwrap(),
    ]);
    let r = lerobot_reference("pi05");
    let flat = |k: &str| -> Vec<f32> { r[k].flatten_all().unwrap().to_vec1().unwrap() };
    let image = |k: &str| pb::Image {
        height: 32,
        width: 32,
        encoding: pb::ImageEncoding::Rgb8 as i32,
        data: r[k].flatten_all().unwrap().to_vec1().unwrap(),
    };
    rt().block_on(async {
        let mut c = client(&s).await;
        let meta = c
            .get_metadata(pb::GetMetadataRequest {})
            .await
            .unwrap()
            .into_inner();
        let noise_dims: Vec<u32> = r["noise"].dims().iter().map(|&d| d as u32).collect();
        assert_eq!(meta.noise_shape, noise_dims);
        assert!(
            meta.action_dim < meta.noise_shape[1],
            "the robot's dim is padded"
        );
        let req = pb::ActRequest {
            observation: Some(pb::Observation {
                images: [
                    ("top".to_string(), image("image_0")),
                    ("wrist".to_string(), image("image_1")),
                ]
                .into_iter()
                .collect(),
                state: flat("state_raw"),
                prompt: "pick up the cube".into(),
            }),
            sampler: Some(pb::SamplerOverride {
                kind: Some(Kind::EulerSteps(10)),
            }),
            reuse: Some(pb::ReuseOverride {
                enabled: false,
                rho: None,
            }),
            noise: flat("noise"),
            ..Default::default()
        };
        let reply = c.act(req).await.unwrap().into_inner();
        let gap = relative_gap_of(&floats(&reply.actions), &flat("actions_robot"));
        assert!(gap <= 1e-4, "{gap}");
    });
}
