//! LeRobot's async-inference gRPC service (`transport.AsyncInference`, LeRobot 0.6.1), on
//! the gRPC port beside vla-serve's own API, so `python -m
//! lerobot.async_inference.robot_client --server_address=HOST:PORT` drives a robot from
//! vla-serve without a line changed on the robot's side.
//!
//! The robot calls `Ready`, sends its `RemotePolicyConfig` once, then streams pickled
//! observations and asks for actions in a loop. Each client connection is its own robot
//! and its own vla-serve session (reuse caches, RTC state, queue share), so two robots on
//! one server do not reset each other; the session is closed with the connection. Pickles
//! are read as data ([`pickle`]), never run.

pub mod pickle;

mod args;
mod mapping;
mod robot;

use std::sync::Arc;
use std::time::{Duration, Instant};

use dashmap::DashMap;
use tonic::{Code, Request, Response, Status, Streaming};

use crate::engine::{clipped, EngineError, ImageHold};
use crate::transport::act::{decode_on_pool, serve_decoded, Call};
use crate::transport::convert::invalid;
use crate::transport::listener::ConnActivity;
use crate::transport::metrics::Transport;
use crate::transport::AppState;
pub use args::{LeRobotArgs, SimilarState, AUTO_SIMILAR_FRACTION};
use mapping::Setup;
use robot::{Pending, Robot};

/// Code generated from `proto/lerobot/transport.proto`.
pub mod pb {
    tonic::include_proto!("transport");
}

use pb::async_inference_server::{AsyncInference, AsyncInferenceServer};
use pb::{Actions, Empty, TransferState};

/// The fully qualified name of the service (health reports it; the API key guards it).
pub const SERVICE_NAME: &str = "transport.AsyncInference";

/// How the service answers, from the command line.
#[derive(Debug, Clone)]
pub struct Options {
    /// Seconds between the actions of a chunk (1 / the robot's fps): action `i` is stamped
    /// the observation's time plus `i * dt`.
    pub dt: f64,
    /// How long `GetActions` waits for an observation before answering empty.
    pub observation_wait: Duration,
    /// An observation whose joint state is closer than this (L2, robot units) to the
    /// last one served is skipped unless `must_go`.
    pub similar_state: f32,
    /// Feature renames applied to every robot's setup before its own `rename_map`
    /// (LeRobot's robot_client sends none): `observation.images.front` → `base_0_rgb`.
    pub rename: Arc<[(String, String)]>,
    /// An observation sent in parts gets at most this long between two of them (the
    /// body-read timeout), so a robot cannot hold a half-sent one forever.
    pub part_timeout: Duration,
}

impl Default for Options {
    /// LeRobot policy_server's defaults: 30 fps, a 2 s wait, 1.0; 30 s between parts.
    fn default() -> Self {
        Options {
            dt: 1.0 / 30.0,
            observation_wait: Duration::from_secs(2),
            similar_state: 1.0,
            rename: Arc::new([]),
            part_timeout: Duration::from_secs(30),
        }
    }
}

/// The service, for the gRPC router.
pub fn service(app: AppState) -> AsyncInferenceServer<AsyncInferenceGrpc> {
    let max = app.max_request_bytes;
    AsyncInferenceServer::new(AsyncInferenceGrpc {
        app,
        robots: Arc::new(DashMap::new()),
    })
    .max_decoding_message_size(max)
}

pub struct AsyncInferenceGrpc {
    app: AppState,
    /// The robot of each open connection (by the listener's connection number).
    robots: Arc<DashMap<u64, Arc<Robot>>>,
}

fn connection<T>(req: &Request<T>) -> Result<ConnActivity, Status> {
    req.extensions()
        .get::<ConnActivity>()
        .cloned()
        .ok_or_else(|| Status::internal("the request came on no known connection"))
}

impl AsyncInferenceGrpc {
    fn options(&self) -> &Options {
        &self.app.lerobot
    }

    /// The robot of the request's connection.
    fn robot_of<T>(&self, req: &Request<T>) -> Result<Arc<Robot>, Status> {
        let conn = connection(req)?;
        self.robots
            .get(&conn.id())
            .map(|r| r.clone())
            .ok_or_else(|| {
                Status::failed_precondition("this connection has not called Ready: call it first")
            })
    }

    /// The robot of the request's connection, with its setup.
    fn robot<T>(&self, req: &Request<T>) -> Result<(Arc<Robot>, Arc<Setup>), Status> {
        let robot = self.robot_of(req)?;
        let setup = robot.setup().ok_or_else(|| {
            Status::failed_precondition(
                "no policy setup on this connection: call SendPolicyInstructions first",
            )
        })?;
        Ok((robot, setup))
    }

    fn refuse(&self, e: EngineError) -> Status {
        self.app.metrics.record_rejected(Transport::LeRobot, &e);
        e.into()
    }

