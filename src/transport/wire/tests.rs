use clap::ValueEnum;
use strum::VariantArray;

use super::*;
use crate::model::Sampler;

#[test]
fn sampler_names_parse() {
    assert_eq!(parse_sampler("two-step").unwrap(), Sampler::TwoStep);
    assert_eq!(
        parse_sampler("euler").unwrap(),
        Sampler::Euler { steps: 10 }
    );
    assert_eq!(
        parse_sampler("euler-4").unwrap(),
        Sampler::Euler { steps: 4 }
    );
    assert!(parse_sampler("euler-0").is_err());
    assert!(parse_sampler("rk4").is_err());
    assert_eq!(parse_sampler("warm-1").unwrap(), Sampler::Warm { steps: 1 });
    assert_eq!(parse_sampler("warm:2").unwrap(), Sampler::Warm { steps: 2 });
    for bad in ["warm-0", "warm-5", "warm", "warm-x"] {
        let e = parse_sampler(bad).unwrap_err();
        assert!(e.contains("warm-N"), "{bad}: {e}");
    }
    for s in [
        Sampler::TwoStep,
        Sampler::Euler { steps: 7 },
        Sampler::Warm { steps: 2 },
    ] {
        assert_eq!(parse_sampler(&sampler_name(s)).unwrap(), s);
    }
    assert_eq!(
        sampler_json(Sampler::TwoStep),
        serde_json::json!({"kind": "two_step"})
    );
    assert_eq!(
        sampler_json(Sampler::Warm { steps: 1 }),
        serde_json::json!({"kind": "warm", "steps": 1})
    );
}

/// Every wire name parses back to its value, through strum and through clap alike, and
/// the names the replies, labels and flags have always used are unchanged.
fn round_trips<T>(expected: &[&str])
where
    T: VariantArray + ValueEnum + Copy + PartialEq + std::fmt::Debug + Into<&'static str>,
    T: std::str::FromStr,
{
    let names: Vec<&'static str> = T::VARIANTS.iter().map(|v| (*v).into()).collect();
    assert_eq!(names, expected);
    for (v, name) in T::VARIANTS.iter().zip(&names) {
        assert_eq!(name.parse::<T>().ok(), Some(*v), "{name}");
        assert_eq!(
            <T as ValueEnum>::from_str(name, false),
            Ok(*v),
            "clap {name}"
        );
    }
}

#[test]
fn every_wire_name_round_trips() {
    round_trips::<ChunkKind>(&["full", "reuse"]);
    round_trips::<FullReason>(&[
        "cold",
        "periodic",
        "prompt_changed",
        "cameras_changed",
        "image_size_changed",
        "mode_changed",
        "reuse_disabled",
        "drift",
    ]);
    round_trips::<ReuseMode>(&["attention", "layer"]);
    round_trips::<DriftMetric>(&["key-cosine", "changed-fraction"]);
    round_trips::<Variant>(&["pi0", "pi05", "smolvla"]);
    round_trips::<GuidanceMode>(&["constant", "vjp"]);
    round_trips::<RtcStatus>(&["guided", "measured", "cold"]);
    round_trips::<RtcSource>(&["request", "estimated", "clamped"]);
    round_trips::<ColdReason>(&[
        "no_committed_chunk",
        "prompt_changed",
        "committed_chunk_exhausted",
    ]);
    round_trips::<EvictionReason>(&["ttl", "capacity", "closed"]);
}

#[test]
fn old_names_are_still_read_but_never_written() {
    assert_eq!("full".parse::<ReuseMode>(), Ok(ReuseMode::Layer));
    assert_eq!(
        <ReuseMode as ValueEnum>::from_str("full", false),
        Ok(ReuseMode::Layer)
    );
    assert_eq!(ReuseMode::Layer.as_str(), "layer");
    assert!("fast".parse::<ReuseMode>().is_err());
}

#[test]
fn model_values_meet_their_names_here() {
    use crate::model::ReuseMode as M;
    assert_eq!(M::Layer.wire_name(), "layer");
    assert_eq!(M::from(ReuseMode::Attention), M::Attention);
    assert_eq!(
        crate::model::FullReason::ImageSizeChanged.wire_name(),
        "image_size_changed"
    );
}
