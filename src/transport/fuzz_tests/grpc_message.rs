//! The protobuf ActRequest (gRPC): arbitrary bytes, and valid messages mutated field by
//! field or encoded with prost and damaged, then decoded with prost and converted; and
//! request bodies of them in gRPC's length-prefixed framing, damaged and cut into chunks
//! anywhere, as the framing check reads them.

use proptest::collection::vec;
use proptest::prelude::*;
use proptest::sample::{select, Index};
use prost::Message;
use std::collections::HashMap;

use super::{
    compressed, damage, prompt, run, size, verdict, with_budget, Damage, Outcome, ARBITRARY_BYTES,
    DAMAGED, MUTATED,
};
use crate::transport::grpc::{act_request, pb};
use crate::transport::grpc_codec::FrameScanner;

/// A message as the server reads it: prost's decode, then the conversion, whose errors
/// name `observation`, `sampler`, `reuse` or a camera of the message.
fn check(bytes: &[u8]) -> Result<Outcome, TestCaseError> {
    let msg = match pb::ActRequest::decode(bytes) {
        Ok(msg) => msg,
        Err(_) => return Ok(Outcome::Decoder("protobuf".into())),
    };
    let mut paths = vec![
        "observation".to_string(),
        "sampler".into(),
        "reuse".into(),
        "images".into(),
        "noise".into(),
        // A warm-start sampler needs the shift; the model says so naming `executed`.
        "executed".into(),
    ];
    let images = msg.observation.iter().flat_map(|o| &o.images);
    paths.extend(images.clone().map(|(c, _)| format!("images.{c}")));
    // The model checks an rtc request's counts against its horizon and the session.
    if msg.rtc.is_some() {
        let rtc = ["rtc", "rtc.executed", "rtc.delay", "rtc.horizon", "rtc.hz"];
        paths.extend(rtc.map(String::from));
    }
    // Raw RGB8 passes through as sent (the model checks its length); JPEG and PNG come
    // out of the decoder, which must give height * width * 3 bytes.
    let rgb8 = pb::ImageEncoding::Rgb8 as i32;
    let decoded: Vec<String> = images
        .filter(|(_, i)| i.encoding != rgb8)
        .map(|(c, _)| c.clone())
        .collect();
    verdict(with_budget(|b| act_request(msg, b)), &paths, |c| {
        decoded.iter().any(|d| d == c)
    })
}

/// One camera: raw RGB8 with its size, or PNG / JPEG with its size or 0 declared.
fn image() -> impl Strategy<Value = pb::Image> {
    (size(), 0..3i32, any::<bool>()).prop_flat_map(|((h, w), encoding, own)| {
        vec(any::<u8>(), h * w * 3).prop_map(move |px| {
            let declared = if encoding != 0 && own { 0 } else { 1 };
            pb::Image {
                height: (h * declared) as u32,
                width: (w * declared) as u32,
                encoding,
                data: match encoding {
                    0 => px,
                    e => compressed(e == pb::ImageEncoding::Png as i32, h, w, px),
                },
            }
        })
    })
}

/// A valid message for the tiny model's cameras.
fn message() -> impl Strategy<Value = pb::ActRequest> {
    use pb::sampler_override::Kind;
    let sampler = prop_oneof![
        (1u32..=100).prop_map(Kind::EulerSteps),
        any::<bool>().prop_map(Kind::TwoStep),
    ];
    (
        (prop::option::of(image()), image()),
        super::state(),
        prompt(),
        prop::option::of(sampler),
        prop::option::of(any::<u64>()),
        prop::option::of((any::<bool>(), prop::option::of(0.01f32..=1.0))),
        prop::option::of(any::<bool>()),
        // Within the tiny model's horizon of 10, so every combination is valid.
        prop::option::of((
            prop::option::of(0u32..=10),
            prop::option::of(0u32..=2),
            10f32..100.0,
            prop::option::of(any::<bool>()),
        )),
        // Mostly none; else the tiny model's 10 x 8 values or another count, any floats.
        prop_oneof![
            4 => Just(Vec::new()),
            2 => vec(super::state_value(), 80),
            1 => vec(super::state_value(), 0..=100),
        ],
    )
        .prop_map(
            |((base, wrist), state, prompt, sampler, seed, reuse, llm_reuse, rtc, noise)| {
                let mut images = HashMap::from([("left_wrist_0_rgb".to_string(), wrist)]);
                images.extend(base.map(|b| ("base_0_rgb".to_string(), b)));
                pb::ActRequest {
                    session_id: String::new(),
                    observation: Some(pb::Observation {
                        images,
                        state,
                        prompt,
                    }),
                    sampler: sampler.map(|k| pb::SamplerOverride { kind: Some(k) }),
                    seed,
                    reuse: reuse.map(|(enabled, rho)| pb::ReuseOverride { enabled, rho }),
                    llm_reuse,
                    rtc: rtc.map(|(executed, delay, hz, guidance)| pb::RtcRequest {
                        executed,
                        delay,
                        horizon: None,
                        hz: Some(hz),
                        guidance,
                    }),
                    executed: None,
                    noise,
                }
            },
        )
}