    /// Reads one reassembled observation and offers it to the robot; `received` holds
    /// its bytes in the image budget until it is read.
    async fn observation(
        &self,
        robot: &Robot,
        setup: Arc<Setup>,
        bytes: Vec<u8>,
        received: ImageHold,
    ) -> Result<(), Status> {
        let start = Instant::now();
        let mapped = setup.clone();
        let read = decode_on_pool(&self.app, move |budget| {
            let obs = pickle::observation(bytes)?;
            let (timestamp, timestep, must_go) = (obs.timestamp, obs.timestep, obs.must_go);
            let request = mapped.request(obs, budget)?;
            // The joint state the skip rule compares is the request's own.
            let state = request.observation.state.clone();
            Ok((timestamp, timestep, must_go, state, request))
        })
        .await;
        drop(received);
        let (timestamp, timestep, must_go, state, request) = read.map_err(|e| self.refuse(e))?;
        let images: usize = request.observation.images.iter().map(|i| i.3.len()).sum();
        let pending = Pending {
            timestamp,
            timestep,
            state,
            request,
            decode: start.elapsed(),
            setup,
            images: ImageHold::default(),
        };
        // A parked observation's images count in the budget every waiting request's do.
        let engine = &self.app.engine;
        let offered = robot
            .offer(pending, must_go, self.options().similar_state, |hold| {
                engine.hold_image_bytes(hold, images)
            })
            .map_err(|e| self.refuse(e))?;
        self.app
            .metrics
            .record_lerobot_observation(offered.as_str());
        tracing::debug!(session = %robot.session, timestep, must_go, outcome = offered.as_str(), "LeRobot observation");
        Ok(())
    }
}

#[tonic::async_trait]
impl AsyncInference for AsyncInferenceGrpc {
    async fn ready(&self, req: Request<Empty>) -> Result<Response<Empty>, Status> {
        let conn = connection(&req)?;
        let robot = Robot::open(self.app.engine.clone()).map_err(|e| self.refuse(e))?;
        tracing::info!(connection = conn.id(), session = %robot.session, "LeRobot robot ready");
        // The old robot of this connection, if any, is dropped (its session closed).
        if self.robots.insert(conn.id(), Arc::new(robot)).is_none() {
            let (robots, id) = (Arc::downgrade(&self.robots), conn.id());
            conn.on_close(move || {
                if let Some(robots) = robots.upgrade() {
                    robots.remove(&id);
                }
            });
        }
        Ok(Response::new(Empty {}))
    }

    async fn send_policy_instructions(
        &self,
        req: Request<pb::PolicySetup>,
    ) -> Result<Response<Empty>, Status> {
        let robot = self.robot_of(&req)?;
        let data = req.into_inner().data;
        let model = self.app.engine.backend().metadata();
        let rename = self.options().rename.clone();
        let setup = decode_on_pool(&self.app, move |budget| {
            let mut cfg = pickle::policy_setup(data)?;
            // The robot's own renames win over the server's.
            cfg.rename_map.extend(rename.iter().cloned());
            Setup::new(cfg, &model, budget.camera_slot)
        })
        .await
        .map_err(|e| {
            // LeRobot's robot_client logs the refusal and exits 0: the server's log is
            // where its operator looks.
            tracing::warn!(session = %robot.session, error = %e.client_message(), "LeRobot policy setup refused");
            self.refuse(e)
        })?;
        let device = &self.app.engine.backend().metadata().device;
        if !setup.device.eq_ignore_ascii_case(device) && !device.starts_with(setup.device.as_str())
        {
            tracing::warn!(
                session = %robot.session,
                asked = %clipped(&setup.device, 32),
                serving = %device,
                "a LeRobot robot asks for a policy device this server does not run on; \
                 it is served on the server's (choose it at start with --device)"
            );
        }
        // The checkpoint the robot names is reported, not loaded: this server serves the
        // model it was started with (a client-chosen string is no metric label, and is
        // logged quoted, so it cannot forge log lines).
        tracing::info!(
            session = %robot.session,
            policy_type = %setup.policy_type,
            pretrained_name_or_path = ?clipped(&setup.pretrained_name_or_path, 200),
            actions_per_chunk = setup.actions_per_chunk,
            cameras = ?setup.cameras,
            state = ?setup.state_keys,
            "LeRobot policy setup"
        );
        self.app.metrics.record_lerobot_setup();
        robot.set_setup(setup);
        Ok(Response::new(Empty {}))
    }

