//! LeRobot's async-inference service under the bounds every transport has, end to end on
//! ephemeral ports with the demo policy: observations sent in parts count in the
//! connection's body budget and must come whole within the body-read timeout, and an
//! observation parked until its robot asks for actions counts in the image budget.
//! (LeRobot's own RobotClient against the service: `tests/lerobot_client/`.)

mod common;

use std::time::Duration;

use common::{rt, TestServer};
use tonic::transport::Channel;
use tonic::Code;
use vla_serve::transport::grpc::lerobot::pb::{
    self, async_inference_client::AsyncInferenceClient, TransferState,
};

type Client = AsyncInferenceClient<Channel>;

/// The demo policy's robot: four motors, two cameras (6 x 8 here).
const MOTORS: [&str; 4] = ["x", "y", "z", "grip"];
const CAMERAS: [&str; 2] = ["scene", "wrist"];

/// A whole observation of the demo's robot: its cameras decode to 288 bytes.
fn whole(timestep: u8) -> Vec<pb::Observation> {
    let obs =
        common::pickle::observation(timestep, &MOTORS, &[0.0, 0.0, 0.1, 0.0], &CAMERAS, (6, 8));
    vec![part(TransferState::TransferEnd, obs)]
}

/// A robot on its own connection, ready and set up.
async fn robot(s: &TestServer) -> Client {
    let channel = Channel::from_shared(format!("http://{}", s.grpc))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut c = AsyncInferenceClient::new(channel);
    c.ready(pb::Empty {}).await.unwrap();
    c.send_policy_instructions(pb::PolicySetup {
        data: common::pickle::setup(&MOTORS, &CAMERAS, 6, 8),
    })
    .await
    .unwrap();
    c
}

fn part(state: TransferState, data: Vec<u8>) -> pb::Observation {
    pb::Observation {
        transfer_state: state as i32,
        data,
    }
}

/// Sends `parts` as one SendObservations stream; the status it ends with.
async fn send(c: &mut Client, parts: Vec<pb::Observation>) -> Result<(), tonic::Status> {
    c.send_observations(tokio_stream::iter(parts))
        .await
        .map(|_| ())
}

fn demo(extra: &[&str]) -> TestServer {
    let mut args = vec!["--model", "demo", "--lerobot-similar-state", "0"];
    args.extend_from_slice(extra);
    TestServer::start(&args)
}

#[test]
fn observations_in_parts_share_the_connections_body_budget() {
    // 200 kB a connection: a stream holding 150 kB of an unfinished observation leaves no
    // room for a second one on the same connection.
    let s = demo(&["--max-request-bytes", "200000"]);
    rt().block_on(async {
        let mut c = robot(&s).await;
        // The first stream's part must be in before the second starts: whichever stream
        // comes second is refused, so a first one refused (it lost the race) is retried.
        let mut refused = None;
        for _ in 0..20 {
            let (tx, rx) = tokio::sync::mpsc::channel(4);
            tx.send(part(TransferState::TransferBegin, vec![1; 150_000]))
                .await
                .unwrap();
            let mut first = c.clone();
            let held = tokio::spawn(async move {
                first
                    .send_observations(tokio_stream::wrappers::ReceiverStream::new(rx))
                    .await
            });
            tokio::time::sleep(Duration::from_millis(200)).await;
            let second = send(
                &mut c,
                vec![part(TransferState::TransferBegin, vec![2; 150_000])],
            )
            .await;
            let first_open = !held.is_finished();
            // Once the first one ends, its bytes are freed.
            tx.send(part(TransferState::TransferEnd, Vec::new()))
                .await
                .unwrap();
            drop(tx);
            let _ = held.await.unwrap();
            match second {
                Err(st) if st.code() == Code::ResourceExhausted && first_open => {
                    refused = Some(st);
                    break;
                }
                _ => continue,
            }
        }
        let st = refused.expect("a second unfinished observation on the connection is refused");
        assert!(
            st.message().contains("--max-request-bytes"),
            "{}",
            st.message()
        );
        // With the first one over, a whole observation goes through.
        send(&mut c, whole(1)).await.unwrap();
    });
}

