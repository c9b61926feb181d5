//! Batched Acts against the same Acts alone: every request of a mixed batch (samplers,
//! reuse modes, prefix reuse, prompts of different lengths, RTC guidance, warm starts,
//! sessions at different points of their streams) gets the chunk and the facts it gets
//! alone, on the pi0, pi0.5 and SmolVLA test presets.

use crate::model::config::{ModelConfig, Variant};
use crate::model::input::image::ImageView;
use crate::model::input::preprocess::Observation;
use crate::model::input::tokenizer::PromptTokenizer;
use crate::model::layers::tensors::seeded_weights;
use crate::model::policy::rtc_tests::counts;
use crate::model::policy::tests::{frame, moved};
use crate::model::policy::*;
use crate::model::reuse::{ReuseConfig, ReuseMode, ReuseState};
use crate::model::sampling::sampler::Sampler;
use crate::model::sampling::warm::WarmStart;
use candle_core::Device;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Largest relative difference the batched chunk may have from the chunk alone: a
/// batch's matmuls run over more rows, which may sum in another order.
const TOLERANCE: f32 = 1e-5;

fn seeded(preset: &str, variant: Option<Variant>) -> Policy {
    let mut cfg = ModelConfig::preset(preset).unwrap();
    if let Some(v) = variant {
        cfg.variant = v;
        cfg.max_prompt_tokens = 96;
    }
    let mut w = seeded_weights(&cfg, &Device::Cpu).unwrap();
    Policy::from_weights(cfg, &mut w, PromptTokenizer::Bytes, &Device::Cpu).unwrap()
}

/// One robot of a scenario: its options and prompt, and the rounds it takes part in.
#[derive(Clone)]
struct Robot {
    opts: InferOptions,
    prompt: &'static str,
    /// Round r is skipped where `absent[r]`.
    absent: Vec<bool>,
    seed: u64,
}

struct Frames {
    size: usize,
    cameras: Vec<String>,
}

impl Frames {
    fn of(p: &Policy) -> Frames {
        let m = p.metadata();
        Frames {
            size: m.image_size,
            cameras: m.cameras.iter().take(2).cloned().collect(),
        }
    }
    /// Robot `robot`'s frames at `round`: the first camera changes a quarter a round.
    fn at(&self, robot: &Robot, round: usize) -> Vec<Vec<u8>> {
        let base = frame(robot.seed, self.size);
        let first = (0..round).fold(base, |f, r| {
            moved(&f, self.size, robot.seed * 100 + r as u64)
        });
        vec![first, frame(robot.seed + 1, self.size)]
    }
}

const STATE: [f32; 4] = [0.3, -0.2, 0.1, 0.5];

fn observation<'a>(frames: &'a Frames, images: &'a [Vec<u8>], prompt: &'a str) -> Observation<'a> {
    Observation {
        images: frames
            .cameras
            .iter()
            .zip(images)
            .map(|(n, f)| {
                let v = ImageView::new(frames.size, frames.size, f, n).unwrap();
                (n.as_str(), v)
            })
            .collect(),
        state: &STATE,
        prompt,
    }
}

/// What a chunk is compared by: its actions and the facts of how it was made.
#[derive(Debug)]
struct Chunk {
    actions: Vec<f32>,
    facts: String,
}

fn chunk(out: Result<InferOutput>) -> Chunk {
    match out {
        Ok(o) => Chunk {
            actions: o.actions,
            facts: format!(
                "{:?} {:?} {} {} {:?} {:?} {}",
                o.reuse.kind,
                o.reuse.full_reason,
                o.reuse.tokens_recomputed,
                o.reuse.prefix_tokens_recomputed,
                o.warm,
                o.rtc.map(|r| r.status),
                o.chunk_index,
            ),
        },
        Err(e) => Chunk {
            actions: vec![],
            facts: format!("error: {e}"),
        },
    }
}

