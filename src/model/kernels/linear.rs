//! Dense layers for the CPU hot path.
//!
//! candle's `matmul` zero-fills its output and `broadcast_add` / `+` each make one more
//! pass over it. Here one `gemm` accumulates into an output pre-filled with the bias (and
//! the residual), and GELU runs in place on the result. Weights are `[in, out]`
//! contiguous; inputs may be row-strided views. Other devices use candle's ops.

use candle_core::{DType, Result, Storage, StorageRef, Tensor};

use crate::model::kernels::path::Compute;

/// `[out, in]` PyTorch weight to `[in, out]` contiguous, the layout every layer here uses.
pub(crate) fn transposed(w: &Tensor) -> Result<Tensor> {
    w.t()?.contiguous()
}

/// The f32 CPU storage behind a 2-D tensor with unit column stride: (storage, start, row
/// stride). The callers run their fast kernels on it only under `Compute::Fast`.
pub(crate) fn cpu_rows(t: &Tensor) -> Option<(StorageRef<'_>, usize, usize)> {
    if t.dtype() != DType::F32 || t.rank() != 2 {
        return None;
    }
    let (storage, layout) = t.storage_and_layout();
    if !matches!(&*storage, Storage::Cpu(_)) || layout.stride()[1] != 1 {
        return None;
    }
    let (start, stride) = (layout.start_offset(), layout.stride()[0]);
    Some((storage, start, stride))
}

pub(crate) fn f32_slice(storage: &Storage) -> &[f32] {
    match storage {
        Storage::Cpu(c) => c.as_slice::<f32>().expect("checked f32 storage"),
        _ => unreachable!("checked cpu storage"),
    }
}

fn contiguous_values(t: &Tensor) -> Option<Vec<f32>> {
    if t.dtype() != DType::F32 || !t.device().is_cpu() {
        return None;
    }
    t.flatten_all().ok()?.to_vec1().ok()
}

/// x @ w (+ bias) (+ residual) via one accumulating gemm, or None off the CPU path.
fn fused(
    c: Compute,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    residual: Option<&Tensor>,
) -> Option<(Vec<f32>, usize, usize)> {
    c.fast()?;
    let (m, k) = x.dims2().ok()?;
    let (k2, n) = w.dims2().ok()?;
    if k != k2 || !w.is_contiguous() {
        return None;
    }
    let (xs, x0, xst) = cpu_rows(x)?;
    let (ws, w0, _) = cpu_rows(w)?;
    let bias = match bias {
        Some(b) if b.dims() == [n] => Some(contiguous_values(b)?),
        Some(_) => return None,
        None => None,
    };
    // The output starts as the residual and / or the bias (gemm accumulates onto it), or
    // uninitialised, which gemm overwrites.
    let mut dst = match residual {
        Some(r) if r.dims() == [m, n] => contiguous_values(r)?,
        Some(_) => return None,
        None => Vec::with_capacity(m * n),
    };
    let read_dst = residual.is_some() || bias.is_some();
    match (&bias, residual.is_some()) {
        (Some(b), true) => dst
            .chunks_mut(n)
            .for_each(|row| row.iter_mut().zip(b).for_each(|(d, b)| *d += b)),
        (Some(b), false) => {
            for _ in 0..m {
                dst.extend_from_slice(b);
            }
        }
        _ => {}
    }
    // rayon's own count (cached); candle's `get_num_threads` re-reads /proc/cpuinfo on
    // every call on machines without CPU capacity files.
    let threads = rayon::current_num_threads();
    let parallelism = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // With read_dst, dst holds m * n initialised values; without, its capacity is m * n.
    let out = dst.spare_capacity_mut().as_mut_ptr().cast::<f32>();
    let out = if read_dst { dst.as_mut_ptr() } else { out };
    // SAFETY: x is m rows of k values `xst` apart inside its storage (cpu_rows checked
    // the unit column stride and the shape is [m, k]); w is k x n contiguous; `out` is
    // valid for m * n writes (and reads when read_dst, where all are initialised).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            out,
            1,
            n as isize,
            read_dst,
            f32_slice(&xs).as_ptr().add(x0),
            1,
            xst as isize,
            f32_slice(&ws).as_ptr().add(w0),
            1,
            n as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
    if !read_dst {
        // SAFETY: gemm has written all m * n values (read_dst false overwrites every
        // element of the m x n output).
        unsafe { dst.set_len(m * n) };
    }
    Some((dst, m, n))
}