    async fn send_observations(
        &self,
        req: Request<Streaming<pb::Observation>>,
    ) -> Result<Response<Empty>, Status> {
        let (robot, setup) = self.robot(&req)?;
        let conn = connection(&req)?;
        let max = self.app.max_request_bytes;
        let part_timeout = self.options().part_timeout;
        let mut inbound = req.into_inner();
        // What a half-received observation holds: its bytes count in the connection's
        // body budget (with the bodies being received) and in the image budget (with
        // every observation waiting), and its next part must come within the timeout.
        let mut payload: Vec<u8> = Vec::new();
        let mut on_conn = conn.body_bytes();
        let mut received = ImageHold::default();
        let mut mid = false;
        let mut complete = 0usize;
        loop {
            let next = inbound.message();
            let part = if mid {
                match tokio::time::timeout(part_timeout, next).await {
                    Ok(part) => part,
                    Err(_) => {
                        let message = format!(
                            "the next part of an observation did not come within {}s \
                             (--body-read-timeout-secs)",
                            part_timeout.as_secs_f64()
                        );
                        let e = invalid("Observation", message.clone());
                        self.app.metrics.record_rejected(Transport::LeRobot, &e);
                        return Err(Status::deadline_exceeded(message));
                    }
                }
            } else {
                next.await
            };
            let Some(part) = part.map_err(|s| match s.code() {
                Code::OutOfRange => Status::resource_exhausted(s.message()),
                _ => s,
            })?
            else {
                break;
            };
            let state = TransferState::try_from(part.transfer_state)
                .ok()
                .filter(|s| *s != TransferState::TransferUnknown)
                .ok_or_else(|| {
                    self.refuse(invalid(
                        "Observation.transfer_state",
                        format!("{} is not BEGIN, MIDDLE or END", part.transfer_state),
                    ))
                })?;
            if state == TransferState::TransferBegin {
                payload = Vec::new();
                on_conn.hold(0, max);
                received = ImageHold::default();
            }
            let len = payload.len() + part.data.len();
            if len > max {
                let e = EngineError::Overloaded(format!(
                    "an observation over {max} bytes (the server's --max-request-bytes)"
                ));
                return Err(self.refuse(e));
            }
            if !on_conn.hold(len, max) {
                let e = EngineError::Overloaded(format!(
                    "the observations and bodies being received on this connection together \
                     exceed {max} bytes (--max-request-bytes)"
                ));
                return Err(self.refuse(e));
            }
            self.app
                .engine
                .hold_image_bytes(&mut received, len)
                .map_err(|e| self.refuse(e))?;
            payload.extend_from_slice(&part.data);
            mid = state != TransferState::TransferEnd;
            if !mid {
                // LeRobot marks a payload of one part END alone, without BEGIN.
                let bytes = std::mem::take(&mut payload);
                let hold = std::mem::take(&mut received);
                on_conn.hold(0, max);
                self.observation(&robot, setup.clone(), bytes, hold).await?;
                complete += 1;
            }
        }
        if complete == 0 {
            return Err(self.refuse(invalid(
                "Observation.transfer_state",
                "the stream ended before a part marked TRANSFER_END",
            )));
        }
        Ok(Response::new(Empty {}))
    }

    async fn get_actions(&self, req: Request<Empty>) -> Result<Response<Actions>, Status> {
        let (robot, _) = self.robot(&req)?;
        let deadline = req
            .extensions()
            .get::<crate::transport::grpc::middleware::Deadline>()
            .map(|d| d.0);
        let opts = self.options();
        let wait_until = Instant::now() + opts.observation_wait;
        let wait_until = deadline.map_or(wait_until, |d| d.min(wait_until));
        let pending = tokio::select! {
            p = robot.next() => p,
            _ = tokio::time::sleep_until(wait_until.into()) => {
                // LeRobot's server answers an empty message when no observation came.
                self.app.metrics.record_lerobot_empty();
                return Ok(Response::new(Actions { data: Vec::new() }));
            }
            _ = self.app.engine.stopping() => return Err(EngineError::ShuttingDown.into()),
        };
        let call = Call {
            session: Some(&robot.session),
            deadline,
            room_until: None,
        };
        let Pending {
            timestamp,
            timestep,
            mut request,
            decode,
            setup,
            images,
            ..
        } = pending;
        // The engine holds the images from here, as any request's.
        drop(images);
        // LeRobot's messages cannot say; its timesteps do.
        request.executed = Some(robot.executed_at(timestep));
        let response = serve_decoded(&self.app, Transport::LeRobot, call, request, decode)
            .await
            .inspect_err(|_| robot.not_served(timestep))?;
        robot.chunk_served(timestep);
        let out = &response.output;
        let rows = setup.actions_per_chunk.min(out.horizon);
        let actions: Vec<pickle::TimedAction<'_>> = out
            .actions
            .chunks(out.action_dim.max(1))
            .take(rows)
            .enumerate()
            .map(|(i, action)| pickle::TimedAction {
                timestamp: timestamp + i as f64 * opts.dt,
                timestep: timestep.saturating_add(i as i64),
                action,
            })
            .collect();
        Ok(Response::new(Actions {
            data: pickle::timed_actions(&actions),
        }))
    }
}