/// Each robot's chunks, round by round (None where it sat the round out), with every
/// round's Acts one batch (`Some(max_rows)`: in passes of at most that many rows), or
/// each alone.
fn run(
    p: &Policy,
    robots: &[Robot],
    rounds: usize,
    batched: Option<usize>,
) -> Vec<Vec<Option<Chunk>>> {
    let frames = Frames::of(p);
    let mut sessions: Vec<ReuseState> = robots.iter().map(|_| ReuseState::new()).collect();
    let mut out: Vec<Vec<Option<Chunk>>> = robots.iter().map(|_| Vec::new()).collect();
    for round in 0..rounds {
        let images: Vec<Vec<Vec<u8>>> = robots.iter().map(|r| frames.at(r, round)).collect();
        let obs: Vec<Observation> = robots
            .iter()
            .zip(&images)
            .map(|(r, im)| observation(&frames, im, r.prompt))
            .collect();
        let mut items: Vec<(usize, BatchItem)> = Vec::new();
        for (i, (s, r)) in sessions.iter_mut().zip(robots).enumerate() {
            if r.absent[round] {
                out[i].push(None);
                continue;
            }
            items.push((
                i,
                BatchItem {
                    session: s,
                    obs: &obs[i],
                    opts: &r.opts,
                },
            ));
        }
        let who: Vec<usize> = items.iter().map(|(i, _)| *i).collect();
        let results = match batched {
            Some(rows) => {
                let mut batch: Vec<BatchItem> = items.into_iter().map(|(_, b)| b).collect();
                p.infer_batch_in_passes(&mut batch, rows)
            }
            None => items
                .into_iter()
                .map(|(_, b)| p.infer(b.session, b.obs, b.opts))
                .collect(),
        };
        if batched == Some(usize::MAX) {
            // One pass: each stage ran once for all its requests.
            let stages: Vec<_> = results
                .iter()
                .flatten()
                .map(|o| (o.timings.vit, o.timings.llm, o.timings.action))
                .collect();
            assert!(stages.windows(2).all(|w| w[0] == w[1]), "{stages:?}");
        }
        for (i, r) in who.into_iter().zip(results) {
            out[i].push(Some(chunk(r)));
        }
    }
    out
}

fn max_rel(a: &[f32], b: &[f32]) -> f32 {
    let scale = b.iter().fold(0f32, |m, x| m.max(x.abs())).max(1e-6);
    a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale
}

/// Runs the scenario alone, as one pass a round and in the default passes, and compares
/// every chunk; returns the largest relative difference seen.
fn compare(p: &Policy, robots: &[Robot], rounds: usize) -> f32 {
    let alone = run(p, robots, rounds, None);
    let mut worst = 0f32;
    for rows in [usize::MAX, MAX_BATCH_ROWS] {
        worst = worst.max(differences(&alone, &run(p, robots, rounds, Some(rows))));
    }
    worst
}

fn differences(alone: &[Vec<Option<Chunk>>], batched: &[Vec<Option<Chunk>>]) -> f32 {
    let mut worst = 0f32;
    for (r, (a, b)) in alone.iter().zip(batched).enumerate() {
        for (round, (a, b)) in a.iter().zip(b).enumerate() {
            let (Some(a), Some(b)) = (a, b) else {
                assert!(a.is_none() && b.is_none());
                continue;
            };
            assert!(
                !a.facts.starts_with("error"),
                "robot {r} round {round}: {}",
                a.facts
            );
            assert_eq!(a.facts, b.facts, "robot {r} round {round}");
            assert_eq!(a.actions.len(), b.actions.len(), "robot {r} round {round}");
            let d = max_rel(&b.actions, &a.actions);
            assert!(d <= TOLERANCE, "robot {r} round {round}: {d}");
            worst = worst.max(d);
        }
    }
    worst
}

fn reuse(rho: f32, mode: ReuseMode, llm: bool) -> Option<ReuseConfig> {
    Some(ReuseConfig {
        rho,
        mode,
        refresh_every: 3,
        llm,
        ..ReuseConfig::default()
    })
}

fn options(sampler: Sampler, reuse: Option<ReuseConfig>, seed: u64) -> InferOptions {
    InferOptions {
        sampler,
        reuse,
        seed: Some(seed),
        noise: None,
        rtc: None,
        warm: WarmStart {
            start_time: 0.7,
            executed: None,
        },
    }
}

/// A fixed mix: every sampler, both reuse modes, prefix reuse, three prompts of different
/// lengths, RTC guided and measured, a warm start, and a robot that joins late.
fn mixed() -> Vec<Robot> {
    let at = |s, r, seed| options(s, r, seed);
    let mut warm = at(Sampler::Warm { steps: 2 }, None, 5);
    warm.warm.executed = Some(2);
    let mut guided = at(
        Sampler::Euler { steps: 4 },
        reuse(0.5, ReuseMode::Attention, false),
        6,
    );
    guided.rtc = Some(counts(2, 1, true));
    let mut measured = at(Sampler::TwoStep, None, 7);
    measured.rtc = Some(counts(3, 1, false));
    let everywhere = vec![false; 4];
    let robot = |opts, prompt, seed| Robot {
        opts,
        prompt,
        absent: everywhere.clone(),
        seed,
    };
    vec![
        robot(at(Sampler::Euler { steps: 10 }, None, 1), "go", 1),
        robot(
            at(Sampler::TwoStep, reuse(0.4, ReuseMode::Attention, false), 2),
            "pick up the cube",
            3,
        ),
        robot(
            at(Sampler::TwoStep, reuse(0.4, ReuseMode::Layer, true), 3),
            "go",
            5,
        ),
        robot(
            at(
                Sampler::Euler { steps: 3 },
                reuse(0.6, ReuseMode::Attention, true),
                4,
            ),
            "stack it",
            7,
        ),
        robot(warm, "pick up the cube", 9),
        robot(guided, "go", 11),
        robot(measured, "stack it", 13),
        Robot {
            absent: vec![true, true, false, false],
            ..robot(
                at(Sampler::TwoStep, reuse(0.4, ReuseMode::Attention, true), 8),
                "go",
                15,
            )
        },
    ]
}

