//! Property tests of the three request decoders (openpi msgpack-numpy, the JSON Act body,
//! the protobuf ActRequest): arbitrary bytes, and valid requests mutated field by field or
//! byte by byte, never panic. Each case ends in an input error that names a field of what
//! was sent, or in a request the engine then runs on the `tiny` model, which answers with
//! actions or with an input error naming a field of the request.
//!
//! Case counts are fixed here (not read from the environment) so the suite stays within
//! seconds in a debug build; the seed is random, so each run tries new inputs.

mod grpc_message;
mod json_body;
mod openpi_body;

use crate::transport::convert::ImageBudget;
use proptest::prelude::*;
use proptest::strategy::ValueTree;
use proptest::test_runner::{Config, RngAlgorithm, TestCaseError, TestError, TestRng, TestRunner};
use std::cell::RefCell;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};

use crate::engine::{ActRequest, Engine, EngineConfig, EngineError};
use crate::model::{InferOptions, LoadOptions, Policy, ReuseConfig, Sampler};

/// Cases per property. Arbitrary inputs are cheap (nearly all end in the decoder);
/// mutated and damaged requests often reach the model, a few milliseconds each.
const ARBITRARY_BYTES: u32 = 2048;
const ARBITRARY_DOCUMENTS: u32 = 1024;
const MUTATED: u32 = 512;
const DAMAGED: u32 = 512;

/// How one case ended.
#[derive(Debug)]
pub(super) enum Outcome {
    /// The engine ran the request.
    Accepted,
    /// The decoder refused it, naming this field.
    Decoder(String),
    /// The decoder gave a request the engine (the model) refused, naming this field.
    Model(String),
}

/// How the cases of one property ended, printed so a run shows what it exercised.
#[derive(Debug, Default)]
pub(super) struct Tally {
    pub cases: u32,
    pub accepted: u32,
    pub decoder: u32,
    pub model: u32,
    /// Refusals by the field they named.
    pub fields: BTreeMap<String, u32>,
}

/// Runs `property` on `cases` inputs drawn from `strategy`; a panic or a failed check is
/// shrunk to a small input and reported. Returns how the cases ended.
pub(super) fn run<S: Strategy>(
    name: &str,
    cases: u32,
    strategy: S,
    property: impl Fn(S::Value) -> Result<Outcome, TestCaseError>,
) -> Tally {
    let config = Config {
        cases,
        // The runner has no source file to keep failing seeds beside; the report prints
        // the minimal input instead.
        failure_persistence: None,
        max_shrink_time: 20_000,
        ..Config::default()
    };
    // A fresh seed each run explores new inputs; it is printed, and `VLA_PROPTEST_SEED`
    // replays a run exactly.
    let seed: u64 = match std::env::var("VLA_PROPTEST_SEED") {
        Ok(v) => v.parse().expect("VLA_PROPTEST_SEED is a u64"),
        Err(_) => rand::random(),
    };
    let replay = format!("replay with VLA_PROPTEST_SEED={seed}");
    let tally = RefCell::new(Tally::default());
    let started = std::time::Instant::now();
    let result = seeded(config, seed).run(&strategy, |input| {
        let outcome = property(input)?;
        let mut t = tally.borrow_mut();
        t.cases += 1;
        let field = match outcome {
            Outcome::Accepted => {
                t.accepted += 1;
                return Ok(());
            }
            Outcome::Decoder(f) => {
                t.decoder += 1;
                f
            }
            Outcome::Model(f) => {
                t.model += 1;
                f
            }
        };
        *t.fields.entry(field).or_default() += 1;
        Ok(())
    });
    match result {
        Ok(()) => {}
        Err(TestError::Fail(why, input)) => {
            panic!("{name}: {why}\nminimal input: {input:?}\n{replay}")
        }
        Err(TestError::Abort(why)) => panic!("{name}: aborted: {why} ({replay})"),
    }
    let t = tally.into_inner();
    let mut common: Vec<_> = t.fields.iter().collect();
    common.sort_by(|a, b| b.1.cmp(a.1));
    let common: Vec<String> = common
        .iter()
        .take(8)
        .map(|(f, n)| format!("{f} {n}"))
        .collect();
    eprintln!(
        "{name}: {} cases in {:.1?}: {} accepted, {} refused by the decoder, {} by the model; \
         {} fields named, most often: {} ({replay})",
        t.cases,
        started.elapsed(),
        t.accepted,
        t.decoder,
        t.model,
        t.fields.len(),
        common.join(", ")
    );
    assert_eq!(t.cases, cases, "{name}: every case ran once");
    t
}

/// A runner whose every draw follows from `seed`.
fn seeded(config: Config, seed: u64) -> TestRunner {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    TestRunner::new_with_rng(config, TestRng::from_seed(RngAlgorithm::ChaCha, &key))
}