/// `dst = a @ b` (or `dst += a @ b` with `accumulate`) on the calling thread, for row-major
/// matrices given as slices with row strides: a is m x k, b is k x n, dst is m x n. For
/// callers that split a layer over threads themselves.
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul_into(
    a: &[f32],
    a_stride: usize,
    b: &[f32],
    b_stride: usize,
    (m, k, n): (usize, usize, usize),
    dst: &mut [f32],
    dst_stride: usize,
    accumulate: bool,
) {
    let fits = |len: usize, rows: usize, cols: usize, stride: usize| {
        rows == 0 || cols == 0 || (cols <= stride && len >= (rows - 1) * stride + cols)
    };
    assert!(
        fits(a.len(), m, k, a_stride)
            && fits(b.len(), k, n, b_stride)
            && fits(dst.len(), m, n, dst_stride),
        "matmul_into: slices too short for {m}x{k} @ {k}x{n}"
    );
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY: the assert gives every row of a, b and dst inside its slice; dst does not
    // alias a or b (a &mut borrow).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_stride as isize,
            accumulate,
            a.as_ptr(),
            1,
            a_stride as isize,
            b.as_ptr(),
            1,
            b_stride as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// `x @ w + bias + residual` for rows x [M, K] and w [K, N].
pub fn linear(
    c: Compute,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    residual: Option<&Tensor>,
) -> Result<Tensor> {
    if let Some((v, m, n)) = fused(c, x, w, bias, residual) {
        return Tensor::from_vec(v, (m, n), x.device());
    }
    // Inputs from outside the model (pixels, state, x_t, time embeddings) are f32; in
    // half precision they take the weights' dtype here, and so does the output.
    let mut y = x.to_dtype(w.dtype())?.matmul(w)?;
    if let Some(b) = bias {
        y = y.broadcast_add(b)?;
    }
    match residual {
        Some(r) => y + r.to_dtype(w.dtype())?,
        None => Ok(y),
    }
}

/// `gelu_tanh(x @ w + bias)`.
pub fn linear_gelu(c: Compute, x: &Tensor, w: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if let (Some(isa), Some((mut v, m, n))) = (c.fast(), fused(c, x, w, Some(bias), None)) {
        crate::model::kernels::rows::gelu_in_place(isa, &mut v, n);
        return Tensor::from_vec(v, (m, n), x.device());
    }
    x.to_dtype(w.dtype())?
        .matmul(w)?
        .broadcast_add(bias)?
        .gelu()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_util::max_abs_diff as max_diff;
    use candle_core::Device;

    #[test]
    fn fused_linear_matches_candle_ops() {
        let dev = Device::Cpu;
        let wide = Tensor::randn(0f32, 1.0, (9, 20), &dev).unwrap();
        let x = wide.narrow(1, 3, 7).unwrap(); // a row-strided view
        let w = Tensor::randn(0f32, 1.0, (7, 5), &dev).unwrap();
        let b = Tensor::randn(0f32, 1.0, 5, &dev).unwrap();
        let r = Tensor::randn(0f32, 1.0, (9, 5), &dev).unwrap();
        let plain = x.contiguous().unwrap().matmul(&w).unwrap();
        for c in [Compute::default(), Compute::Generic] {
            let linear = |x, w, b, r| linear(c, x, w, b, r);
            assert!(max_diff(&linear(&x, &w, None, None).unwrap(), &plain) < 1e-5);
            let with_b = plain.broadcast_add(&b).unwrap();
            assert!(max_diff(&linear(&x, &w, Some(&b), None).unwrap(), &with_b) < 1e-5);
            let with_r = (&with_b + &r).unwrap();
            assert!(max_diff(&linear(&x, &w, Some(&b), Some(&r)).unwrap(), &with_r) < 1e-5);
            assert!(
                max_diff(
                    &linear(&x, &w, None, Some(&r)).unwrap(),
                    &(&plain + &r).unwrap()
                ) < 1e-5
            );
            let g = linear_gelu(c, &x, &w, &b).unwrap();
            assert!(max_diff(&g, &with_b.gelu().unwrap()) < 1e-4);
        }
    }
}
