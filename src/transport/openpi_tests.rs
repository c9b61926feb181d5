//! Unit tests of the openpi mapping: layouts, the rtc map, client-key errors and hostile keys.

use super::*;

fn model() -> ModelMetadata {
    ModelMetadata {
        name: "t".into(),
        variant: crate::model::Variant::Pi0,
        cameras: vec!["base_0_rgb".into(), "left_wrist_0_rgb".into()],
        image_size: 32,
        action_horizon: 4,
        action_dim: 8,
        state_dim: 8,
        state_scale: Vec::new(),
        max_prompt_tokens: 16,
        adaptor_fitted: false,
        two_step_mid_time: 0.3,
        action_steps: 4,
        tokenizer: "byte-level",
        weights: "seeded".into(),
        dtype: "f32",
        device: "cpu".into(),
    }
}

fn img(shape: &[usize]) -> Value {
    let n: usize = shape.iter().product();
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(vec![9; n])),
        (Value::Binary(b"dtype".to_vec()), Value::from("|u1")),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

fn auto() -> OpenpiMapping {
    OpenpiMapping::new(&MappingOptions::default(), &model()).unwrap()
}

#[test]
fn libero_droid_and_aloha_reach_the_model_cameras() {
    let libero = str_map([
        ("observation/image", img(&[4, 4, 3])),
        ("observation/wrist_image", img(&[4, 4, 3])),
        ("observation/state", f32_array(&[1.0; 8], &[8])),
        ("prompt", Value::from("pick up the bowl")),
    ]);
    let (req, answer) = auto().request(&libero).unwrap();
    let dim = answer.action_dim;
    let cams: Vec<_> = req
        .observation
        .images
        .iter()
        .map(|i| i.0.as_str())
        .collect();
    assert_eq!(cams, ["base_0_rgb", "left_wrist_0_rgb"]);
    assert_eq!((req.observation.state.len(), dim), (8, 7));
    assert_eq!(req.observation.prompt, "pick up the bowl");

    let droid = str_map([
        ("observation/exterior_image_1_left", img(&[4, 4, 3])),
        ("observation/joint_position", f32_array(&[0.5; 7], &[7])),
        ("observation/gripper_position", f32_array(&[1.0], &[1])),
    ]);
    let (req, answer) = auto().request(&droid).unwrap();
    let dim = answer.action_dim;
    assert_eq!(req.observation.images[0].0, "base_0_rgb");
    assert_eq!(
        req.observation.state,
        [0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 1.0]
    );
    assert_eq!(dim, 8);

    // ALOHA: nested images, CHW; the right wrist has no slot in a 2-camera model.
    let aloha = str_map([
        (
            "images",
            str_map([
                ("cam_high", img(&[3, 4, 4])),
                ("cam_right_wrist", img(&[3, 4, 4])),
            ]),
        ),
        ("state", f32_array(&[0.0; 14], &[14])),
    ]);
    let (req, answer) = auto().request(&aloha).unwrap();
    let dim = answer.action_dim;
    assert_eq!(req.observation.images.len(), 1);
    assert_eq!(req.observation.images[0].1, 4);
    assert_eq!(
        dim, 8,
        "trimmed to the model's dim when the layout's is larger"
    );
}

#[test]
fn the_rtc_map_is_read_and_checked() {
    let with = |rtc: Value| {
        str_map([
            ("observation/image", img(&[4, 4, 3])),
            ("prompt", Value::from("go")),
            ("rtc", rtc),
        ])
    };
    let rtc = str_map([
        ("executed", Value::from(3u64)),
        ("delay", Value::from(2u64)),
        ("hz", Value::F64(50.0)),
        ("guidance", Value::from(false)),
    ]);
    let (req, _) = auto().request(&with(rtc)).unwrap();
    let r = req.rtc.unwrap();
    assert_eq!((r.executed, r.delay, r.horizon), (Some(3), Some(2), None));
    assert_eq!((r.hz, r.guidance), (Some(50.0), false));
    // An empty map turns RTC on with everything estimated; nil leaves it off.
    let (req, _) = auto().request(&with(Value::Map(vec![]))).unwrap();
    assert_eq!(req.rtc.map(|r| r.guidance), Some(true));
    assert!(auto().request(&with(Value::Nil)).unwrap().0.rtc.is_none());
    for (bad, field) in [
        (str_map([("delay", Value::from(-1))]), "rtc.delay"),
        (str_map([("lag", Value::from(1u64))]), "rtc.lag"),
        (Value::from(3u64), "rtc"),
    ] {
        let err = auto().request(&with(bad)).unwrap_err().to_string();
        assert!(err.contains(field), "{err}");
    }
}

#[test]
fn the_warm_start_shift_is_read_and_checked() {
    let with = |executed: Value| {
        str_map([
            ("observation/image", img(&[4, 4, 3])),
            ("prompt", Value::from("go")),
            ("executed", executed),
        ])
    };
    assert_eq!(
        auto().request(&with(Value::from(2u64))).unwrap().0.executed,
        Some(2)
    );
    assert_eq!(auto().request(&with(Value::Nil)).unwrap().0.executed, None);
    for bad in [Value::from(-1), Value::from("2"), Value::F64(1.5)] {
        let err = auto().request(&with(bad)).unwrap_err().to_string();
        assert!(err.contains("executed"), "{err}");
    }
}

