//! The adaptor's serving side: coefficients, the combine formula and the file format.

use crate::model::sampling::adaptor::*;
use crate::model::sampling::schedule::MidTime;
use std::collections::HashMap;

const H: usize = 8;
const D: usize = 4;

fn randn(rng: &mut ChaCha8Rng, shape: (usize, usize), mean: f32, std: f32) -> Tensor {
    let normal = Normal::new(mean, std).unwrap();
    let v: Vec<f32> = (0..shape.0 * shape.1).map(|_| normal.sample(rng)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

#[test]
fn unfitted_adaptor_gives_plain_coefficients_exactly() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let adaptor = Adaptor::new_unfitted(H, D, 16, 7, MidTime::PAPER, &Device::Cpu).unwrap();
    let v0 = randn(&mut rng, (H, D), 0.3, 2.0);
    let c = adaptor.coefficients(&v0).unwrap();
    assert_eq!(c.alpha.dims(), [D]);
    assert_eq!(c.bias.dims(), [H, D]);
    assert!(flat(&c.alpha).iter().all(|&a| a == -0.7));
    assert!(flat(&c.beta).iter().all(|&b| b == -0.3));
    assert!(flat(&c.bias).iter().all(|&b| b == 0.0));
    // At another mid time, that time's plain coefficients.
    let mid = MidTime::new(0.6).unwrap();
    let at = Adaptor::new_unfitted(H, D, 16, 7, mid, &Device::Cpu).unwrap();
    let c = at.coefficients(&v0).unwrap();
    assert!(flat(&c.alpha).iter().all(|&a| a == mid.plain_alpha()));
    assert!(flat(&c.beta).iter().all(|&b| b == -0.6));
}

#[test]
fn plain_combine_is_two_euler_steps() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let (x, v0, vm) = (
        randn(&mut rng, (H, D), 0.0, 1.0),
        randn(&mut rng, (H, D), 0.0, 1.0),
        randn(&mut rng, (H, D), 0.0, 1.0),
    );
    let c = TwoStepCoefficients::plain(H, D, MidTime::PAPER, &Device::Cpu).unwrap();
    let got = flat(&c.combine(&x, &v0, &vm).unwrap());
    let (xs, v0s, vms) = (flat(&x), flat(&v0), flat(&vm));
    for i in 0..H * D {
        assert_eq!(got[i], xs[i] - 0.7 * v0s[i] - 0.3 * vms[i], "element {i}");
    }
    let half = TwoStepCoefficients::plain(H, D, MidTime::new(0.5).unwrap(), &Device::Cpu);
    let got = flat(&half.unwrap().combine(&x, &v0, &vm).unwrap());
    for i in 0..H * D {
        assert_eq!(got[i], xs[i] - 0.5 * v0s[i] - 0.5 * vms[i], "element {i}");
    }
    // A wrong shape is refused rather than broadcast.
    let bad = Tensor::zeros((H, D + 1), DType::F32, &Device::Cpu).unwrap();
    assert!(c.combine(&bad, &v0, &vm).is_err());
}

#[test]
fn save_load_round_trips_bit_exactly() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mid = MidTime::new(0.55).unwrap();
    let mut a = Adaptor::new_unfitted(H, D, 12, 5, mid, &Device::Cpu).unwrap();
    // Non-trivial second layer so the round trip covers every tensor.
    a.weights.fc2_weight = randn(&mut rng, (out_dim(H, D), 12), 0.0, 0.1);
    a.weights.fc2_bias = randn(&mut rng, (1, out_dim(H, D)), 0.0, 0.1)
        .squeeze(0)
        .unwrap();
    a.weights.fc1_bias = randn(&mut rng, (1, 12), 0.0, 0.1).squeeze(0).unwrap();
    a.input_scale = 0.37;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("adaptor.safetensors");
    a.save(&path).unwrap();
    let b = Adaptor::load(&path, H, D, &Device::Cpu).unwrap();
    assert_eq!((b.horizon(), b.action_dim(), b.hidden()), (H, D, 12));
    assert_eq!(a.input_scale.to_bits(), b.input_scale.to_bits());
    assert_eq!(b.mid_time(), mid);
    for (x, y) in a.weights.tensors().into_iter().zip(b.weights.tensors()) {
        let bits = |t: &Tensor| flat(t).iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(x), bits(y));
    }
    let v0 = randn(&mut rng, (H, D), 0.0, 1.0);
    let (ca, cb) = (a.coefficients(&v0).unwrap(), b.coefficients(&v0).unwrap());
    assert_eq!(flat(&ca.bias), flat(&cb.bias));
    assert_eq!(flat(&ca.alpha), flat(&cb.alpha));
}

