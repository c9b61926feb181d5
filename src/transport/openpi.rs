//! openpi's observation and result dicts (msgpack-numpy), mapped to the engine's Act.
//!
//! Robot scripts written for openpi send their embodiment's keys (LIBERO, DROID, ALOHA);
//! the mapping turns them into the model's cameras and state, and trims the action chunk
//! to the embodiment's action dimension, as openpi's output transforms do.

use rmpv::Value;

use super::convert::invalid;
use super::msgpack::{self, f32_array, str_map};
use crate::engine::{ActRequest, ActResponse, EngineError};
use crate::model::config::camera_answers_to;
use crate::model::{ModelMetadata, OwnedObservation, RtcFacts, WarmFacts};
use crate::transport::wire::WireName;

/// Which observation layout the websocket and msgpack bodies expect.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Layout {
    /// Detected per observation from its camera keys.
    Auto,
    Libero,
    Droid,
    Aloha,
}

/// One embodiment's keys. Cameras name a model camera slot by position (0 = base,
/// 1 = left wrist, 2 = right wrist), which is pi0's camera order.
struct Builtin {
    name: &'static str,
    cameras: &'static [(&'static str, usize)],
    state: &'static [&'static str],
    action_dim: usize,
}

const BUILTINS: [(Layout, Builtin); 3] = [
    (
        Layout::Libero,
        Builtin {
            name: "LIBERO",
            cameras: &[("observation/image", 0), ("observation/wrist_image", 1)],
            state: &["observation/state"],
            action_dim: 7,
        },
    ),
    (
        Layout::Droid,
        Builtin {
            name: "DROID",
            cameras: &[
                ("observation/exterior_image_1_left", 0),
                ("observation/wrist_image_left", 1),
            ],
            state: &["observation/joint_position", "observation/gripper_position"],
            action_dim: 8,
        },
    ),
    (
        Layout::Aloha,
        Builtin {
            name: "ALOHA",
            cameras: &[
                ("images/cam_high", 0),
                ("images/cam_left_wrist", 1),
                ("images/cam_right_wrist", 2),
            ],
            state: &["state"],
            action_dim: 14,
        },
    ),
];

/// A layout resolved against the loaded model's cameras.
#[derive(Debug, Clone)]
struct Resolved {
    name: String,
    /// (observation key, model camera); keys for cameras the model lacks are dropped.
    cameras: Vec<(String, String)>,
    state: Vec<String>,
    action_dim: usize,
}

/// Settings of the openpi mapping, from the command line.
#[derive(Debug, Clone)]
pub struct MappingOptions {
    pub layout: Layout,
    /// `KEY=CAMERA` pairs; when given they replace the built-in layouts.
    pub cameras: Vec<String>,
    /// State keys, concatenated in order (with custom cameras).
    pub state: Vec<String>,
    /// Trims actions to this many dims; 0 keeps the layout's (or, custom, the model's).
    pub action_dim: usize,
}

impl Default for MappingOptions {
    fn default() -> Self {
        Self {
            layout: Layout::Auto,
            cameras: Vec::new(),
            state: Vec::new(),
            action_dim: 0,
        }
    }
}

/// What an answer to one openpi observation needs beside the request.
#[derive(Debug, Clone)]
pub struct OpenpiRequest {
    /// Actions are trimmed to this many dims (the embodiment's).
    pub action_dim: usize,
    /// (the model's field, the client's key it came from): `images.base_0_rgb` from
    /// `observation/image`, `state` from `observation/state`.
    keys: Vec<(String, String)>,
}

impl OpenpiRequest {
    /// `err` with its field named by the client's key, as the robot script wrote it
    /// (`observation/image.shape` rather than the model's `images.base_0_rgb.shape`).
    pub fn in_client_keys(&self, err: EngineError) -> EngineError {
        let EngineError::InvalidInput { field, message } = err else {
            return err;
        };
        let renamed = self.keys.iter().find_map(|(model, client)| {
            let rest = field.strip_prefix(model.as_str())?;
            (rest.is_empty() || rest.starts_with(['.', '['])).then(|| format!("{client}{rest}"))
        });
        EngineError::InvalidInput {
            field: renamed.unwrap_or(field),
            message,
        }
    }
}

/// How openpi observation dicts map onto the model.
#[derive(Debug, Clone)]
pub struct OpenpiMapping {
    layouts: Vec<Resolved>,
}

