//! Request preparation by family, without a model: cameras, state, prompt and images.

use crate::model::input::image::{patchify, patchify_f32};
use crate::model::input::preprocess::*;
use crate::model::input::robot_io::{NormMode, Normalizer};
use crate::model::input::tokenizer::{BOS_ID, BYTE_OFFSET};

const TOP: &str = "observation.images.top";
const WRIST: &str = "observation.images.wrist";

fn tiny() -> ModelConfig {
    ModelConfig::preset("tiny").unwrap()
}

/// A LeRobot-style model: two `observation.images.*` cameras, a 2-value robot state
/// normalised by mean / std, and the robot's `cam_high` renamed to the top camera.
fn lerobot(variant: Variant) -> (ModelConfig, RobotIo) {
    let mut cfg = tiny();
    cfg.variant = variant;
    cfg.cameras = vec![TOP.into(), WRIST.into()];
    cfg.max_prompt_tokens = 96;
    let io = RobotIo {
        state_dim: 2,
        action_dim: 2,
        state: Normalizer {
            mode: NormMode::MeanStd,
            a: vec![1.0, -2.0],
            b: vec![3.0, 2.0],
            eps: 0.0,
        },
        action: Normalizer::identity(),
        action_steps: 1,
        preprocessing: Preprocessing::LeRobot,
        camera_aliases: vec![("observation.images.cam_high".into(), TOP.into())],
    };
    (cfg, io)
}

fn frame(h: usize, w: usize, seed: usize) -> Vec<u8> {
    (0..h * w * 3)
        .map(|i| ((i * 37 + seed * 101) % 251) as u8)
        .collect()
}

fn obs<'a>(
    images: &[(&'a str, &'a [u8], usize)],
    state: &'a [f32],
    prompt: &'a str,
) -> Observation<'a> {
    Observation {
        images: images
            .iter()
            .map(|&(name, data, size)| (name, ImageView::new(size, size, data, name).unwrap()))
            .collect(),
        state,
        prompt,
    }
}

fn prepare(pre: &Preprocessor, o: &Observation) -> Result<Prepared> {
    pre.prepare(o, &PromptTokenizer::Bytes, &Device::Cpu)
}

fn err(pre: &Preprocessor, o: &Observation) -> String {
    prepare(pre, o).err().unwrap().to_string()
}

/// The prompt text back from the byte tokenizer's ids.
fn text(p: &Prepared) -> String {
    assert_eq!(p.token_ids[0], BOS_ID);
    let bytes: Vec<u8> = p.token_ids[1..]
        .iter()
        .map(|&t| (t - BYTE_OFFSET) as u8)
        .collect();
    String::from_utf8(bytes).unwrap()
}

fn patches(p: &Prepared) -> Vec<f32> {
    p.patches.flatten_all().unwrap().to_vec1().unwrap()
}