#[test]
fn a_seed_replays_the_same_inputs() {
    let draws = |seed| {
        let mut r = seeded(Config::default(), seed);
        let s = proptest::collection::vec(any::<u32>(), 8);
        (0..4)
            .map(|_| s.new_tree(&mut r).unwrap().current())
            .collect::<Vec<_>>()
    };
    assert_eq!(draws(7), draws(7));
    assert_ne!(draws(7), draws(8));
}

/// Whether `field` names one of `paths`, once the decoders' suffixes (`.data`, `.shape`,
/// an index, ...) are taken off.
fn names(field: &str, paths: &[String]) -> bool {
    const SUFFIXES: [&str; 9] = [
        ".data",
        ".dtype",
        ".shape",
        ".height",
        ".width",
        ".encoding",
        ".rho",
        ".euler_steps",
        ".warm_steps",
    ];
    let mut f = field;
    loop {
        if paths.iter().any(|p| p == f) {
            return true;
        }
        let index = f
            .strip_suffix(']')
            .and_then(|s| s.rsplit_once('['))
            .filter(|(_, i)| i.parse::<usize>().is_ok())
            .map(|(base, _)| base);
        match index.or_else(|| SUFFIXES.iter().find_map(|s| f.strip_suffix(s))) {
            Some(shorter) => f = shorter,
            None => return false,
        }
    }
}

/// The field of an input error that must name one of `paths`; any other error fails.
fn field_of(e: EngineError, paths: &[String]) -> Result<String, TestCaseError> {
    match e {
        EngineError::InvalidInput { field, message } => {
            prop_assert!(!message.is_empty(), "`{field}` refused without a message");
            prop_assert!(
                names(&field, paths),
                "`{field}` ({message}) names nothing of the input {paths:?}"
            );
            Ok(field)
        }
        other => Err(TestCaseError::fail(format!("not an input error: {other}"))),
    }
}

/// A decoder's result checked: an error names one of `paths`; a request's images whose
/// camera `decoded` says the decoder produced (arrays, JPEG, PNG; raw RGB8 is the model's
/// to check) hold height * width * 3 bytes, and the engine then runs it.
pub(super) fn verdict(
    result: Result<ActRequest, EngineError>,
    paths: &[String],
    decoded: impl Fn(&str) -> bool,
) -> Result<Outcome, TestCaseError> {
    let req = match result {
        Ok(req) => req,
        Err(e) => return field_of(e, paths).map(Outcome::Decoder),
    };
    for (camera, h, w, data) in &req.observation.images {
        if decoded(camera) {
            let expected = h.checked_mul(*w).and_then(|n| n.checked_mul(3));
            prop_assert_eq!(
                Some(data.len()),
                expected,
                "image {} is {}x{}",
                camera,
                h,
                w
            );
        }
    }
    act(req)
}

/// The engine on the `tiny` model, shared by every property. One Euler step by default:
/// the sampler changes what a request costs, not how its observation is checked.
/// Runs `f` with the server's image checks for the `tiny` model (its cameras, the default
/// decoded-bytes budget).
pub(super) fn with_budget<R>(f: impl FnOnce(&ImageBudget<'_>) -> R) -> R {
    let camera_slot = |name: &str| engine().backend().camera_slot(name);
    let cameras = || engine().backend().metadata().cameras;
    f(&ImageBudget {
        camera_slot: &camera_slot,
        cameras: &cameras,
        max_decoded_bytes: 32 << 20,
    })
}

fn engine() -> &'static Engine {
    static ENGINE: OnceLock<Engine> = OnceLock::new();
    ENGINE.get_or_init(|| {
        let policy = Policy::load("tiny", &LoadOptions::default(), &candle_core::Device::Cpu)
            .expect("the tiny preset loads");
        let defaults = InferOptions {
            sampler: Sampler::Euler { steps: 1 },
            reuse: Some(ReuseConfig::default()),
            seed: Some(0),
            noise: None,
            rtc: None,
            warm: Default::default(),
        };
        let config = EngineConfig {
            defaults,
            ..EngineConfig::default()
        };
        Engine::new(Arc::new(policy), config).expect("the engine starts")
    })
}