/// One change to a message; an index picks a camera (by sorted name).
#[derive(Debug, Clone)]
enum Mutation {
    NoObservation,
    Encoding(Index, i32),
    Size(Index, u32, u32),
    Data(Index, Damage),
    DropImage(Index),
    Rename(Index, String),
    State(Vec<f32>),
    Sampler(Option<pb::sampler_override::Kind>),
    Reuse(bool, Option<f32>),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    use pb::sampler_override::Kind;
    let ix = any::<Index>;
    let size = prop_oneof![Just(0u32), 1u32..10, Just(u32::MAX), any::<u32>()];
    let camera = prop_oneof![
        select(vec![
            "base_0_rgb",
            "left_wrist_0_rgb",
            "observation.images.base_0_rgb",
            ""
        ])
        .prop_map(String::from),
        any::<String>(),
    ];
    let f = prop::num::f32::ANY;
    prop_oneof![
        Just(Mutation::NoObservation),
        (ix(), prop_oneof![-1..4i32, any::<i32>()]).prop_map(|(i, e)| Mutation::Encoding(i, e)),
        (ix(), size.clone(), size).prop_map(|(i, h, w)| Mutation::Size(i, h, w)),
        (ix(), damage()).prop_map(|(i, d)| Mutation::Data(i, d)),
        ix().prop_map(Mutation::DropImage),
        (ix(), camera).prop_map(|(i, c)| Mutation::Rename(i, c)),
        vec(f, 0..20).prop_map(Mutation::State),
        prop::option::of(prop_oneof![
            any::<u32>().prop_map(Kind::EulerSteps),
            any::<bool>().prop_map(Kind::TwoStep),
            any::<u32>().prop_map(Kind::WarmSteps)
        ])
        .prop_map(Mutation::Sampler),
        (any::<bool>(), prop::option::of(f)).prop_map(|(e, r)| Mutation::Reuse(e, r)),
    ]
}

/// The message's observation and the name of its `i`-th camera, by sorted name (a
/// HashMap's order changes from run to run, which would make shrinking wander).
fn camera<'a>(msg: &'a mut pb::ActRequest, i: &Index) -> Option<(&'a mut pb::Observation, String)> {
    let obs = msg.observation.as_mut()?;
    let mut cameras: Vec<&String> = obs.images.keys().collect();
    cameras.sort();
    let name = (*cameras.get(i.index(cameras.len().max(1)))?).clone();
    Some((obs, name))
}

impl Mutation {
    fn apply(self, msg: &mut pb::ActRequest) {
        let image = |msg: &mut pb::ActRequest, i: &Index, edit: &mut dyn FnMut(&mut pb::Image)| {
            if let Some((obs, name)) = camera(msg, i) {
                edit(obs.images.get_mut(&name).expect("a camera of the message"));
            }
        };
        match self {
            Mutation::NoObservation => msg.observation = None,
            Mutation::Sampler(kind) => msg.sampler = Some(pb::SamplerOverride { kind }),
            Mutation::Reuse(enabled, rho) => msg.reuse = Some(pb::ReuseOverride { enabled, rho }),
            Mutation::State(state) => {
                if let Some(obs) = msg.observation.as_mut() {
                    obs.state = state;
                }
            }
            Mutation::Encoding(i, e) => image(msg, &i, &mut |img| img.encoding = e),
            Mutation::Size(i, h, w) => image(msg, &i, &mut |img| (img.height, img.width) = (h, w)),
            Mutation::Data(i, d) => image(msg, &i, &mut |img| {
                img.data = d.apply(std::mem::take(&mut img.data));
            }),
            Mutation::DropImage(i) => {
                if let Some((obs, name)) = camera(msg, &i) {
                    obs.images.remove(&name);
                }
            }
            Mutation::Rename(i, new) => {
                if let Some((obs, name)) = camera(msg, &i) {
                    let img = obs.images.remove(&name).expect("a camera of the message");
                    obs.images.insert(new, img);
                }
            }
        }
    }
}