#[test]
fn an_observation_must_come_whole_within_the_body_read_timeout() {
    let s = demo(&["--body-read-timeout-secs", "1"]);
    rt().block_on(async {
        let mut c = robot(&s).await;
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        tx.send(part(TransferState::TransferBegin, vec![1; 1000]))
            .await
            .unwrap();
        let started = std::time::Instant::now();
        let st = tokio::time::timeout(
            Duration::from_secs(20),
            c.send_observations(tokio_stream::wrappers::ReceiverStream::new(rx)),
        )
        .await
        .expect("cut, not left open")
        .unwrap_err();
        assert_eq!(st.code(), Code::DeadlineExceeded, "{}", st.message());
        assert!(
            st.message().contains("--body-read-timeout-secs"),
            "{}",
            st.message()
        );
        assert!(started.elapsed() >= Duration::from_millis(900));
        drop(tx);
        // Between observations a robot may pause as long as it likes: a stream that sent
        // a whole one and waits is not cut.
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        for p in whole(1) {
            tx.send(p).await.unwrap();
        }
        let mut open = c.clone();
        let stream = tokio::spawn(async move {
            open.send_observations(tokio_stream::wrappers::ReceiverStream::new(rx))
                .await
        });
        tokio::time::sleep(Duration::from_millis(1500)).await;
        assert!(
            !stream.is_finished(),
            "a pause between observations is not cut"
        );
        drop(tx);
        stream.await.unwrap().unwrap();
    });
}

#[test]
fn a_parked_observation_holds_its_images_in_the_image_budget() {
    // The two cameras decode to 288 bytes: one KiB unit of a one-unit budget.
    let s = demo(&[
        "--max-queued-image-bytes",
        "1024",
        "--max-decoded-bytes",
        "1024",
    ]);
    rt().block_on(async {
        let (mut a, mut b) = (robot(&s).await, robot(&s).await);
        // Robot a's observation waits for a GetActions it never sends...
        send(&mut a, whole(1)).await.unwrap();
        // ...so robot b's finds the budget taken.
        let st = send(&mut b, whole(1)).await.unwrap_err();
        assert_eq!(st.code(), Code::ResourceExhausted, "{}", st.message());
        assert!(
            st.message().contains("--max-queued-image-bytes"),
            "{}",
            st.message()
        );
        // Once a's is served, b's fits.
        let actions = a.get_actions(pb::Empty {}).await.unwrap().into_inner();
        assert!(!actions.data.is_empty());
        send(&mut b, whole(2)).await.unwrap();
        let actions = b.get_actions(pb::Empty {}).await.unwrap().into_inner();
        assert!(!actions.data.is_empty());
    });
}

#[test]
fn lerobot_timesteps_tell_the_warm_start_sampler_how_far_the_robot_got() {
    // LeRobot's messages carry no `executed`; the observations' timesteps say it (the
    // chunk for timestep 0 has its action i at timestep i).
    let s = demo(&["--sampler", "warm-1"]);
    rt().block_on(async {
        let mut c = robot(&s).await;
        for timestep in [0, 3, 5] {
            send(&mut c, whole(timestep)).await.unwrap();
            let actions = c.get_actions(pb::Empty {}).await.unwrap().into_inner();
            assert!(!actions.data.is_empty(), "timestep {timestep}");
        }
    });
    let mut r = ureq::get(&format!("{}/metrics", s.base())).call().unwrap();
    let text = r.body_mut().read_to_string().unwrap();
    for (outcome, n) in [("warm", 2), ("no_previous_chunk", 1)] {
        let line = format!("vla_warm_start_chunks_total{{outcome=\"{outcome}\"}} {n}");
        assert!(text.contains(&line), "no `{line}` in\n{text}");
    }
}