#[test]
fn openpi_state_is_in_model_units_checked_and_padded() {
    let pre = Preprocessor::new(&tiny(), None);
    assert_eq!(pre.family(), Preprocessing::Openpi);
    let f = frame(32, 32, 1);
    let p = prepare(&pre, &obs(&[("base_0_rgb", &f, 32)], &[0.5, -0.25], "go")).unwrap();
    assert_eq!(p.state, [0.5, -0.25, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    let msg = err(&pre, &obs(&[("base_0_rgb", &f, 32)], &[0.0; 9], "go"));
    assert!(
        msg.contains("invalid state") && msg.contains("at most 8"),
        "{msg}"
    );
    let msg = err(
        &pre,
        &obs(&[("base_0_rgb", &f, 32)], &[0.0, f32::INFINITY], "go"),
    );
    assert!(msg.contains("state[1]"), "{msg}");
}

#[test]
fn lerobot_state_is_the_robots_normalised_then_padded() {
    let (cfg, io) = lerobot(Variant::Pi0);
    let pre = Preprocessor::new(&cfg, Some(&io));
    assert_eq!(pre.family(), Preprocessing::LeRobot);
    let f = frame(32, 32, 1);
    // (x - mean) / std: (4 - 1) / 3 and (-2 + 2) / 2.
    let p = prepare(&pre, &obs(&[("top", &f, 32)], &[4.0, -2.0], "go")).unwrap();
    assert_eq!(p.state, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    // The robot's length exactly: a shorter state is not padded for it.
    let msg = err(&pre, &obs(&[("top", &f, 32)], &[4.0], "go"));
    assert!(
        msg.contains("invalid state") && msg.contains("has 2"),
        "{msg}"
    );
    let msg = err(&pre, &obs(&[("top", &f, 32)], &[f32::NAN, 0.0], "go"));
    assert!(msg.contains("state[0]"), "{msg}");
}

#[test]
fn cameras_answer_to_short_names_and_renamed_robot_keys() {
    let (cfg, io) = lerobot(Variant::Pi0);
    let pre = Preprocessor::new(&cfg, Some(&io));
    let (a, b) = (frame(32, 32, 1), frame(32, 32, 2));
    let state = [1.0, -2.0];
    let cams = |images: &[(&str, &[u8], usize)]| {
        prepare(&pre, &obs(images, &state, "go")).unwrap().cameras
    };
    // Model order, whatever the request's; a camera left out is masked.
    assert_eq!(cams(&[("wrist", &b, 32), (TOP, &a, 32)]), [TOP, WRIST]);
    assert_eq!(cams(&[("cam_high", &a, 32)]), [TOP]);
    assert_eq!(cams(&[("observation.images.cam_high", &a, 32)]), [TOP]);
    let p = prepare(&pre, &obs(&[(WRIST, &b, 32)], &state, "go")).unwrap();
    assert_eq!(
        p.patches.dims(),
        [cfg.vision.tokens_per_image(), cfg.vision.patch_features()]
    );

    let msg = err(&pre, &obs(&[("side", &a, 32)], &state, "go"));
    assert!(
        msg.contains("images.side") && msg.contains(TOP) && msg.contains(WRIST),
        "{msg}"
    );
    let msg = err(
        &pre,
        &obs(&[("top", &a, 32), ("cam_high", &b, 32)], &state, "go"),
    );
    assert!(
        msg.contains("images.cam_high") && msg.contains("given twice"),
        "{msg}"
    );
    let msg = err(&pre, &obs(&[], &state, "go"));
    assert!(msg.contains("invalid images"), "{msg}");
    // Without the LeRobot side, the renamed keys are not cameras.
    let plain = Preprocessor::new(&cfg, None);
    assert!(err(&plain, &obs(&[("cam_high", &a, 32)], &[0.0], "go")).contains("images.cam_high"));
}

#[test]
fn prompt_text_follows_the_family_and_variant() {
    let task = " pick_up ";
    let f = frame(32, 32, 1);
    let openpi = Preprocessor::new(&tiny(), None);
    let p = prepare(&openpi, &obs(&[("base_0_rgb", &f, 32)], &[0.0], task)).unwrap();
    assert_eq!(text(&p), "pick up\n");

    let (cfg, io) = lerobot(Variant::Pi0);
    let pre = Preprocessor::new(&cfg, Some(&io));
    let p = prepare(&pre, &obs(&[("top", &f, 32)], &[4.0, -2.0], task)).unwrap();
    assert_eq!(text(&p), " pick_up \n");

    // pi0.5 writes the normalised state before padding: 1.0 is bin 255, 0.0 bin 128.
    let (cfg, io) = lerobot(Variant::Pi05);
    let pre = Preprocessor::new(&cfg, Some(&io));
    let p = prepare(&pre, &obs(&[("top", &f, 32)], &[4.0, -2.0], task)).unwrap();
    assert_eq!(text(&p), "Task: pick up, State: 255 128;\nAction: ");
}

#[test]
fn frames_are_resized_by_the_familys_resize() {
    let (cfg, io) = lerobot(Variant::Pi0);
    let lerobot = Preprocessor::new(&cfg, Some(&io));
    let openpi = Preprocessor::new(&cfg, None);
    let v = &cfg.vision;
    let patch = |pre: &Preprocessor, data: &[u8], size: usize, state: &[f32]| {
        patches(&prepare(pre, &obs(&[(TOP, data, size)], state, "go")).unwrap())
    };
    // At the model's resolution both only scale the bytes to [-1, 1].
    let native = frame(32, 32, 3);
    assert_eq!(
        patch(&lerobot, &native, 32, &[0.0, 0.0]),
        patch(&openpi, &native, 32, &[0.0])
    );
    // Off it, each family has its own filter.
    let other = frame(48, 48, 4);
    let img = ImageView::new(48, 48, &other, "f").unwrap();
    let (mut want_lerobot, mut want_openpi) = (Vec::new(), Vec::new());
    let square = crate::model::input::resize_torch::resize_with_pad(&img, v.image_size);
    patchify_f32(&square, v.image_size, v.patch_size, &mut want_lerobot);
    let square = crate::model::input::resize::resize_with_pad(&img, v.image_size);
    patchify(&square, v.image_size, v.patch_size, &mut want_openpi);
    assert_ne!(want_lerobot, want_openpi);
    assert_eq!(patch(&lerobot, &other, 48, &[0.0, 0.0]), want_lerobot);
    assert_eq!(patch(&openpi, &other, 48, &[0.0]), want_openpi);
}
