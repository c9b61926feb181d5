use crate::model::kernels::elementwise::*;
use crate::model::kernels::isa::Isa;
use crate::model::kernels::path::Compute;
use crate::model::kernels::rows::*;
use candle_core::Device;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Lengths around every vector width, so the scalar tails are exercised too.
const LENGTHS: [usize; 12] = [1, 3, 7, 8, 9, 15, 16, 17, 31, 33, 100, 257];

/// The variants this CPU runs (scalar always; AVX2 forced on an AVX-512 machine too).
fn variants() -> Vec<Isa> {
    let run: Vec<Isa> = Isa::ALL.into_iter().filter(|i| i.available()).collect();
    for i in Isa::ALL.into_iter().filter(|i| !i.available()) {
        eprintln!("the {i} kernels are not tested: this CPU lacks the instruction set");
    }
    run
}

fn random(len: usize, scale: f32, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..len).map(|_| rng.random_range(-scale..scale)).collect()
}

fn gelu_ref(x: f64) -> f64 {
    0.5 * x * (1.0 + (0.797_884_560_802_865_4 * (x + 0.044_715 * x * x * x)).tanh())
}

fn assert_close(got: &[f32], want: &[f64], tol: f64, what: &str) {
    assert_eq!(got.len(), want.len());
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let err = (*g as f64 - w).abs() / (1.0 + w.abs());
        assert!(err < tol, "{what}[{i}] = {g}, want {w} (len {})", got.len());
    }
}

#[test]
fn exp_agrees_with_the_reference_on_every_variant() {
    for isa in variants() {
        for (n, &len) in LENGTHS.iter().enumerate() {
            let x = random(len, 80.0, n as u64);
            let mut y = x.clone();
            exp_slice(isa, &mut y);
            for (i, (a, b)) in y.iter().zip(&x).enumerate() {
                let want = (*b as f64).exp();
                assert!(
                    ((*a as f64 - want) / want).abs() < 2e-6,
                    "{isa} exp[{i}]({b}) = {a}"
                );
            }
        }
        // The stated bound holds up to the ends of the range (where 2^n is extreme).
        let ends: Vec<f32> = (0..=64)
            .flat_map(|i| [-87.0 + i as f32 * 0.01, 88.0 - i as f32 * 0.01])
            .collect();
        let mut y = ends.clone();
        exp_slice(isa, &mut y);
        for (a, b) in y.iter().zip(&ends) {
            let want = (*b as f64).exp();
            let rel = ((*a as f64 - want) / want).abs();
            assert!(rel < 2e-6, "{isa} exp({b}) = {a}, relative error {rel:e}");
        }
        // Clamped, never inf or NaN.
        let mut ext = vec![-1000.0f32; 17];
        ext[3] = 1000.0;
        exp_slice(isa, &mut ext);
        assert!(ext[0] < 1e-37 && ext[3].is_finite(), "{isa}");
    }
}

#[test]
fn gelu_variants_agree_with_the_closed_form() {
    for isa in variants() {
        for (n, &len) in LENGTHS.iter().enumerate() {
            let x = random(len, 8.0, 100 + n as u64);
            let want: Vec<f64> = x.iter().map(|&v| gelu_ref(v as f64)).collect();
            let mut y = x.clone();
            gelu_slice(isa, &mut y);
            assert_close(&y, &want, 1e-5, &format!("{isa} gelu"));

            let up = random(len, 2.0, 200 + n as u64);
            let mut out = vec![0f32; len];
            gated_gelu_slice(isa, &x, &up, &mut out);
            let want: Vec<f64> = want.iter().zip(&up).map(|(g, &u)| g * u as f64).collect();
            assert_close(&out, &want, 1e-5, &format!("{isa} gated gelu"));

            let silu: Vec<f64> = x
                .iter()
                .zip(&up)
                .map(|(&g, &u)| g as f64 / (1.0 + (-g as f64).exp()) * u as f64)
                .collect();
            gated_silu_slice(isa, &x, &up, &mut out);
            assert_close(&out, &silu, 1e-5, &format!("{isa} gated silu"));
        }
        // Large inputs give 0 and x, not NaN.
        let mut big = vec![
            -1e4f32, 1e4, -1e4, 1e4, 0.0, 0.0, 0.0, 0.0, -1e4, 1e4, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            5.0,
        ];
        gelu_slice(isa, &mut big);
        assert!(
            big[0].abs() < 1e-30 && big[1] == 1e4 && big[8].abs() < 1e-30,
            "{isa} {big:?}"
        );
    }
}