/// An adaptor with a non-zero second layer, so every output depends on v0.
fn random_adaptor(rng: &mut ChaCha8Rng, hidden: usize) -> Adaptor {
    let mut a = Adaptor::new_unfitted(H, D, hidden, 9, MidTime::PAPER, &Device::Cpu).unwrap();
    a.weights.fc2_weight = randn(rng, (out_dim(H, D), hidden), 0.0, 0.3);
    a.input_scale = 0.5;
    a
}

#[test]
fn batched_coefficients_and_combine_match_one_request_at_a_time() {
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let a = random_adaptor(&mut rng, 10);
    let n = 5;
    // One request per row: (x_start, v0, v_mid).
    let requests: Vec<[Tensor; 3]> = (0..n)
        .map(|_| [(); 3].map(|_| randn(&mut rng, (H, D), 0.0, 1.5)))
        .collect();
    let [x, v0, vm] = [0, 1, 2].map(|f| {
        let field: Vec<&Tensor> = requests.iter().map(|r| &r[f]).collect();
        Tensor::stack(&field, 0).unwrap()
    });
    let batch = a.batch_coefficients(&v0).unwrap();
    assert_eq!(batch.alpha.dims(), [n, 1, D]);
    assert_eq!(batch.bias.dims(), [n, H, D]);
    let batched = batch.combine(&x, &v0, &vm).unwrap();
    for (i, [x, v0, vm]) in requests.iter().enumerate() {
        let one = a.coefficients(v0).unwrap();
        let single = one.combine(x, v0, vm).unwrap();
        let diff = crate::model::test_util::max_abs_diff(&batched.get(i).unwrap(), &single);
        assert!(
            diff < 1e-5,
            "request {i}: batched and single differ by {diff}"
        );
        // The second layer is not zero, so the coefficients are not the plain ones.
        assert!(flat(&one.alpha)
            .iter()
            .any(|&v| v != MidTime::PAPER.plain_alpha()));
    }
    let wrong = Tensor::zeros((n, H + 1, D), DType::F32, &Device::Cpu).unwrap();
    assert!(a.batch_coefficients(&wrong).is_err());
}

#[test]
fn an_adaptor_over_variables_follows_them_and_its_snapshot_does_not() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let a = random_adaptor(&mut rng, 6);
    let vars = a
        .weights()
        .try_map(|t| Ok(candle_core::Var::from_tensor(t)?.into_inner()))
        .unwrap();
    let live = Adaptor::from_weights(H, D, vars.clone(), a.input_scale(), a.mid_time()).unwrap();
    let frozen = live.snapshot().unwrap();
    let v0 = randn(&mut rng, (H, D), 0.0, 1.0);
    let before = flat(&live.coefficients(&v0).unwrap().bias);
    // What an optimiser step does: overwrite the variable's storage in place.
    let fc2_bias = candle_core::Var::from_tensor(&vars.fc2_bias).unwrap();
    fc2_bias
        .set(&Tensor::ones(out_dim(H, D), DType::F32, &Device::Cpu).unwrap())
        .unwrap();
    let after = flat(&live.coefficients(&v0).unwrap().bias);
    assert!(before
        .iter()
        .zip(&after)
        .all(|(b, a)| (a - b - 1.0).abs() < 1e-5));
    assert_eq!(flat(&frozen.coefficients(&v0).unwrap().bias), before);

    // Mis-shaped weights are refused, naming the tensor.
    let mut bad = a.weights().clone();
    bad.fc2_bias = Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap();
    match Adaptor::from_weights(H, D, bad, 1.0, MidTime::PAPER) {
        Err(ModelError::TensorShape { name, .. }) => assert_eq!(name, FC2_BIAS),
        other => panic!("expected a shape error, got {other:?}"),
    }
    assert!(Adaptor::from_weights(H, D, a.weights().clone(), f32::NAN, MidTime::PAPER).is_err());
}