/// One long key over a map of many short ones: spelling out every leaf's path would
/// build the long key once per leaf (8 GB here), and a listing of the first 20 paths
/// would quote it 20 times.
#[test]
fn a_long_key_over_many_leaves_costs_its_bytes_once() {
    let long = "k".repeat(1_000_000);
    let leaves: Vec<(Value, Value)> = (0..8_000u32)
        .map(|i| (Value::from(format!("{i:x}")), Value::Nil))
        .collect();
    let obs = Value::Map(vec![(Value::from(long.as_str()), Value::Map(leaves))]);
    let e = auto().request(&obs).unwrap_err().to_string();
    assert!(
        e.contains("no recognised camera"),
        "{}",
        &e[..200.min(e.len())]
    );
    assert!(e.len() < 4096, "a {} byte error", e.len());
    // The listing names the first paths, cut, and says there are more.
    assert!(e.contains(&format!("{}...", "k".repeat(64))), "{e}");
    assert!(e.ends_with(", ...]"), "{e}");

    // The same shape under a real camera key's prefix is still found by its path.
    let mut deep = vec![(Value::from(long.as_str()), Value::Nil); 2];
    deep.push((Value::from("image"), img(&[4, 4, 3])));
    let obs = str_map([("observation", Value::Map(deep))]);
    let (req, _) = auto().request(&obs).unwrap();
    assert_eq!(req.observation.images[0].0, "base_0_rgb");

    // An unknown rtc key is quoted cut, not whole.
    let obs = str_map([
        ("observation/image", img(&[4, 4, 3])),
        (
            "rtc",
            Value::Map(vec![(Value::from(long.as_str()), Value::Nil)]),
        ),
    ]);
    let e = auto().request(&obs).unwrap_err().to_string();
    assert!(
        e.len() < 512 && e.contains("rtc.kkk"),
        "{}",
        &e[..200.min(e.len())]
    );
}

#[test]
fn model_errors_are_named_by_the_clients_keys() {
    let droid = str_map([
        ("observation/exterior_image_1_left", img(&[4, 4, 3])),
        ("observation/joint_position", f32_array(&[0.5; 7], &[7])),
        ("observation/gripper_position", f32_array(&[1.0], &[1])),
    ]);
    let (_, answer) = auto().request(&droid).unwrap();
    let field = |model: &str| match answer.in_client_keys(invalid(model, "bad")) {
        EngineError::InvalidInput { field, .. } => field,
        other => panic!("{other}"),
    };
    assert_eq!(
        field("images.base_0_rgb.height"),
        "observation/exterior_image_1_left.height"
    );
    assert_eq!(
        field("state[3]"),
        "observation/joint_position + observation/gripper_position[3]"
    );
    // Not a prefix match on a longer name, and other fields stay as they are.
    assert_eq!(field("images.base_0_rgbx"), "images.base_0_rgbx");
    assert_eq!(field("prompt"), "prompt");
}

#[test]
fn custom_cameras_and_unrecognised_observations() {
    let opts = MappingOptions {
        cameras: vec!["front=left_wrist_0_rgb".into()],
        state: vec!["joints".into()],
        action_dim: 6,
        ..Default::default()
    };
    let m = OpenpiMapping::new(&opts, &model()).unwrap();
    let obs = str_map([
        ("front", img(&[2, 2, 3])),
        ("joints", f32_array(&[1.0, 2.0], &[2])),
    ]);
    let (req, answer) = m.request(&obs).unwrap();
    let dim = answer.action_dim;
    assert_eq!(req.observation.images[0].0, "left_wrist_0_rgb");
    assert_eq!((req.observation.state.len(), dim), (2, 6));

    let bad = MappingOptions {
        cameras: vec!["front=nope".into()],
        ..Default::default()
    };
    assert!(OpenpiMapping::new(&bad, &model()).is_err());

    // A LeRobot policy's camera by its short name.
    let mut lerobot = model();
    lerobot.cameras = vec!["observation.images.top".into()];
    let short = MappingOptions {
        cameras: vec!["observation/image=top".into()],
        ..Default::default()
    };
    let m = OpenpiMapping::new(&short, &lerobot).unwrap();
    let (req, _) = m
        .request(&str_map([("observation/image", img(&[2, 2, 3]))]))
        .unwrap();
    assert_eq!(req.observation.images[0].0, "observation.images.top");

    let e = auto()
        .request(&str_map([("observation/foo", img(&[2, 2, 3]))]))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("no recognised camera") && e.contains("observation/foo"),
        "{e}"
    );
    let e = auto()
        .request(&str_map([("observation/image", img(&[2, 2]))]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("observation/image.shape"), "{e}");
}