#[test]
fn softmax_variants_agree_with_the_reference() {
    for isa in variants() {
        for (n, &len) in LENGTHS.iter().enumerate() {
            let rows = 3;
            let x = random(rows * len, 20.0, 300 + n as u64);
            let mut y = x.clone();
            softmax_rows_with(isa, &mut y, len);
            for (row, got) in x.chunks(len).zip(y.chunks(len)) {
                let max = row.iter().fold(f64::NEG_INFINITY, |m, &v| m.max(v as f64));
                let e: Vec<f64> = row.iter().map(|&v| (v as f64 - max).exp()).collect();
                let sum: f64 = e.iter().sum();
                let want: Vec<f64> = e.iter().map(|v| v / sum).collect();
                assert_close(got, &want, 2e-6, &format!("{isa} softmax"));
            }
        }
    }
}

#[test]
fn norm_variants_agree_with_the_reference() {
    for isa in variants() {
        for (n, &width) in LENGTHS.iter().enumerate() {
            let rows = 4;
            // An offset mean, where E[x^2] - mean^2 would lose digits.
            let x: Vec<f32> = random(rows * width, 3.0, 400 + n as u64)
                .into_iter()
                .map(|v| v + 10.0)
                .collect();
            let w = random(width, 2.0, 500 + n as u64);
            let b = random(width, 1.0, 600 + n as u64);
            let eps = 1e-6f32;

            let mut out = vec![0f32; x.len()];
            layer_norm_rows_with(isa, &x, &w, &b, eps, &mut out);
            let mut want = Vec::new();
            for row in x.chunks(width) {
                let mean = row.iter().map(|&v| v as f64).sum::<f64>() / width as f64;
                let var =
                    row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / width as f64;
                let inv = 1.0 / (var + eps as f64).sqrt();
                want.extend(
                    row.iter()
                        .zip(&w)
                        .zip(&b)
                        .map(|((&v, &w), &b)| (v as f64 - mean) * inv * w as f64 + b as f64),
                );
            }
            // One f32 rounding of a value ~10 amplified by 1/std (up to ~1.7 at width 3+).
            assert_close(&out, &want, 2e-5, &format!("{isa} layer norm"));

            for shift in [None, Some(&b)] {
                rms_norm_rows_with(isa, &x, &w, shift.map(Vec::as_slice), eps, &mut out);
                let mut want = Vec::new();
                for row in x.chunks(width) {
                    let ms = row.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / width as f64;
                    let inv = 1.0 / (ms + eps as f64).sqrt();
                    want.extend(row.iter().enumerate().map(|(i, &v)| {
                        v as f64 * inv * w[i] as f64 + shift.map_or(0.0, |s| s[i] as f64)
                    }));
                }
                assert_close(&out, &want, 1e-5, &format!("{isa} rms norm"));
            }
        }
    }
}

/// Every route a policy can run: the fast kernels at each instruction set this CPU has,
/// candle's ops, and the traced route.
fn routes() -> Vec<Compute> {
    let mut all: Vec<Compute> = variants().into_iter().map(Compute::Fast).collect();
    all.extend([Compute::Generic, Compute::Traced]);
    all
}

