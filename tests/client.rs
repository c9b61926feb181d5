//! The Rust client (`clients/rust`) and the `vla-load` load tester against an
//! in-process server.

mod common;

use common::{rt, TestServer};
use std::time::Duration;
use vla_client::load::{FrameSource, LoadConfig};
use vla_client::{Client, ClientConfig, ClientError, Image, Observation, Sampler};

fn observation(seed: u8) -> Observation {
    let frame: Vec<u8> = (0..32 * 32 * 3)
        .map(|i| (i as u8).wrapping_mul(seed))
        .collect();
    Observation::new("pick up the cube")
        .image("base_0_rgb", Image::rgb8(32, 32, &frame))
        .image(
            "left_wrist_0_rgb",
            Image::jpeg_from_rgb8(32, 32, &frame, 90).unwrap(),
        )
        .state(&[0.1, 0.2])
        .seed(9)
}

#[test]
fn sessions_act_and_the_control_loop() {
    let s = TestServer::start(&[]);
    rt().block_on(async {
        let client = Client::connect(ClientConfig::new(format!("http://{}", s.grpc)))
            .await
            .unwrap();
        let meta = client.metadata().await.unwrap();
        assert_eq!((meta.model.as_str(), meta.action_horizon), ("tiny", 10));

        let mut session = client.session(None).await.unwrap();
        let a = session.act(&observation(3)).await.unwrap();
        let b = session.act(&observation(3)).await.unwrap();
        assert_eq!(
            (a.chunk_index, a.is_reuse(), b.chunk_index, b.is_reuse()),
            (0, false, 1, true)
        );
        assert_eq!((a.horizon, a.action_dim, a.action(9).len()), (10, 8, 8));

        // An evicted (here: closed) session simply starts cold on the next Act.
        let id = session.id().to_string();
        client.close_session(&id).await.unwrap();
        let c = session.act(&observation(3)).await.unwrap();
        assert_eq!((c.chunk_index, c.is_reuse()), (0, false));
        assert!(matches!(session.clone().close().await, Ok(())));
        assert!(matches!(
            client.close_session(&id).await,
            Err(ClientError::NotFound(_))
        ));

        // Typed errors carry the server's message.
        let bad = Observation::new("x").image("nope", Image::rgb8(2, 2, &[0; 12]));
        match client.act("e", &bad).await {
            Err(ClientError::InvalidArgument(m)) => assert!(m.contains("images.nope"), "{m}"),
            other => panic!("expected InvalidArgument, got {other:?}"),
        }

        // The control loop: one stream, one session, chunks in order.
        let mut lp = client.control_loop(None).await.unwrap();
        for i in 0..4 {
            let r = lp
                .step(&observation(5).sampler(Sampler::Euler(3)))
                .await
                .unwrap();
            assert_eq!(r.chunk_index, i);
        }
        let sid = lp.session_id().unwrap().to_string();
        // The stream's session is an ordinary one: unary Acts continue it.
        let next = client.act(&sid, &observation(5)).await.unwrap();
        assert_eq!(next.chunk_index, 4);
    });
}

/// `Observation::noise` sends the sampler's initial noise: the same noise gives the same
/// chunk whatever the seed, and one of another length is INVALID_ARGUMENT naming `noise`.
#[test]
fn an_observations_noise_decides_the_chunk() {
    let s = TestServer::start(&[]);
    rt().block_on(async {
        let client = Client::connect(ClientConfig::new(format!("http://{}", s.grpc)))
            .await
            .unwrap();
        let meta = client.metadata().await.unwrap();
        assert_eq!(meta.noise_shape, [10, 8]);
        let noise = common::model::test_noise(7, 80);
        let a = client
            .act("n1", &observation(3).seed(1).noise(&noise))
            .await
            .unwrap();
        let b = client
            .act("n2", &observation(3).seed(2).noise(&noise))
            .await
            .unwrap();
        assert_eq!(a.actions, b.actions);
        let seeded = client.act("n3", &observation(3).seed(1)).await.unwrap();
        assert_ne!(seeded.actions, a.actions);
        match client.act("n4", &observation(3).noise(&noise[..40])).await {
            Err(ClientError::InvalidArgument(m)) => {
                assert!(m.starts_with("invalid noise: expected 10 x 8"), "{m}")
            }
            other => panic!("expected InvalidArgument, got {other:?}"),
        }
    });
}