impl OpenpiMapping {
    pub fn new(opts: &MappingOptions, model: &ModelMetadata) -> Result<Self, String> {
        if opts.action_dim > model.action_dim {
            return Err(format!(
                "openpi action dim {} is over the model's {}",
                opts.action_dim, model.action_dim
            ));
        }
        let trim = |dim: usize| match opts.action_dim {
            0 => dim.min(model.action_dim),
            n => n,
        };
        let layouts = if !opts.cameras.is_empty() {
            let mut cameras = Vec::new();
            for pair in &opts.cameras {
                let (key, cam) = pair
                    .split_once('=')
                    .ok_or_else(|| format!("openpi camera `{pair}` is not KEY=CAMERA"))?;
                // A LeRobot camera `observation.images.X` may be named `X`.
                let Some(cam) = model.cameras.iter().find(|c| camera_answers_to(c, cam)) else {
                    return Err(format!(
                        "openpi camera `{cam}` is not one of the model's ({})",
                        model.cameras.join(", ")
                    ));
                };
                cameras.push((key.to_string(), cam.clone()));
            }
            vec![Resolved {
                name: "custom".into(),
                cameras,
                state: opts.state.clone(),
                action_dim: trim(model.action_dim),
            }]
        } else {
            BUILTINS
                .iter()
                .filter(|(l, _)| opts.layout == Layout::Auto || opts.layout == *l)
                .map(|(_, b)| Resolved {
                    name: b.name.into(),
                    cameras: b
                        .cameras
                        .iter()
                        .filter_map(|&(k, slot)| {
                            model.cameras.get(slot).map(|c| (k.to_string(), c.clone()))
                        })
                        .collect(),
                    state: b.state.iter().map(|s| s.to_string()).collect(),
                    action_dim: trim(b.action_dim),
                })
                .collect()
        };
        Ok(Self { layouts })
    }

    /// An openpi observation dict to an Act request, and how to answer it.
    pub fn request(&self, obs: &Value) -> Result<(ActRequest, OpenpiRequest), EngineError> {
        if !matches!(obs, Value::Map(_)) || msgpack::is_ndarray(obs) {
            return Err(invalid("observation", "expected a map of observation keys"));
        }
        let get = |key: &str| msgpack::lookup(obs, key);
        let layout = self
            .layouts
            .iter()
            .find(|l| l.cameras.iter().any(|(k, _)| get(k).is_some()))
            .ok_or_else(|| self.no_camera(obs))?;
        let mut images = Vec::new();
        let mut keys = Vec::new();
        for (key, camera) in &layout.cameras {
            let Some(v) = get(key) else { continue };
            let arr = msgpack::ndarray(v, key)?;
            let (h, w, data) = arr.view(key)?.to_rgb8(key)?;
            images.push((camera.clone(), h, w, data));
            keys.push((format!("images.{camera}"), key.clone()));
        }
        let state_keys: Vec<&str> = layout
            .state
            .iter()
            .filter(|k| get(k).is_some())
            .map(String::as_str)
            .collect();
        if !state_keys.is_empty() {
            keys.push(("state".into(), state_keys.join(" + ")));
        }
        let mut state = Vec::new();
        for key in &layout.state {
            if let Some(v) = get(key) {
                state.extend(msgpack::floats(v, key)?);
            }
        }
        let prompt = match get("prompt") {
            None | Some(Value::Nil) => String::new(),
            Some(Value::String(s)) => s
                .as_str()
                .ok_or_else(|| invalid("prompt", "not valid UTF-8"))?
                .to_string(),
            Some(_) => return Err(invalid("prompt", "expected a string")),
        };
        let req = ActRequest {
            observation: OwnedObservation {
                images,
                state,
                prompt,
            },
            sampler: None,
            seed: None,
            noise: super::noise::from_msgpack(obs)?,
            reuse: Default::default(),
            llm_reuse: None,
            rtc: rtc_options(obs)?,
            // openpi's own clients send none: the server's --warm-executed then.
            executed: executed_field(obs)?,
        };
        let answer = OpenpiRequest {
            action_dim: layout.action_dim,
            keys,
        };
        Ok((req, answer))
    }

    fn no_camera(&self, obs: &Value) -> EngineError {
        let expected: Vec<String> = self
            .layouts
            .iter()
            .map(|l| {
                let keys: Vec<&str> = l.cameras.iter().map(|(k, _)| k.as_str()).collect();
                format!("{} ({})", l.name, keys.join(", "))
            })
            .collect();
        let got = msgpack::listed_keys(obs);
        invalid(
            "observation",
            format!(
                "no recognised camera image; expected the keys of {}, got [{}]",
                expected.join(" or "),
                got.join(", ")
            ),
        )
    }
}