#[test]
fn tensor_kernels_match_candle_on_every_route() {
    let dev = Device::Cpu;
    let diff = crate::model::test_util::max_abs_diff;
    let x = Tensor::randn(0f32, 2.0, (7, 3, 10), &dev).unwrap();
    let gate = x.narrow(2, 0, 5).unwrap();
    let up = x.narrow(2, 5, 5).unwrap();
    let want_gelu = gate.gelu().unwrap().mul(&up).unwrap();
    let want_silu = candle_nn::ops::silu(&gate).unwrap().mul(&up).unwrap();
    let s = Tensor::randn(0f32, 5.0, (4, 9, 33), &dev).unwrap();
    let want_softmax = candle_nn::ops::softmax_last_dim(&s).unwrap();
    let n = Tensor::randn(0f32, 1.0, (5, 37), &dev).unwrap();
    let w = Tensor::randn(0f32, 1.0, 37, &dev).unwrap();
    let b = Tensor::randn(0f32, 1.0, 37, &dev).unwrap();
    let want_ln = candle_nn::ops::layer_norm(&n, &w, &b, 1e-6).unwrap();
    let want_rms = candle_nn::ops::rms_norm(&n, &w, 1e-6).unwrap();
    let want_ada = want_rms.broadcast_add(&b).unwrap();
    for c in routes() {
        assert!(
            diff(&gated_gelu(c, &x).unwrap(), &want_gelu) < 1e-5,
            "{c:?}"
        );
        assert!(
            diff(&gated(c, &x, GateAct::Silu).unwrap(), &want_silu) < 1e-5,
            "{c:?}"
        );
        assert!(
            diff(&softmax_last_dim(c, &s).unwrap(), &want_softmax) < 1e-6,
            "{c:?}"
        );
        assert!(
            diff(&layer_norm(c, &n, &w, &b, 1e-6).unwrap(), &want_ln) < 1e-5,
            "{c:?}"
        );
        assert!(
            diff(&rms_norm(c, &n, &w, None, 1e-6).unwrap(), &want_rms) < 1e-5,
            "{c:?}"
        );
        let ada = rms_norm(c, &n, &w, Some(&b), 1e-6).unwrap();
        assert!(diff(&ada, &want_ada) < 1e-5, "{c:?}");
    }
}

#[test]
fn scatter_rows_replaces_only_the_given_rows() {
    let dev = Device::Cpu;
    let dst = Tensor::zeros((4, 2), DType::F32, &dev).unwrap();
    let src = Tensor::new(&[[1f32, 2.], [3., 4.]], &dev).unwrap();
    for c in [Compute::default(), Compute::Generic] {
        let out: Vec<Vec<f32>> = scatter_rows(c, &dst, &[3, 1], &src)
            .unwrap()
            .to_vec2()
            .unwrap();
        assert_eq!(
            out,
            vec![vec![0., 0.], vec![3., 4.], vec![0., 0.], vec![1., 2.]]
        );
    }
}

#[test]
fn strided_inputs_are_made_contiguous() {
    let dev = Device::Cpu;
    let x = Tensor::randn(0f32, 1.0, (6, 4), &dev).unwrap().t().unwrap();
    let want = candle_nn::ops::softmax_last_dim(&x.contiguous().unwrap()).unwrap();
    let got = softmax_last_dim(Compute::default(), &x).unwrap();
    assert!(crate::model::test_util::max_abs_diff(&got, &want) < 1e-6);
}

#[test]
fn scatter_tokens_replaces_rows_of_every_head() {
    let dev = Device::Cpu;
    let dst = Tensor::zeros((2, 4, 3), DType::F32, &dev).unwrap();
    let src = Tensor::arange(1f32, 13.0, &dev)
        .unwrap()
        .reshape((2, 2, 3))
        .unwrap();
    for c in [Compute::default(), Compute::Generic] {
        let got = scatter_tokens(c, &dst, &[3, 0], &src).unwrap();
        let want = dst
            .scatter(
                &Tensor::new(&[3u32, 0], &dev)
                    .unwrap()
                    .reshape((1, 2, 1))
                    .unwrap()
                    .broadcast_as((2, 2, 3))
                    .unwrap()
                    .contiguous()
                    .unwrap(),
                &src,
                1,
            )
            .unwrap();
        assert_eq!(
            got.to_vec3::<f32>().unwrap(),
            want.to_vec3::<f32>().unwrap()
        );
        assert_eq!(
            got.get(1)
                .unwrap()
                .get(3)
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
            vec![7., 8., 9.]
        );
        assert!(scatter_tokens(c, &dst, &[4], &src.narrow(1, 0, 1).unwrap()).is_err());
    }
}
