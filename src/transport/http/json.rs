//! The JSON bodies of `POST /v1/act` and its reply, as clients write and read them.

use base64::Engine as _;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

use crate::engine::{ActRequest, ActResponse, EngineError, ReuseOverride};
use crate::model::{OwnedObservation, RtcFacts, RtcOptions, WarmFacts};
use crate::transport::convert::{decode_images, invalid, EncodedImage, ImageBudget, ImageEncoding};
use crate::transport::map_only::Object;
use crate::transport::ms;
use crate::transport::noise::NoiseField;
use crate::transport::wire::{self, WireName};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageBody {
    /// For jpeg / png, 0 (or absent) takes the image's own size.
    #[serde(default)]
    pub height: usize,
    #[serde(default)]
    pub width: usize,
    /// `rgb8` (raw HWC bytes), `jpeg` or `png`.
    #[serde(default = "rgb8")]
    pub encoding: String,
    /// Base64 of the image bytes.
    pub data: String,
}

fn rgb8() -> String {
    "rgb8".into()
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActBody {
    pub images: BTreeMap<String, Object<ImageBody>>,
    #[serde(default)]
    pub state: Vec<f32>,
    #[serde(default)]
    pub prompt: String,
    /// `two-step`, `euler`, `euler-N` or `warm-N`; the server's default when absent.
    #[serde(default)]
    pub sampler: Option<String>,
    /// Actions of the session's last chunk the robot had executed when it took this
    /// observation (the warm-start sampler's shift); the server's `--warm-executed` when
    /// absent.
    #[serde(default)]
    pub executed: Option<u32>,
    #[serde(default)]
    pub seed: Option<u64>,
    /// The sampler's initial noise, [action_horizon][the model's action dim] or flat and
    /// row-major; wins over `seed`.
    #[serde(default)]
    pub noise: Option<NoiseField>,
    /// `false` recomputes every vision token; a number in (0, 1] is this request's rho.
    #[serde(default)]
    pub reuse: Option<ReuseField>,
    /// Prefix-LLM token reuse for this request; the server's setting when absent.
    #[serde(default)]
    pub llm_reuse: Option<bool>,
    /// Real-time chunking against the session's last chunk; off when absent or null.
    #[serde(
        default,
        deserialize_with = "crate::transport::map_only::optional_object"
    )]
    pub rtc: Option<RtcBody>,
}

/// `rtc` of a JSON body (`{}` turns it on with every number estimated).
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RtcBody {
    /// Actions of the last chunk the robot had executed when it took this observation.
    #[serde(default)]
    pub executed: Option<u32>,
    /// Actions it will execute from the last chunk while this one is computed.
    #[serde(default)]
    pub delay: Option<u32>,
    /// The execution horizon, where guidance ends.
    #[serde(default)]
    pub horizon: Option<u32>,
    /// The control rate in actions per second, for the estimates.
    #[serde(default)]
    pub hz: Option<f32>,
    /// false: report the boundary jump without guiding.
    #[serde(default)]
    pub guidance: Option<bool>,
}

impl RtcBody {
    pub(crate) fn options(&self) -> RtcOptions {
        RtcOptions::requested(
            self.executed,
            self.delay,
            self.horizon,
            self.hz,
            self.guidance,
        )
    }
}

impl ActBody {
    /// The body of `bytes`; a failure names the field path it stopped at.
    pub(crate) fn parse(bytes: &[u8]) -> Result<ActBody, EngineError> {
        let de = &mut serde_json::Deserializer::from_slice(bytes);
        let mut track = serde_path_to_error::Track::new();
        let de = serde_path_to_error::Deserializer::new(de, &mut track);
        crate::transport::map_only::object(de).map_err(|e| {
            let e = serde_path_to_error::Error::new(track.path(), e);
            let path = e.path().to_string();
            let field = match path.as_str() {
                "." | "?" => "body".to_string(),
                _ => path,
            };
            invalid(field, e.into_inner().to_string())
        })
    }

