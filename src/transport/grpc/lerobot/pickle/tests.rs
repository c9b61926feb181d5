//! The pickles of `tests/fixtures/lerobot_async/` are Python's own, of LeRobot 0.6.1's
//! dataclasses (`tests/reference/make_async_fixtures.py`); the hostile ones are made here
//! opcode by opcode.

use super::*;
use crate::engine::EngineError;

fn fixture(name: &str) -> Vec<u8> {
    let path = format!(
        "{}/tests/fixtures/lerobot_async/{name}",
        env!("CARGO_MANIFEST_DIR")
    );
    std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"))
}

fn message(e: EngineError) -> String {
    match e {
        EngineError::InvalidInput { field, message } => format!("{field}: {message}"),
        other => panic!("not an invalid-input error: {other:?}"),
    }
}

#[test]
fn reads_the_robot_clients_policy_setup() {
    let s = policy_setup(fixture("setup.pkl")).unwrap();
    assert_eq!(s.policy_type, "pi0");
    assert_eq!(s.pretrained_name_or_path, "user/model");
    assert_eq!(s.actions_per_chunk, 7);
    assert_eq!(s.device, "cpu");
    assert_eq!(
        s.rename_map,
        vec![(
            "observation.images.front".to_string(),
            "observation.images.scene".to_string()
        )]
    );
    let keys: Vec<_> = s.lerobot_features.iter().map(|(k, _)| k.as_str()).collect();
    assert_eq!(
        keys,
        [
            "observation.state",
            "observation.images.front",
            "observation.images.wrist"
        ]
    );
    let state = &s.lerobot_features[0].1;
    assert_eq!(state.dtype, "float32");
    assert_eq!(state.shape, [3]);
    assert_eq!(state.names, ["shoulder.pos", "elbow.pos", "grip.pos"]);
    let front = &s.lerobot_features[1].1;
    assert_eq!(
        (front.dtype.as_str(), front.shape.as_slice()),
        ("image", &[6, 8, 3][..])
    );
}

fn check_observation(o: &Observation, must_go: bool) {
    assert_eq!(o.timestamp, 1700000000.25);
    assert_eq!(o.timestep, 41);
    assert_eq!(o.must_go, must_go);
    assert_eq!(o.get("shoulder.pos"), Some(&ObsValue::Number(1.5)));
    assert_eq!(
        o.get("elbow.pos"),
        Some(&ObsValue::Number(-2.25)),
        "np.float32"
    );
    assert_eq!(
        o.get("grip.pos"),
        Some(&ObsValue::Number(0.125)),
        "np.float64"
    );
    assert_eq!(
        o.get("task"),
        Some(&ObsValue::Text("pick up the red cube".into()))
    );
    let Some(ObsValue::Array(front)) = o.get("front") else {
        panic!("front is not an array: {:?}", o.get("front"));
    };
    assert_eq!(front.dtype, "|u1");
    assert_eq!(front.shape, [6, 8, 3]);
    let want: Vec<u8> = (0..6 * 8 * 3).map(|i| (i % 251) as u8).collect();
    assert_eq!(front.data, want);
    let Some(ObsValue::Array(wrist)) = o.get("wrist") else {
        panic!("no wrist array");
    };
    assert_eq!(
        (wrist.shape.as_slice(), &wrist.data[..]),
        (&[4, 4, 3][..], &[7u8; 48][..])
    );
}

#[test]
fn reads_observations_under_protocols_4_and_5() {
    check_observation(&observation(fixture("observation_p4.pkl")).unwrap(), true);
    check_observation(&observation(fixture("observation_p5.pkl")).unwrap(), false);
}

#[test]
fn refuses_other_globals_by_name_without_running_them() {
    let e = message(observation(fixture("evil_global.pkl")).unwrap_err());
    assert!(e.contains("`posix.system`"), "{e}");
    // The setup does not take numpy either: a class of one message is not the other's.
    let e = message(policy_setup(fixture("observation_p4.pkl")).unwrap_err());
    assert!(e.contains("TimedObservation"), "{e}");
    let e = message(observation(fixture("not_dataclass.pkl")).unwrap_err());
    assert!(
        e.starts_with("TimedObservation: expected a TimedObservation, got a dict"),
        "{e}"
    );
}