#[test]
fn a_mixed_batch_gives_every_request_its_chunk_alone_on_pi0() {
    let worst = compare(&seeded("tiny", None), &mixed(), 4);
    eprintln!("tiny: largest relative difference {worst:e}");
}

#[test]
fn a_mixed_batch_gives_every_request_its_chunk_alone_on_pi05() {
    compare(&seeded("tiny", Some(Variant::Pi05)), &mixed(), 4);
}

#[test]
fn a_mixed_batch_gives_every_request_its_chunk_alone_on_smolvla() {
    compare(&seeded("smolvla-tiny", None), &mixed(), 4);
}

/// Random mixes: each robot's sampler, reuse, prompt, RTC and the rounds it sits out
/// drawn from a seed.
#[test]
fn random_mixes_give_every_request_its_chunk_alone() {
    let prompts = ["go", "pick up the red cube", "stack the blocks on the left"];
    for (case, preset) in ["tiny", "smolvla-tiny", "tiny"].into_iter().enumerate() {
        let mut rng = ChaCha8Rng::seed_from_u64(case as u64);
        let p = seeded(preset, None);
        let robots: Vec<Robot> = (0..rng.random_range(2..7))
            .map(|i| {
                let sampler = match rng.random_range(0..4) {
                    0 => Sampler::Euler {
                        steps: rng.random_range(1..6),
                    },
                    1 => Sampler::TwoStep,
                    _ => Sampler::Warm {
                        steps: rng.random_range(1..3),
                    },
                };
                let mode = [ReuseMode::Attention, ReuseMode::Layer][rng.random_range(0..2)];
                let r = match rng.random_range(0..3) {
                    0 => None,
                    _ => reuse(rng.random_range(0.2..1.0), mode, rng.random_bool(0.5)),
                };
                let mut opts = options(sampler, r, rng.random());
                opts.warm.executed = Some(rng.random_range(0..4));
                if rng.random_bool(0.3) {
                    opts.rtc = Some(counts(2, 1, rng.random_bool(0.5)));
                }
                Robot {
                    opts,
                    prompt: prompts[rng.random_range(0..prompts.len())],
                    absent: (0..5).map(|_| rng.random_bool(0.25)).collect(),
                    seed: 20 + 2 * i as u64,
                }
            })
            .collect();
        compare(&p, &robots, 5);
    }
}

/// A request that fails (here a state longer than the model's, or a sampler found bad
/// only at the expert stage) fails alone: the others of its batch are answered as they
/// would be alone.
#[test]
fn a_failing_request_fails_alone() {
    let p = seeded("tiny", None);
    let frames = Frames::of(&p);
    let images = vec![frame(1, frames.size), frame(2, frames.size)];
    let ok = observation(&frames, &images, "go");
    let long = [0.1f32; 100];
    let wrong = Observation {
        state: &long,
        ..observation(&frames, &images, "go")
    };
    let zero_steps = options(Sampler::Euler { steps: 0 }, None, 1);
    let fine = options(Sampler::TwoStep, None, 1);
    let (mut a, mut b, mut c) = (ReuseState::new(), ReuseState::new(), ReuseState::new());
    let mut batch = vec![
        BatchItem {
            session: &mut a,
            obs: &ok,
            opts: &fine,
        },
        BatchItem {
            session: &mut b,
            obs: &ok,
            opts: &zero_steps,
        },
        BatchItem {
            session: &mut c,
            obs: &wrong,
            opts: &fine,
        },
    ];
    let out = p.infer_batch(&mut batch);
    let alone = p.infer(&mut ReuseState::new(), &ok, &fine).unwrap();
    assert!(max_rel(&out[0].as_ref().unwrap().actions, &alone.actions) <= TOLERANCE);
    let sampler = out[1].as_ref().err().unwrap().to_string();
    assert!(sampler.contains("sampler"), "{sampler}");
    let state = out[2].as_ref().err().unwrap().to_string();
    assert!(state.contains("state"), "{state}");
}

/// The shipped demo policy (its adaptor, its LeRobot normalisers) under the same mix.
#[test]
fn a_mixed_batch_gives_every_request_its_chunk_alone_on_the_demo_policy() {
    let p = Policy::load("demo", &LoadOptions::default(), &Device::Cpu).unwrap();
    assert!(p.adaptor().is_some());
    let worst = compare(&p, &mixed(), 4);
    eprintln!("demo: largest relative difference {worst:e}");
}