#[test]
fn an_unreachable_server_is_a_connect_error_after_retries_and_the_api_key_is_sent() {
    rt().block_on(async {
        // Nothing listens on port 9 of loopback (discard), so every attempt is refused.
        let cfg = ClientConfig::new("http://127.0.0.1:9").retries(2);
        let client = Client::connect(cfg).await.unwrap();
        let e = client.metadata().await.unwrap_err();
        assert!(e.is_transient(), "{e:?}");
        assert!(matches!(
            Client::connect(ClientConfig::new("not a url")).await,
            Err(ClientError::Connect(_))
        ));
    });
    let s = TestServer::start(&["--api-key", "k3y"]);
    rt().block_on(async {
        let url = format!("http://{}", s.grpc);
        let without = Client::connect(ClientConfig::new(url.clone()))
            .await
            .unwrap();
        assert!(matches!(
            without.metadata().await,
            Err(ClientError::Unauthenticated(_))
        ));
        let with = Client::connect(
            ClientConfig::new(url)
                .api_key("k3y")
                .timeout(Duration::from_secs(30)),
        )
        .await
        .unwrap();
        assert_eq!(with.metadata().await.unwrap().model, "tiny");
    });
}

#[test]
fn vla_load_runs_four_sessions_with_reuse_chunks() {
    let s = TestServer::start(&[]);
    let dir = tempfile::tempdir().unwrap();
    for (transport, stream) in [("unary", false), ("stream", true)] {
        let mut cfg = LoadConfig::new(format!("http://{}", s.grpc));
        cfg.sessions = 4;
        cfg.duration = Some(Duration::from_secs(2));
        cfg.requests = Some(6);
        cfg.stream = stream;
        cfg.shared_channel = stream;
        cfg.frames = FrameSource::Synthetic {
            change_fraction: 0.3,
            seed: 4,
        };
        let report = rt().block_on(vla_client::load::run(&cfg)).unwrap();
        assert_eq!(report.requests, 24, "{transport}: 4 sessions x 6 requests");
        assert_eq!(report.ok, 24, "{transport}: {:?}", report.errors);
        assert_eq!(report.full_chunks + report.reuse_chunks, 24);
        assert_eq!(
            report.reuse_chunks, 12,
            "{transport}: every second chunk reuses"
        );
        assert!(report.reuse_token_ratio > 0.0 && report.reuse_token_ratio < 1.0);
        assert!(report.per_session.iter().all(|p| p.ok == 6));
        assert!(report.latency_ms.p50 > 0.0 && report.latency_ms.max >= report.latency_ms.p99);
        assert!(report.server_mean_ms["total"] > 0.0);
        assert!((1.0..=4.0).contains(&report.mean_batch_size));
        let md = report.markdown();
        assert!(
            md.contains("| total FPS |")
                && md.contains("| vit |")
                && md.contains("server batch size"),
            "{md}"
        );
        let svg = dir.path().join(format!("{transport}.svg"));
        vla_client::load::write_svg(&report, &svg).unwrap();
        let text = std::fs::read_to_string(&svg).unwrap();
        assert!(text.starts_with("<svg") && text.contains("client latency over time"));
    }
    // Sessions were closed at the end of each run.
    assert_eq!(s.engine.stats().store.sessions, 0);

    // Open loop at a rate: every request still answered, deadlines counted.
    let mut cfg = LoadConfig::new(format!("http://{}", s.grpc));
    cfg.sessions = 2;
    cfg.rate_hz = Some(20.0);
    cfg.duration = Some(Duration::from_millis(600));
    cfg.requests = None;
    let report = rt().block_on(vla_client::load::run(&cfg)).unwrap();
    assert!(report.ok >= 2, "{:?}", report.errors);
    assert!(report.mode.contains("20 Hz"));
}

/// Four robots against a server that holds a batch open: their Acts run as batches, and
/// the load tester reports it.
#[test]
fn vla_load_reports_the_batches_its_sessions_ran_in() {
    let s = TestServer::start(&["--batch-wait-ms", "200", "--max-batch", "4"]);
    let mut cfg = LoadConfig::new(format!("http://{}", s.grpc));
    cfg.sessions = 4;
    cfg.requests = Some(3);
    cfg.duration = Some(Duration::from_secs(30));
    let report = rt().block_on(vla_client::load::run(&cfg)).unwrap();
    assert_eq!(report.ok, 12, "{:?}", report.errors);
    assert!(report.mean_batch_size > 1.5, "{}", report.mean_batch_size);
    let sizes = report
        .samples
        .iter()
        .filter_map(|s| s.server.map(|v| v.batch_size));
    assert!(sizes.clone().all(|n| (1..=4).contains(&n)));
    let waits = report
        .samples
        .iter()
        .filter_map(|s| s.server.map(|v| v.batch_wait_ms));
    assert!(waits.clone().all(|w| (0.0..=1000.0).contains(&w)));
    assert!(report.server_mean_ms["batch_wait"] > 0.0);
}