    pub(crate) fn into_request(self, budget: &ImageBudget<'_>) -> Result<ActRequest, EngineError> {
        let images = decode_images(self.images, budget, |Object(img), field| {
            Ok(EncodedImage {
                encoding: ImageEncoding::parse(&img.encoding, &format!("{field}.encoding"))?,
                height: img.height,
                width: img.width,
                bytes: base64::engine::general_purpose::STANDARD
                    .decode(img.data.as_bytes())
                    .map_err(|e| invalid(format!("{field}.data"), format!("not base64: {e}")))?,
            })
        })?;
        let sampler = match self.sampler {
            Some(s) => Some(wire::parse_sampler(&s).map_err(|m| invalid("sampler", m))?),
            None => None,
        };
        Ok(ActRequest {
            observation: OwnedObservation {
                images,
                state: self.state,
                prompt: self.prompt,
            },
            sampler,
            seed: self.seed,
            noise: self.noise.map(|n| n.0),
            reuse: reuse_override(self.reuse)?,
            llm_reuse: self.llm_reuse,
            rtc: self.rtc.as_ref().map(RtcBody::options),
            executed: self.executed.map(|e| e as usize),
        })
    }
}

/// `reuse` of a JSON body as sent: `true`, `false` or a number. Read by its own visitor
/// so that anything else (an array of a million zeros) is refused at its first byte
/// instead of being built into a JSON value first.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ReuseField {
    Flag(bool),
    Rho(f64),
}

impl<'de> Deserialize<'de> for ReuseField {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Visitor;
        impl serde::de::Visitor<'_> for Visitor {
            type Value = ReuseField;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("true, false or a rho")
            }
            fn visit_bool<E>(self, v: bool) -> Result<ReuseField, E> {
                Ok(ReuseField::Flag(v))
            }
            fn visit_f64<E>(self, v: f64) -> Result<ReuseField, E> {
                Ok(ReuseField::Rho(v))
            }
            fn visit_u64<E>(self, v: u64) -> Result<ReuseField, E> {
                Ok(ReuseField::Rho(v as f64))
            }
            fn visit_i64<E>(self, v: i64) -> Result<ReuseField, E> {
                Ok(ReuseField::Rho(v as f64))
            }
        }
        d.deserialize_any(Visitor)
    }
}

/// `reuse` of a JSON body: absent or `true` keeps the server's settings, `false` turns
/// reuse off, a number is this request's rho (in (0, 1]), as gRPC's `ReuseOverride`.
fn reuse_override(v: Option<ReuseField>) -> Result<ReuseOverride, EngineError> {
    match v {
        None | Some(ReuseField::Flag(true)) => ReuseOverride::parse(true, None),
        Some(ReuseField::Flag(false)) => ReuseOverride::parse(false, None),
        // A rho too large for f32 becomes inf and fails the range check.
        Some(ReuseField::Rho(rho)) => ReuseOverride::parse(true, Some(rho as f32)),
    }
}

#[derive(Debug, Serialize, Deserialize)]
pub struct TimingsMs {
    pub queue: f64,
    pub decode: f64,
    pub vit: f64,
    pub llm: f64,
    pub action: f64,
    pub total: f64,
}

#[derive(Debug, Serialize, Deserialize)]
pub struct BatchBody {
    /// Requests of different sessions run as one pass, this one included (1: alone).
    pub size: usize,
    /// Milliseconds the worker held the batch open for more requests (part of `queue`).
    pub wait_ms: f64,
}

#[derive(Debug, Serialize, Deserialize)]
pub struct ReuseBody {
    pub kind: String,
    pub tokens_recomputed: usize,
    pub tokens_total: usize,
    pub prefix_tokens_recomputed: usize,
    pub prefix_tokens_total: usize,
    /// Why the chunk ran in full (absent on a reuse chunk).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub full_reason: Option<String>,
    /// How far the scene moved from the session's cache, measured on every planned
    /// reuse chunk (absent when none was planned).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drift: Option<DriftBody>,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct DriftBody {
    /// 1 - the mean first-layer key cosine (the worst camera's).
    pub key_cosine: f32,
    /// Share of tokens whose key cosine is below the changed threshold.
    pub changed_fraction: f32,
}