/// An adaptor file as written before the mid time was recorded (or with `extra`).
fn write_tensors(path: &Path, drop: &str, fc1_in: usize) {
    write_tensors_with(path, drop, fc1_in, &[]);
}

fn write_tensors_with(path: &Path, drop: &str, fc1_in: usize, extra: &[(&'static str, Tensor)]) {
    let dev = Device::Cpu;
    let hidden = 6;
    let m = out_dim(H, D);
    let mut t: HashMap<&str, Tensor> = HashMap::from([
        (
            FC1_WEIGHT,
            Tensor::zeros((hidden, fc1_in), DType::F32, &dev).unwrap(),
        ),
        (FC1_BIAS, Tensor::zeros(hidden, DType::F32, &dev).unwrap()),
        (
            FC2_WEIGHT,
            Tensor::zeros((m, hidden), DType::F32, &dev).unwrap(),
        ),
        (FC2_BIAS, Tensor::zeros(m, DType::F32, &dev).unwrap()),
        (INPUT_SCALE, Tensor::new(&[1f32], &dev).unwrap()),
    ]);
    t.remove(drop);
    t.extend(extra.iter().cloned());
    candle_core::safetensors::save(&t, path).unwrap();
}

#[test]
fn load_rejects_bad_files_naming_the_tensor() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.safetensors");

    // fc1 built for another horizon: H*D of the model is 32, the file says 40.
    write_tensors(&path, "", H * D + D * 2);
    match Adaptor::load(&path, H, D, &Device::Cpu) {
        Err(ModelError::TensorShape {
            name,
            expected,
            actual,
        }) => {
            assert_eq!(name, FC1_WEIGHT);
            assert_eq!(expected, vec![6, H * D]);
            assert_eq!(actual, vec![6, H * D + 2 * D]);
        }
        other => panic!("expected a shape error, got {other:?}"),
    }

    write_tensors(&path, FC2_BIAS, H * D);
    match Adaptor::load(&path, H, D, &Device::Cpu) {
        Err(e @ ModelError::MissingTensor { .. }) => assert!(e.to_string().contains(FC2_BIAS)),
        other => panic!("expected a missing tensor error, got {other:?}"),
    }

    // A well-formed file loads, at the paper's mid time when it records none.
    write_tensors(&path, "", H * D);
    let old = Adaptor::load(&path, H, D, &Device::Cpu).unwrap();
    assert_eq!((old.hidden(), old.mid_time()), (6, MidTime::PAPER));
    // A recorded mid time outside (0, 1) is refused naming the tensor.
    let bad_mid = Tensor::new(&[1.5f32], &Device::Cpu).unwrap();
    write_tensors_with(&path, "", H * D, &[(MID_TIME, bad_mid)]);
    let e = Adaptor::load(&path, H, D, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(e.contains(MID_TIME) && e.contains("1.5"), "{e}");
    // A missing file is an I/O error naming the path.
    let missing = dir.path().join("nope.safetensors");
    assert!(matches!(
        Adaptor::load(&missing, H, D, &Device::Cpu),
        Err(ModelError::Io { .. })
    ));
}
