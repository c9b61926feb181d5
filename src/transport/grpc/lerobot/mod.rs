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

mod mapping;
mod robot;

use std::sync::Arc;
use std::time::{Duration, Instant};

use dashmap::DashMap;
use tonic::{Code, Request, Response, Status, Streaming};

use crate::engine::EngineError;
use crate::transport::act::{decode_on_pool, serve_decoded, Call};
use crate::transport::convert::invalid;
use crate::transport::listener::ConnActivity;
use crate::transport::metrics::Transport;
use crate::transport::AppState;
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
    /// An observation whose joint state is closer than this (L2) to the last one served
    /// is skipped unless `must_go`.
    pub similar_state: f32,
    /// Feature renames applied to every robot's setup before its own `rename_map`
    /// (LeRobot's robot_client sends none): `observation.images.front` → `base_0_rgb`.
    pub rename: Arc<[(String, String)]>,
}

impl Default for Options {
    /// LeRobot policy_server's defaults: 30 fps, a 2 s wait, 1.0.
    fn default() -> Self {
        Options {
            dt: 1.0 / 30.0,
            observation_wait: Duration::from_secs(2),
            similar_state: 1.0,
            rename: Arc::new([]),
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

    /// Reads one reassembled observation and offers it to the robot.
    async fn observation(
        &self,
        robot: &Robot,
        setup: Arc<Setup>,
        bytes: Vec<u8>,
    ) -> Result<(), Status> {
        let start = Instant::now();
        let mapped = setup.clone();
        let read = decode_on_pool(&self.app, move |budget| {
            let obs = pickle::observation(&bytes)?;
            let (timestamp, timestep, must_go) = (obs.timestamp, obs.timestep, obs.must_go);
            let request = mapped.request(obs, budget)?;
            // The joint state the skip rule compares is the request's own.
            let state = request.observation.state.clone();
            Ok((timestamp, timestep, must_go, state, request))
        })
        .await;
        let (timestamp, timestep, must_go, state, request) = read.map_err(|e| self.refuse(e))?;
        let pending = Pending {
            timestamp,
            timestep,
            state,
            request,
            decode: start.elapsed(),
            setup,
        };
        let offered = robot.offer(pending, must_go, self.options().similar_state);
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
            let mut cfg = pickle::policy_setup(&data)?;
            // The robot's own renames win over the server's.
            cfg.rename_map.extend(rename.iter().cloned());
            Setup::new(cfg, &model, budget.camera_slot)
        })
        .await
        .map_err(|e| self.refuse(e))?;
        // The checkpoint the robot names is reported, not loaded: this server serves the
        // model it was started with (a client-chosen string is no metric label, and is
        // logged quoted, so it cannot forge log lines).
        tracing::info!(
            session = %robot.session,
            policy_type = %setup.policy_type,
            pretrained_name_or_path = ?setup.pretrained_name_or_path,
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
        let max = self.app.max_request_bytes;
        let mut inbound = req.into_inner();
        let mut payload: Vec<u8> = Vec::new();
        let mut complete = 0usize;
        while let Some(part) = inbound.message().await.map_err(|s| match s.code() {
            Code::OutOfRange => Status::resource_exhausted(s.message()),
            _ => s,
        })? {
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
                payload.clear();
            }
            if payload.len() + part.data.len() > max {
                let e = EngineError::Overloaded(format!(
                    "an observation over {max} bytes (the server's --max-request-bytes)"
                ));
                return Err(self.refuse(e));
            }
            payload.extend_from_slice(&part.data);
            if state == TransferState::TransferEnd {
                // LeRobot marks a payload of one part END alone, without BEGIN.
                self.observation(&robot, setup.clone(), std::mem::take(&mut payload))
                    .await?;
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
            request,
            decode,
            setup,
            ..
        } = pending;
        let response = serve_decoded(&self.app, Transport::LeRobot, call, request, decode)
            .await
            .inspect_err(|_| robot.not_served(timestep))?;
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

/// The service's command-line options.
#[derive(clap::Args, Debug, Clone)]
pub struct LeRobotArgs {
    /// LeRobot robot clients: their control rate. A chunk's actions are stamped
    /// 1/fps apart, as by LeRobot's policy_server `--fps`.
    #[arg(long, env = "VLA_LEROBOT_FPS", default_value_t = 30.0, value_parser = positive_fps)]
    pub lerobot_fps: f64,
    /// LeRobot robot clients: seconds `GetActions` waits for an observation before it
    /// answers empty (policy_server's `--obs_queue_timeout`). Fractions allowed.
    #[arg(long, env = "VLA_LEROBOT_OBSERVATION_WAIT_SECS", default_value = "2",
          value_parser = crate::cli::values::positive_secs)]
    pub lerobot_observation_wait_secs: Duration,
    /// LeRobot robot clients: an observation whose joint state is within this L2
    /// distance of the last one served is skipped unless the robot marks it `must_go`
    /// (LeRobot's 1.0 suits joint angles in degrees; 0 serves every observation).
    #[arg(long, env = "VLA_LEROBOT_SIMILAR_STATE", default_value_t = 1.0,
          value_parser = crate::cli::values::non_negative_f32)]
    pub lerobot_similar_state: f32,
    /// LeRobot robot clients: `ROBOT_KEY=MODEL_KEY` (repeatable, or comma-separated in
    /// the env var): renames a robot's feature before it is matched to the model, as a
    /// `rename_map` would (LeRobot's robot_client sends none), e.g.
    /// `observation.images.front=observation.images.base_0_rgb`.
    #[arg(long = "lerobot-rename", env = "VLA_LEROBOT_RENAME", value_delimiter = ',',
          value_parser = rename_pair)]
    pub lerobot_rename: Vec<(String, String)>,
}

impl LeRobotArgs {
    pub fn options(&self) -> Options {
        Options {
            dt: 1.0 / self.lerobot_fps,
            observation_wait: self.lerobot_observation_wait_secs,
            similar_state: self.lerobot_similar_state,
            rename: self.lerobot_rename.clone().into(),
        }
    }
}

fn rename_pair(s: &str) -> Result<(String, String), String> {
    match s.split_once('=') {
        Some((from, to)) if !from.is_empty() && !to.is_empty() => Ok((from.into(), to.into())),
        _ => Err(format!("`{s}`: needs ROBOT_KEY=MODEL_KEY")),
    }
}

fn positive_fps(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|e| format!("`{s}`: {e}"))?;
    if !(v.is_finite() && v > 0.0 && v <= 10_000.0) {
        return Err(format!("`{s}`: needs a rate in (0, 10000] Hz"));
    }
    Ok(v)
}