/// Runs a decoded request on the engine, in a session of its own. The engine turns a
/// model panic into an internal error, so that fails the case as a panic would.
fn act(mut req: ActRequest) -> Result<Outcome, TestCaseError> {
    static SESSION: AtomicU64 = AtomicU64::new(0);
    req.sampler = None;
    let mut paths = vec![
        "images".to_string(),
        "state".into(),
        "prompt".into(),
        "reuse".into(),
        "noise".into(),
    ];
    paths.extend(
        req.observation
            .images
            .iter()
            .map(|i| format!("images.{}", i.0)),
    );
    // The model checks an rtc request's counts against its horizon and the session, and
    // its rate.
    if req.rtc.is_some() {
        let rtc = ["rtc", "rtc.executed", "rtc.delay", "rtc.horizon", "rtc.hz"];
        paths.extend(rtc.map(String::from));
    }
    let state = req.observation.state.clone();
    let id = format!("fuzz-{}", SESSION.fetch_add(1, Ordering::Relaxed));
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .build()
        .expect("a tokio runtime");
    let result = runtime.block_on(engine().act(Some(&id), req, None));
    let _ = engine().close_session(&id);
    match result {
        Ok(resp) => {
            let o = &resp.output;
            prop_assert_eq!(o.actions.len(), o.horizon * o.action_dim);
            prop_assert!(
                o.actions.iter().all(|a| a.is_finite()),
                "non-finite actions for state {:?}",
                state
            );
            Ok(Outcome::Accepted)
        }
        Err(e) => {
            let field = field_of(e, &paths)?;
            // `state[i]` must point at a value that is really not finite.
            if let Some(i) = field
                .strip_prefix("state[")
                .and_then(|s| s.strip_suffix(']'))
            {
                let i: usize = i.parse().expect("an index");
                prop_assert!(i < state.len() && !state[i].is_finite(), "{}", field);
            }
            Ok(Outcome::Model(field))
        }
    }
}

/// `pixels` (height * width * 3 RGB8 bytes) as a PNG or JPEG file.
pub(super) fn compressed(png: bool, height: usize, width: usize, pixels: Vec<u8>) -> Vec<u8> {
    let img = image::RgbImage::from_raw(width as u32, height as u32, pixels)
        .expect("pixels match the size");
    let format = if png {
        image::ImageFormat::Png
    } else {
        image::ImageFormat::Jpeg
    };
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), format)
        .expect("encoding to memory");
    out
}

/// A camera's size: mostly small, sometimes a strip far wider than tall (or the reverse),
/// which the model's resize must still fit into its square.
pub(super) fn size() -> impl Strategy<Value = (usize, usize)> {
    prop_oneof![
        6 => (1usize..=8, 1usize..=8),
        1 => (1usize..=2, 1usize..=300),
        1 => (1usize..=300, 1usize..=2),
    ]
}

/// Robot state values: mostly in a robot's range, sometimes anything a float can hold
/// (NaN, infinities, values large enough to overflow the model).
pub(super) fn state_value() -> impl Strategy<Value = f32> {
    let extreme = [f32::MAX, f32::MIN, 3e38, -1e38, 1e30, 1e-40];
    prop_oneof![
        8 => -10.0f32..10.0,
        1 => prop::num::f32::ANY,
        1 => prop::sample::select(extreme.to_vec()),
    ]
}

/// A state one to a few values longer than the tiny model's 8, now and then.
pub(super) fn state() -> impl Strategy<Value = Vec<f32>> {
    prop::collection::vec(state_value(), 0..=12)
}

/// A prompt: any text, sometimes past the tiny model's 32 tokens.
pub(super) fn prompt() -> impl Strategy<Value = String> {
    prop_oneof![
        3 => any::<String>(),
        1 => prop::collection::vec(any::<char>(), 0..200).prop_map(String::from_iter),
    ]
}

/// Byte-level damage to an encoded request: some bytes xor-ed, then maybe cut short or
/// grown by a tail of junk.
#[derive(Debug, Clone)]
pub(super) struct Damage {
    flips: Vec<(prop::sample::Index, u8)>,
    cut: Option<prop::sample::Index>,
    tail: Vec<u8>,
}

pub(super) fn damage() -> impl Strategy<Value = Damage> {
    (
        prop::collection::vec((any::<prop::sample::Index>(), 1..=255u8), 0..4),
        prop::option::weighted(0.2, any::<prop::sample::Index>()),
        // Mostly none: any trailing byte makes a msgpack document malformed outright.
        prop_oneof![4 => Just(Vec::new()), 1 => prop::collection::vec(any::<u8>(), 1..3)],
    )
        .prop_map(|(flips, cut, tail)| Damage { flips, cut, tail })
}

impl Damage {
    pub fn apply(&self, mut bytes: Vec<u8>) -> Vec<u8> {
        let n = bytes.len();
        if n > 0 {
            for (at, x) in &self.flips {
                bytes[at.index(n)] ^= x;
            }
        }
        if let Some(cut) = &self.cut {
            bytes.truncate(cut.index(bytes.len() + 1));
        }
        bytes.extend(&self.tail);
        bytes
    }
}

#[test]
fn field_paths_take_off_the_decoders_suffixes() {
    let paths = ["images.cam".to_string(), "state".into()];
    assert!(names("images.cam.data", &paths));
    assert!(names("state[3]", &paths));
    assert!(names("state", &paths));
    assert!(!names("images.other.data", &paths));
    assert!(!names("state[x]", &paths));
    assert!(!names("", &paths));
}