/// The openpi result dict: `actions` (horizon, action_dim) float32, `policy_timing` and
/// `server_timing` as openpi sends them, plus the chunk index and the reuse facts.
/// `server_timing` gets `prev_total_ms` from the second answer of a connection on.
pub fn result(
    resp: &ActResponse,
    action_dim: usize,
    server_infer_ms: f64,
    prev_total_ms: Option<f64>,
) -> Value {
    let o = &resp.output;
    let dim = action_dim.min(o.action_dim);
    let actions: Vec<f32> = o
        .actions
        .chunks(o.action_dim)
        .flat_map(|row| row[..dim].iter().copied())
        .collect();
    let ms = |d| Value::F64(super::ms(d));
    let t = o.timings;
    let mut server = vec![(Value::from("infer_ms"), Value::F64(server_infer_ms))];
    if let Some(prev) = prev_total_ms {
        server.push((Value::from("prev_total_ms"), Value::F64(prev)));
    }
    str_map([
        ("actions", f32_array(&actions, &[o.horizon, dim])),
        (
            "policy_timing",
            str_map([
                ("infer_ms", ms(t.total)),
                ("queue_ms", ms(resp.queue)),
                ("vit_ms", ms(t.vit)),
                ("llm_ms", ms(t.llm)),
                ("action_ms", ms(t.action)),
                ("batch_size", Value::from(resp.batch.size as u64)),
                ("batch_wait_ms", ms(resp.batch.wait)),
            ]),
        ),
        ("server_timing", Value::Map(server)),
        ("chunk_index", Value::from(o.chunk_index)),
        ("prompt_truncated", Value::from(o.prompt_truncated)),
        ("rtc", o.rtc.as_ref().map_or(Value::Nil, rtc_facts)),
        ("warm", o.warm.as_ref().map_or(Value::Nil, warm_facts)),
        (
            "reuse",
            str_map([
                ("kind", Value::from(o.reuse.kind.wire_name())),
                (
                    "tokens_recomputed",
                    Value::from(o.reuse.tokens_recomputed as u64),
                ),
                ("tokens_total", Value::from(o.reuse.tokens_total as u64)),
                (
                    "prefix_tokens_recomputed",
                    Value::from(o.reuse.prefix_tokens_recomputed as u64),
                ),
                (
                    "prefix_tokens_total",
                    Value::from(o.reuse.prefix_tokens_total as u64),
                ),
                (
                    "full_reason",
                    o.reuse
                        .full_reason
                        .map_or(Value::Nil, |r| Value::from(r.wire_name())),
                ),
                (
                    "drift",
                    o.reuse.drift.map_or(Value::Nil, |d| {
                        str_map([
                            ("key_cosine", Value::F64(d.key_cosine as f64)),
                            ("changed_fraction", Value::F64(d.changed_fraction as f64)),
                        ])
                    }),
                ),
            ]),
        ),
    ])
}

/// What real-time chunking did, with the JSON reply's keys (nil when off).
fn rtc_facts(f: &RtcFacts) -> Value {
    str_map([
        ("status", Value::from(f.status.wire_name())),
        (
            "cold_reason",
            f.cold_reason
                .map_or(Value::Nil, |r| Value::from(r.wire_name())),
        ),
        ("executed", Value::from(f.executed as u64)),
        (
            "executed_source",
            Value::from(f.executed_source.wire_name()),
        ),
        ("delay", Value::from(f.delay as u64)),
        ("delay_source", Value::from(f.delay_source.wire_name())),
        ("horizon", Value::from(f.horizon as u64)),
        (
            "boundary_jump",
            f.boundary_jump.map_or(Value::Nil, |j| Value::F64(j as f64)),
        ),
    ])
}

/// What the warm-start sampler did, with the JSON reply's keys (nil when not asked).
fn warm_facts(w: &WarmFacts) -> Value {
    str_map([
        ("warm", Value::from(w.warm)),
        (
            "cold_reason",
            w.cold_reason
                .map_or(Value::Nil, |r| Value::from(r.as_str())),
        ),
        ("executed", Value::from(w.executed as u64)),
        ("start_time", Value::F64(w.start_time as f64)),
        ("evaluations", Value::from(w.evaluations as u64)),
    ])
}

/// The metadata frame a websocket connection opens with, the `noise` shape included.
pub fn metadata(model: &ModelMetadata, noise_shape: [usize; 2]) -> Value {
    str_map([
        ("model", Value::from(model.name.as_str())),
        ("variant", Value::from(model.variant.wire_name())),
        ("action_horizon", Value::from(model.action_horizon as u64)),
        ("action_dim", Value::from(model.action_dim as u64)),
        ("state_dim", Value::from(model.state_dim as u64)),
        ("image_size", Value::from(model.image_size as u64)),
        ("noise_shape", msgpack::uint_array(&noise_shape)),
    ])
}

#[path = "openpi_fields.rs"]
mod fields;
use fields::{executed_field, rtc_options};

#[cfg(test)]
#[path = "openpi_tests.rs"]
mod tests;
