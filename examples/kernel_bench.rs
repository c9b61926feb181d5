//! Times the element-wise CPU kernels (one thread, no rayon) at the `small` preset's
//! shapes, on one instruction set:
//!
//!     cargo run --release --example kernel_bench -- [avx512|avx2|scalar]
//!
//! Each figure is the median over 15 batches of 10 calls, in microseconds per call. The
//! checksum lets two builds be compared for the same outputs. To compare two commits,
//! build this example in each and run them alternately on a quiet machine.

use std::time::Instant;
use vla_serve::model::kernels::rows::{
    exp_slice, gated_gelu_slice, gelu_slice, layer_norm_rows_with, rms_norm_rows_with,
    softmax_rows_with,
};
use vla_serve::model::kernels::Isa;

fn median_us(mut f: impl FnMut()) -> f64 {
    for _ in 0..3 {
        f();
    }
    let mut v: Vec<f64> = (0..15)
        .map(|_| {
            let t = Instant::now();
            for _ in 0..10 {
                f();
            }
            t.elapsed().as_secs_f64() * 1e6 / 10.0
        })
        .collect();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Values in [-2, 2), spread so no two neighbours are equal.
fn data(n: usize) -> Vec<f32> {
    (0..n)
        .map(|i| ((i * 7919) % 1000) as f32 / 250.0 - 2.0)
        .collect()
}

fn sum(v: &[f32]) -> f64 {
    v.iter().map(|&x| x as f64).sum()
}

fn main() {
    let isa = match std::env::args().nth(1).as_deref() {
        Some("scalar") => Isa::Scalar,
        Some("avx512") => Isa::Avx512,
        _ => Isa::Avx2,
    };
    let mut checksum = 0.0;
    // In-place kernels get a fresh copy of their input each call (the copy is timed too).
    let vit = data(512 * 1536);
    let mut x = vit.clone();
    let gelu = median_us(|| {
        x.copy_from_slice(&vit);
        gelu_slice(isa, &mut x);
    });
    checksum += sum(&x);
    let exp = median_us(|| {
        x.copy_from_slice(&vit);
        exp_slice(isa, &mut x);
    });
    checksum += sum(&x);
    let (gate, up) = (data(560 * 4096), data(560 * 4096));
    let mut out = vec![0.0; 560 * 4096];
    let gated = median_us(|| gated_gelu_slice(isa, &gate, &up, &mut out));
    checksum += sum(&out);
    let scores = data(2048 * 256);
    let mut rows = scores.clone();
    let softmax = median_us(|| {
        rows.copy_from_slice(&scores);
        softmax_rows_with(isa, &mut rows, 256);
    });
    checksum += sum(&rows);
    let (xl, w, b) = (data(512 * 384), data(384), data(384));
    let mut ol = vec![0.0; 512 * 384];
    let layer_norm = median_us(|| layer_norm_rows_with(isa, &xl, &w, &b, 1e-6, &mut ol));
    checksum += sum(&ol);
    let (xr, scale, shift) = (data(560 * 512), data(512), data(512));
    let mut or = vec![0.0; 560 * 512];
    let rms = median_us(|| rms_norm_rows_with(isa, &xr, &scale, Some(&shift), 1e-6, &mut or));
    checksum += sum(&or);
    println!(
        "{isa} us per call: gelu(+copy) {gelu:.0}, exp(+copy) {exp:.0}, gated_gelu {gated:.0}, \
         softmax(+copy) {softmax:.0}, layer_norm {layer_norm:.0}, rms_norm {rms:.0}; checksum {checksum:.6e}"
    );
}