fn mutated() -> impl Strategy<Value = pb::ActRequest> {
    (message(), vec(mutation(), 0..4)).prop_map(|(mut msg, mutations)| {
        for m in mutations {
            m.apply(&mut msg);
        }
        msg
    })
}

#[test]
fn arbitrary_protobuf_bytes() {
    run(
        "protobuf bytes",
        ARBITRARY_BYTES,
        vec(any::<u8>(), 0..256),
        |b| check(&b),
    );
}

#[test]
fn mutated_protobuf_messages() {
    let t = run("mutated protobuf messages", MUTATED, mutated(), |msg| {
        check(&msg.encode_to_vec())
    });
    assert!(t.accepted > 0 && t.decoder > 0 && t.model > 0, "{t:?}");
}

#[test]
fn damaged_protobuf_bytes() {
    let strategy = (message(), damage());
    let t = run(
        "damaged protobuf bytes",
        DAMAGED,
        strategy,
        |(msg, d): (pb::ActRequest, Damage)| check(&d.apply(msg.encode_to_vec())),
    );
    assert!(t.accepted > 0 && t.decoder > 0, "{t:?}");
}

/// The framing check over `chunks`: the messages completed, or the refusal's code and
/// message.
fn scan<'a>(chunks: impl IntoIterator<Item = &'a [u8]>) -> Result<usize, (tonic::Code, String)> {
    let mut scanner = FrameScanner::default();
    let mut completed = 0;
    let refused = |s: tonic::Status| (s.code(), s.message().to_string());
    for chunk in chunks {
        completed += scanner.feed(chunk).map_err(refused)?.completed;
    }
    scanner.finish().map_err(refused)?;
    Ok(completed)
}

/// A body of `msgs` framed, perhaps damaged, cut at `cuts` (cycled): the framing check
/// gives the same verdict however the body is cut, an undamaged body passes with every
/// message found, a refusal says it is the framing; the first message of a body that
/// passes goes on to the decoder.
fn check_framed(
    msgs: &[pb::ActRequest],
    damage: Option<Damage>,
    cuts: &[usize],
) -> Result<Outcome, TestCaseError> {
    let mut body = Vec::new();
    for m in msgs {
        let payload = m.encode_to_vec();
        body.push(0);
        body.extend((payload.len() as u32).to_be_bytes());
        body.extend(payload);
    }
    let damaged = damage.is_some();
    if let Some(d) = damage {
        body = d.apply(body);
    }
    let whole = scan([body.as_slice()]);
    let mut chunks = Vec::new();
    let mut rest = body.as_slice();
    for &cut in cuts.iter().cycle() {
        if rest.is_empty() {
            break;
        }
        let (chunk, tail) = rest.split_at(cut.min(rest.len()));
        chunks.push(chunk);
        rest = tail;
    }
    chunks.push(rest);
    prop_assert_eq!(&scan(chunks), &whole, "cut at {:?}", cuts);
    match whole {
        Err((code, message)) => {
            prop_assert!(damaged, "an undamaged body refused: {}", message);
            prop_assert!(
                matches!(code, tonic::Code::InvalidArgument | tonic::Code::Internal),
                "{:?}",
                code
            );
            prop_assert!(message.starts_with("invalid gRPC framing"), "{}", message);
            Ok(Outcome::Decoder("framing".into()))
        }
        Ok(completed) => {
            if !damaged {
                prop_assert_eq!(completed, msgs.len());
            }
            if body.len() < 5 {
                return Ok(Outcome::Decoder("framing".into()));
            }
            let len = u32::from_be_bytes(body[1..5].try_into().unwrap()) as usize;
            check(&body[5..5 + len])
        }
    }
}

#[test]
fn framed_bodies_cut_anywhere() {
    let strategy = (
        vec(message(), 1..3),
        prop::option::of(damage()),
        vec(1usize..64, 0..8),
    );
    let t = run(
        "framed bodies",
        DAMAGED,
        strategy,
        |(msgs, d, cuts): (Vec<pb::ActRequest>, Option<Damage>, Vec<usize>)| {
            check_framed(&msgs, d, &cuts)
        },
    );
    assert!(t.accepted > 0 && t.fields.contains_key("framing"), "{t:?}");
}