#[derive(Debug, Serialize, Deserialize)]
pub struct ActReply {
    pub session_id: String,
    pub chunk_index: u64,
    pub horizon: usize,
    pub action_dim: usize,
    /// [horizon][action_dim]
    pub actions: Vec<Vec<f32>>,
    pub timings_ms: TimingsMs,
    /// The batch the request ran in (cross-session batching).
    pub batch: BatchBody,
    pub reuse: ReuseBody,
    pub prompt_truncated: bool,
    /// What real-time chunking did; absent when the request did not ask for it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rtc: Option<RtcReply>,
    /// What the warm-start sampler did; absent unless the chunk was asked of it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub warm: Option<WarmReply>,
}

#[derive(Debug, Serialize, Deserialize)]
pub struct WarmReply {
    /// true: started from the session's last chunk; false: cold (see `cold_reason`).
    pub warm: bool,
    /// `no_previous_chunk`, `prompt_changed`, `scene_cut` or `previous_chunk_exhausted`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cold_reason: Option<String>,
    /// The shift applied to the last chunk (0 on a cold chunk).
    pub executed: usize,
    /// τ (1 on a cold chunk, which starts from pure noise).
    pub start_time: f32,
    /// Velocity evaluations the chunk took.
    pub evaluations: usize,
}

impl From<&WarmFacts> for WarmReply {
    fn from(w: &WarmFacts) -> Self {
        WarmReply {
            warm: w.warm,
            cold_reason: w.cold_reason.map(|r| r.as_str().into()),
            executed: w.executed,
            start_time: w.start_time,
            evaluations: w.evaluations,
        }
    }
}

#[derive(Debug, Serialize, Deserialize)]
pub struct RtcReply {
    /// `guided`, `measured` (guidance off) or `cold`.
    pub status: String,
    /// Why the chunk is cold: `no_committed_chunk`, `prompt_changed` or
    /// `committed_chunk_exhausted`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cold_reason: Option<String>,
    pub executed: usize,
    /// `request` or `estimated`.
    pub executed_source: String,
    pub delay: usize,
    pub delay_source: String,
    pub horizon: usize,
    /// L2 (robot units) between the last chunk's action the robot is on when it switches
    /// and this chunk's action at that time; absent on a cold chunk.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub boundary_jump: Option<f32>,
}

impl From<&RtcFacts> for RtcReply {
    fn from(f: &RtcFacts) -> Self {
        RtcReply {
            status: f.status.wire_name().into(),
            cold_reason: f.cold_reason.map(|r| r.wire_name().into()),
            executed: f.executed,
            executed_source: f.executed_source.wire_name().into(),
            delay: f.delay,
            delay_source: f.delay_source.wire_name().into(),
            horizon: f.horizon,
            boundary_jump: f.boundary_jump,
        }
    }
}

impl ActReply {
    pub(super) fn new(r: ActResponse, decode: std::time::Duration) -> Self {
        let total = r.total(decode);
        let o = r.output;
        let t = o.timings;
        ActReply {
            session_id: r.session_id,
            chunk_index: o.chunk_index,
            horizon: o.horizon,
            action_dim: o.action_dim,
            actions: o
                .actions
                .chunks(o.action_dim)
                .map(<[f32]>::to_vec)
                .collect(),
            timings_ms: TimingsMs {
                queue: ms(r.queue),
                decode: ms(decode),
                vit: ms(t.vit),
                llm: ms(t.llm),
                action: ms(t.action),
                total: ms(total),
            },
            batch: BatchBody {
                size: r.batch.size,
                wait_ms: ms(r.batch.wait),
            },
            reuse: ReuseBody {
                kind: o.reuse.kind.wire_name().into(),
                tokens_recomputed: o.reuse.tokens_recomputed,
                tokens_total: o.reuse.tokens_total,
                prefix_tokens_recomputed: o.reuse.prefix_tokens_recomputed,
                prefix_tokens_total: o.reuse.prefix_tokens_total,
                full_reason: o.reuse.full_reason.map(|r| r.wire_name().into()),
                drift: o.reuse.drift.map(|d| DriftBody {
                    key_cosine: d.key_cosine,
                    changed_fraction: d.changed_fraction,
                }),
            },
            prompt_truncated: o.prompt_truncated,
            rtc: o.rtc.as_ref().map(RtcReply::from),
            warm: o.warm.as_ref().map(WarmReply::from),
        }
    }
}