#[test]
fn robots_executing_their_chunks_see_smaller_jumps_with_real_time_chunking() {
    let s = TestServer::start(&[]);
    let run = |guidance: bool| {
        let mut cfg = LoadConfig::new(format!("http://{}", s.grpc));
        cfg.sessions = 2;
        cfg.duration = None;
        cfg.requests = Some(12);
        cfg.execute_hz = Some(50.0);
        cfg.rtc_guidance = guidance;
        rt().block_on(vla_client::load::run(&cfg)).unwrap()
    };
    let (on, off) = (run(true), run(false));
    for (r, status) in [(&on, "guided"), (&off, "measured")] {
        assert_eq!(r.ok, 24, "{:?}", r.errors);
        // Every chunk after a session's first switches from a committed one.
        let switched = r
            .samples
            .iter()
            .filter(|s| s.rtc.as_ref().is_some_and(|x| x.status == status));
        assert_eq!(switched.count(), 22, "{status}");
        let cold = r
            .samples
            .iter()
            .filter(|s| s.rtc.as_ref().is_some_and(|x| x.status == "cold"));
        assert_eq!(cold.count(), 2);
        assert!(r.mode.contains("50 Hz"), "{}", r.mode);
    }
    let (g, m) = (on.boundary_jump["guided"], off.boundary_jump["measured"]);
    assert!(g.p50 < 0.25 * m.p50, "guided p50 {} vs {}", g.p50, m.p50);
    assert!(g.p99 < 0.25 * m.p99, "guided p99 {} vs {}", g.p99, m.p99);
    assert!(on.markdown().contains("boundary jump (guided)"));
}

#[test]
fn the_action_broker_switches_where_the_robot_is_and_guidance_shrinks_the_jump() {
    let s = TestServer::start(&[]);
    let img = vec![5u8; 32 * 32 * 3];
    let observe = || {
        Observation::new("stack the blocks")
            .image("base_0_rgb", Image::rgb8(32, 32, &img))
            .state(&[0.1])
    };
    let run = |guidance: bool| {
        rt().block_on(async {
            let client = Client::connect(ClientConfig::new(format!("http://{}", s.grpc)))
                .await
                .unwrap();
            let mut broker = vla_client::ActionBroker::new(client, format!("b-{guidance}"), 50.0)
                .unwrap()
                .replan_every(5)
                .guidance(guidance);
            for _ in 0..45 {
                assert_eq!(broker.action(observe).await.unwrap().len(), 8);
            }
            broker.switches
        })
    };
    let median = |switches: &[vla_client::Switch]| {
        let mut j: Vec<f32> = switches
            .iter()
            .filter_map(|s| s.rtc.as_ref().and_then(|r| r.boundary_jump))
            .collect();
        j.sort_by(f32::total_cmp);
        j[j.len() / 2]
    };
    let (on, off) = (run(true), run(false));
    assert!(on.len() >= 5, "{} switches", on.len());
    for s in &on {
        assert_eq!(s.executed, 5, "{s:?}");
        let rtc = s.rtc.as_ref().unwrap();
        assert_eq!((rtc.status.as_str(), rtc.executed), ("guided", 5));
        assert!(s.meanwhile < 10);
    }
    assert!(off
        .iter()
        .all(|s| s.rtc.as_ref().unwrap().status == "measured"));
    let (g, u) = (median(&on), median(&off));
    assert!(g < 0.25 * u, "guided median jump {g} against {u}");
    assert!(vla_client::ActionBroker::new(
        rt().block_on(Client::connect(ClientConfig::new("http://127.0.0.1:1")))
            .unwrap(),
        "x",
        0.0
    )
    .is_err());
}

#[test]
fn the_client_reconnects_with_backoff_when_the_server_comes_back() {
    let mut first = TestServer::start(&[]);
    let grpc = first.grpc;
    let rt = rt();
    let cfg = ClientConfig {
        retries: 30,
        backoff: Duration::from_millis(20),
        max_backoff: Duration::from_millis(200),
        ..ClientConfig::new(format!("http://{grpc}"))
    };
    let client = rt.block_on(async {
        let client = Client::connect(cfg).await.unwrap();
        for i in 0..2 {
            let r = client.act("robot", &observation(2)).await.unwrap();
            assert_eq!(r.chunk_index, i);
        }
        client
    });
    // The server goes away; a new one comes up on the same port a little later.
    first.wait().unwrap();
    drop(first);
    let addr = grpc.to_string();
    let restarted = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(300));
        TestServer::start(&["--grpc-addr", &addr])
    });
    // The call retries through the outage and lands on the new server: cold again.
    let r = rt.block_on(client.act("robot", &observation(2))).unwrap();
    assert_eq!((r.chunk_index, r.is_reuse()), (0, false));
    drop(restarted.join().unwrap());
}