#[test]
fn refuses_opcodes_that_look_up_or_call_anything() {
    // Protocol 0's INST names a class inline; persistent ids and EXT refer to objects
    // outside the pickle.
    for (bytes, name) in [
        (&b"\x80\x04(ios\nsystem\nX\x02\x00\x00\x00ls."[..], "INST"),
        (&b"\x80\x04X\x01\x00\x00\x00aQ."[..], "BINPERSID"),
        (&b"\x80\x04\x82\x01."[..], "EXT"),
        (&b"\x80\x05\x97."[..], "NEXT_BUFFER"),
    ] {
        let e = message(observation(bytes).unwrap_err());
        assert!(e.contains(name), "{name}: {e}");
    }
    let e = message(observation(&b"\x80\x04cbuiltins\neval\n."[..]).unwrap_err());
    assert!(e.contains("`builtins.eval`"), "{e}");
}

#[test]
fn every_truncation_of_a_real_observation_is_refused() {
    let bytes = fixture("observation_p5.pkl");
    for n in 0..bytes.len() {
        assert!(
            observation(bytes[..n].to_vec()).is_err(),
            "{n} bytes accepted"
        );
    }
    let mut extra = bytes.clone();
    extra.push(b'.');
    let e = message(observation(extra).unwrap_err());
    assert!(e.contains("after STOP"), "{e}");
}

#[test]
fn wrong_field_kinds_name_the_field() {
    // TimedObservation(timestamp="x", ...): the class, then its dict with a string stamp.
    let mut p =
        b"\x80\x04\x8c\x1flerobot.async_inference.helpers\x8c\x10TimedObservation\x93)\x81}("
            .to_vec();
    p.extend(b"\x8c\x09timestamp\x8c\x01x\x8c\x08timestep\x4b\x01\x8c\x0bobservation}ub.");
    let e = message(observation(p).unwrap_err());
    assert_eq!(
        e,
        "TimedObservation.timestamp: expected a number, got a string"
    );
}

#[test]
fn a_length_past_the_end_is_truncation_not_allocation() {
    // BINBYTES8 claiming 2^60 bytes.
    let mut p = b"\x80\x04\x8e".to_vec();
    p.extend((1u64 << 60).to_le_bytes());
    let e = message(observation(p).unwrap_err());
    assert!(e.contains("ends early"), "{e}");
}

#[test]
fn self_referencing_containers_are_read_and_freed() {
    // l = []; l.append(l): EMPTY_LIST MEMOIZE BINGET 0 APPEND; then refused as not the
    // dataclass, without looping.
    let e = message(observation(&b"\x80\x04]\x94h\x00a."[..]).unwrap_err());
    assert!(e.contains("got a list"), "{e}");
}

#[test]
fn the_reply_is_a_pickled_list_of_timed_actions() {
    let a = [0.5f32, -1.0];
    let b = [2.0f32, 3.5];
    let bytes = timed_actions(&[
        TimedAction {
            timestamp: 10.0,
            timestep: 7,
            action: &a,
        },
        TimedAction {
            timestamp: 10.5,
            timestep: 1 << 40,
            action: &b,
        },
    ]);
    // Protocol 4, the two globals by name, every float as a big-endian double, and the
    // wide timestep as an 8-byte LONG1.
    assert_eq!(&bytes[..2], b"\x80\x04");
    let text = String::from_utf8_lossy(&bytes);
    assert!(text.contains("lerobot.async_inference.helpers") && text.contains("TimedAction"));
    assert!(text.contains("torch") && text.contains("tensor"));
    for v in [10.0f64, 10.5, 0.5, -1.0, 2.0, 3.5] {
        let mut op = vec![b'G'];
        op.extend(v.to_be_bytes());
        assert!(bytes.windows(9).any(|w| w == op), "{v} not written");
    }
    let mut long = vec![0x8a, 8];
    long.extend((1i64 << 40).to_le_bytes());
    assert!(bytes.windows(10).any(|w| w == long));
    assert_eq!(bytes.last(), Some(&b'.'));
}
