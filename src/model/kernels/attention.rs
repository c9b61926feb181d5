//! Multi-head attention for the ViT and the decoder stacks: without masks, or with the
//! one SmolVLA's action tokens need (causal among themselves after a fully visible
//! context).
//!
//! On the CPU each (head, block of query rows) is one rayon task that runs
//! scores = q k^T, a row softmax and p v with single-threaded `gemm` calls reading q, k
//! and v in place through their strides. candle's batched matmul would instead run one
//! two-thread gemm per head on small matrices and needs the heads split into copies first;
//! at the `small` preset that made attention cost more than its FLOPs suggest. Queries
//! must be pre-scaled by 1 / sqrt(head_dim). Other devices use candle's ops.

use candle_core::{Result, Tensor};
use rayon::prelude::*;

use crate::model::kernels::elementwise::softmax_last_dim;
use crate::model::kernels::isa::Isa;
use crate::model::kernels::linear::{cpu_rows, f32_slice as slice};
use crate::model::kernels::path::Compute;
use crate::model::kernels::rows::softmax_rows_with;

mod segments;
pub use segments::{head_major_segments, Segment};

/// Query rows per task: small enough to spread work over cores, large enough for gemm.
const ROWS_PER_TASK: usize = 128;

/// One head's slice of a row-major matrix: element (row, j) at `offset + row * stride + j`.
#[derive(Clone, Copy)]
struct HeadRows {
    offset: usize,
    stride: usize,
}

struct Block {
    q: HeadRows,
    k: HeadRows,
    v: HeadRows,
    out: HeadRows,
    rows: usize,
    /// Key (and value) rows the block attends over.
    keys: usize,
    /// Causal: the keys the block's first row sees (row i sees one more per row, up to
    /// all of them); None: every key.
    visible: Option<usize>,
}

/// One block: scores = q k^T, a row softmax, then p v, with single-threaded gemms.
///
/// # Safety
/// The block's `rows` query rows and its `keys` key and value rows (hd values each, at
/// their offsets and strides) lie inside `q`, `k` and `v`.
unsafe fn attend_block(
    isa: Isa,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    b: &Block,
    hd: usize,
) -> Vec<f32> {
    let tk = b.keys;
    let mut scores = vec![0f32; b.rows * tk];
    let mut out = vec![0f32; b.rows * hd];
    // SAFETY: by the function's contract, q's rows and k's tk rows of hd values
    // lie inside their slices; `scores` is rows x tk.
    unsafe {
        gemm::gemm(
            b.rows,
            tk,
            hd,
            scores.as_mut_ptr(),
            1,
            tk as isize,
            false,
            q.as_ptr().add(b.q.offset),
            1,
            b.q.stride as isize,
            // rhs = k^T: element (j, key) at k[key * stride + j].
            k.as_ptr().add(b.k.offset),
            b.k.stride as isize,
            1,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
    match b.visible {
        None => softmax_rows_with(isa, &mut scores, tk),
        // The keys a row sees are the first of its row: the softmax runs over them and
        // the rest weigh nothing.
        Some(first) => {
            for (i, row) in scores.chunks_mut(tk).enumerate() {
                let seen = (first + i).min(tk);
                softmax_rows_with(isa, &mut row[..seen], seen);
                row[seen..].iter_mut().for_each(|p| *p = 0.0);
            }
        }
    }
    // SAFETY: v's tk rows of hd values lie inside `v` (the contract); `scores` is
    // rows x tk and `out` rows x hd.
    unsafe {
        gemm::gemm(
            b.rows,
            hd,
            tk,
            out.as_mut_ptr(),
            1,
            hd as isize,
            false,
            scores.as_ptr(),
            1,
            tk as isize,
            v.as_ptr().add(b.v.offset),
            1,
            b.v.stride as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
    out
}

/// Runs the blocks (head_dim columns each) into an output of `out_len`.
///
/// # Safety
/// For every block, the `rows` query rows (`q.offset + i * q.stride + j`, i < rows,
/// j < hd) lie inside `q`, its `keys` key and value rows likewise inside `k` and `v`, and
/// the output rows inside `out_len`; the public functions build the blocks from shapes
/// they have checked.
#[allow(clippy::too_many_arguments)]
unsafe fn run_blocks(
    isa: Isa,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    blocks: &[Block],
    hd: usize,
    out_len: usize,
) -> Vec<f32> {
    let results: Vec<Vec<f32>> = blocks
        .par_iter()
        // SAFETY: the blocks satisfy attend_block's contract by this function's.
        .map(|b| unsafe { attend_block(isa, q, k, v, b, hd) })
        .collect();
    let mut dst = vec![0f32; out_len];
    for (b, r) in blocks.iter().zip(results) {
        for (i, row) in r.chunks(hd).enumerate() {
            let at = b.out.offset + i * b.out.stride;
            dst[at..at + hd].copy_from_slice(row);
        }
    }
    dst
}

/// One head's attention on the calling thread: `q` [rows, hd], `k` and `v` [tk, hd],
/// all contiguous, into `out` rows of hd values `out_stride` apart. For callers that split
/// heads over threads themselves (the action expert's few tokens). `causal_after`: see
/// [`head_major_masked`].
#[allow(clippy::too_many_arguments)]
pub(crate) fn attend_head(
    isa: Isa,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    hd: usize,
    out: &mut [f32],
    out_stride: usize,
    causal_after: Option<usize>,
) {
    assert!(
        hd > 0 && q.len().is_multiple_of(hd) && k.len().is_multiple_of(hd) && k.len() == v.len()
    );
    let (rows, tk) = (q.len() / hd, k.len() / hd);
    assert!(rows == 0 || out.len() >= (rows - 1) * out_stride + hd);
    let head = HeadRows {
        offset: 0,
        stride: hd,
    };
    let block = Block {
        q: head,
        k: head,
        v: head,
        out: HeadRows {
            offset: 0,
            stride: hd,
        },
        rows,
        keys: tk,
        visible: causal_after.map(|p| p + 1),
    };
    // SAFETY: the asserts above give q `rows` rows, k and v `tk` rows of hd values each,
    // all contiguous from offset 0; the block's output is rows x hd of its own buffer.
    let r = unsafe { attend_block(isa, q, k, v, &block, hd) };
    for (i, row) in r.chunks(hd).enumerate() {
        out[i * out_stride..i * out_stride + hd].copy_from_slice(row);
    }
}

fn row_blocks(rows: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..rows)
        .step_by(ROWS_PER_TASK)
        .map(move |r| (r, ROWS_PER_TASK.min(rows - r)))
}

/// Token-major attention (the ViT): q [groups * tq, heads * hd], k and v
/// [groups * tk, heads * hd], each group (camera) attending within itself. Column-sliced
/// views (e.g. of a fused qkv matrix) are read in place. Returns [groups * tq, heads * hd].
pub fn token_major(
    c: Compute,
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    groups: usize,
    heads: usize,
) -> Result<Tensor> {
    let (rows_q, width) = q.dims2()?;
    let (rows_k, k_width) = k.dims2()?;
    if k_width != width
        || v.dims2()? != (rows_k, width)
        || groups == 0
        || heads == 0
        || rows_q % groups != 0
        || rows_k % groups != 0
        || width % heads != 0
    {
        candle_core::bail!(
            "token_major: q {:?}, k {:?}, v {:?} do not split into {groups} groups of {heads} heads",
            q.dims(),
            k.dims(),
            v.dims()
        );
    }
    let (tq, tk, hd) = (rows_q / groups, rows_k / groups, width / heads);
    if let (Some(isa), Some((qs, q0, qst)), Some((ks, k0, kst)), Some((vs, v0, vst))) =
        (c.fast(), cpu_rows(q), cpu_rows(k), cpu_rows(v))
    {
        let mut blocks = Vec::new();
        for g in 0..groups {
            for h in 0..heads {
                for (r, n) in row_blocks(tq) {
                    let at = |start: usize, stride: usize, row: usize| HeadRows {
                        offset: start + row * stride + h * hd,
                        stride,
                    };
                    blocks.push(Block {
                        q: at(q0, qst, g * tq + r),
                        k: at(k0, kst, g * tk),
                        v: at(v0, vst, g * tk),
                        out: at(0, width, g * tq + r),
                        rows: n,
                        keys: tk,
                        visible: None,
                    });
                }
            }
        }
        // SAFETY: the shapes are checked above, so each block's tq (or 128) query rows,
        // tk key / value rows and output rows of hd columns at head h < heads lie inside
        // their storage (cpu_rows gave each view's start and row stride).
        let out = unsafe {
            run_blocks(
                isa,
                slice(&qs),
                slice(&ks),
                slice(&vs),
                &blocks,
                hd,
                rows_q * width,
            )
        };
        return Tensor::from_vec(out, (rows_q, width), q.device());
    }
    let split = |t: &Tensor, n: usize| -> Result<Tensor> {
        t.reshape((groups, n, heads, hd))?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((groups * heads, n, hd))
    };
    let (qh, kh, vh) = (
        split(&q.contiguous()?, tq)?,
        split(&k.contiguous()?, tk)?,
        split(&v.contiguous()?, tk)?,
    );
    let o = softmax_last_dim(c, &qh.matmul(&kh.t()?)?)?.matmul(&vh)?;
    o.reshape((groups, heads, tq, hd))?
        .transpose(1, 2)?
        .contiguous()?
        .reshape((rows_q, width))
}

/// Head-major grouped-query attention (Gemma): q [heads, tq, hd], k and v
/// [kv_heads, tk, hd]; query head h uses kv head h / (heads / kv_heads).
/// Returns [tq, heads * hd].
pub fn head_major(c: Compute, q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
    head_major_masked(c, q, k, v, None)
}

/// [`head_major`], with `causal_after = Some(p)`: query i sees only the first p + i + 1
/// keys (a context of p, then the queries' own keys up to its own), as SmolVLA's action
/// tokens attend.
pub fn head_major_masked(
    c: Compute,
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    causal_after: Option<usize>,
) -> Result<Tensor> {
    let (tq, tk) = (q.dims3()?.1, k.dims3()?.1);
    let one = Segment {
        queries: tq,
        keys: tk,
        causal_after,
    };
    head_major_segments(c, q, k, v, &[one])
}

/// One sequence's head-major attention through candle's ops (off the CPU fast path, and
/// the traced route's differentiable ones), its
/// shapes checked by the caller: q [heads, tq, hd], k and v [kv, tk, hd].
pub(super) fn head_major_candle(
    c: Compute,
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    causal_after: Option<usize>,
) -> Result<Tensor> {
    let (heads, tq, hd) = q.dims3()?;
    let (kv, tk, _) = k.dims3()?;
    let group = heads / kv;
    let qg = q.contiguous()?.reshape((kv, group * tq, hd))?;
    let scores = qg.matmul(&k.t()?)?;
    let scores = match causal_after {
        None => scores,
        Some(p) => {
            // Rows are (group member, query): the same mask for each member.
            let mask: Vec<f32> = (0..group * tq)
                .flat_map(|row| {
                    let seen = p + row % tq + 1;
                    (0..tk).map(move |j| if j < seen { 0.0 } else { f32::NEG_INFINITY })
                })
                .collect();
            let mask = Tensor::from_vec(mask, (group * tq, tk), q.device())?;
            scores.broadcast_add(&mask.to_dtype(scores.dtype())?)?
        }
    };
    let probs = softmax_last_dim(c, &scores)?;
    let o = probs.matmul(v)?.reshape((heads, tq, hd))?;
    o.transpose(0, 1)?.contiguous()?.reshape((tq, heads * hd))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_util::max_abs_diff as max_diff;
    use candle_core::Device;

    fn reference(q: &Tensor, k: &Tensor, v: &Tensor) -> Tensor {
        let p = candle_nn::ops::softmax_last_dim(&q.matmul(&k.t().unwrap()).unwrap()).unwrap();
        p.matmul(v).unwrap()
    }

    #[test]
    fn token_major_matches_per_head_reference_on_sliced_views() {
        let dev = Device::Cpu;
        let (groups, heads, hd, tq, tk) = (2, 3, 4, 70, 90);
        let w = heads * hd;
        // q from a fused [rows, 3w] matrix, as the ViT slices it.
        let fused = Tensor::randn(0f32, 1.0, (groups * tq, 3 * w), &dev).unwrap();
        let q = fused.narrow(1, 0, w).unwrap();
        let k = Tensor::randn(0f32, 1.0, (groups * tk, w), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (groups * tk, w), &dev).unwrap();
        for c in [Compute::default(), Compute::Generic] {
            let got = token_major(c, &q, &k, &v, groups, heads).unwrap();
            for g in 0..groups {
                for h in 0..heads {
                    let pick = |t: &Tensor, n: usize| {
                        t.narrow(0, g * n, n)
                            .unwrap()
                            .narrow(1, h * hd, hd)
                            .unwrap()
                            .contiguous()
                            .unwrap()
                    };
                    let want = reference(&pick(&q, tq), &pick(&k, tk), &pick(&v, tk));
                    assert!(max_diff(&pick(&got, tq), &want) < 1e-5, "{c:?}");
                }
            }
        }
    }

    #[test]
    fn shapes_that_do_not_fit_are_errors_not_reads_past_the_end() {
        let dev = Device::Cpu;
        let t = |d: &[usize]| Tensor::zeros(d, candle_core::DType::F32, &dev).unwrap();
        let c = Compute::default();
        // 3 query heads over 2 kv heads, k shorter than v, v narrower than k.
        assert!(head_major(c, &t(&[3, 4, 8]), &t(&[2, 5, 8]), &t(&[2, 5, 8])).is_err());
        assert!(head_major(c, &t(&[2, 4, 8]), &t(&[1, 5, 8]), &t(&[1, 6, 8])).is_err());
        assert!(head_major(c, &t(&[2, 4, 8]), &t(&[1, 5, 8]), &t(&[1, 5, 4])).is_err());
        assert!(head_major(c, &t(&[2, 4, 8]), &t(&[1, 5, 8]), &t(&[1, 5, 8])).is_ok());
        assert!(token_major(c, &t(&[8, 12]), &t(&[8, 12]), &t(&[7, 12]), 2, 3).is_err());
        assert!(token_major(c, &t(&[8, 12]), &t(&[8, 10]), &t(&[8, 10]), 2, 3).is_err());
        assert!(token_major(c, &t(&[8, 12]), &t(&[9, 12]), &t(&[9, 12]), 2, 3).is_err());
        assert!(token_major(c, &t(&[8, 12]), &t(&[8, 12]), &t(&[8, 12]), 2, 5).is_err());
        assert!(token_major(c, &t(&[8, 12]), &t(&[8, 12]), &t(&[8, 12]), 2, 3).is_ok());
    }

    /// Each query sees the context and the queries' keys up to its own, on both routes:
    /// the same as attending over that prefix of the keys alone.
    #[test]
    fn masked_attention_is_attention_over_each_query_s_visible_keys() {
        let dev = Device::Cpu;
        let (heads, kv, hd, tq, p) = (4, 2, 8, 9, 5);
        let tk = p + tq;
        let q = Tensor::randn(0f32, 1.0, (heads, tq, hd), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (kv, tk, hd), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (kv, tk, hd), &dev).unwrap();
        for c in [Compute::default(), Compute::Generic] {
            let got = head_major_masked(c, &q, &k, &v, Some(p)).unwrap();
            for h in 0..heads {
                for i in 0..tq {
                    let seen = p + i + 1;
                    let want = reference(
                        &q.get(h).unwrap().narrow(0, i, 1).unwrap(),
                        &k.get(h / 2).unwrap().narrow(0, 0, seen).unwrap(),
                        &v.get(h / 2).unwrap().narrow(0, 0, seen).unwrap(),
                    );
                    let cell = got.narrow(0, i, 1).unwrap().narrow(1, h * hd, hd).unwrap();
                    assert!(max_diff(&cell, &want) < 1e-5, "{c:?} head {h} row {i}");
                }
            }
            // A mask that asks for more keys than there are is an error.
            assert!(head_major_masked(c, &q, &k, &v, Some(p + 1)).is_err());
        }
    }

    #[test]
    fn head_major_groups_query_heads_per_kv_head() {
        let dev = Device::Cpu;
        let (heads, kv, hd, tq, tk) = (4, 2, 8, 130, 150);
        let q = Tensor::randn(0f32, 1.0, (heads, tq, hd), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (kv, tk, hd), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (kv, tk, hd), &dev).unwrap();
        for c in [Compute::default(), Compute::Generic] {
            let got = head_major(c, &q, &k, &v).unwrap();
            for h in 0..heads {
                let want = reference(
                    &q.get(h).unwrap(),
                    &k.get(h / 2).unwrap(),
                    &v.get(h / 2).unwrap(),
                );
                let col = got.narrow(1, h * hd, hd).unwrap();
                assert!(max_diff(&col, &want) < 1e-5, "{c:?}");
            }
        }
    }

    /// A batch of sequences (different lengths, one causal) gives each sequence's rows
    /// exactly as it alone would, on both routes; totals that do not add up are errors.
    #[test]
    fn segments_attend_within_their_own_sequence() {
        let dev = Device::Cpu;
        let (heads, kv, hd) = (4, 2, 8);
        let segs = [
            Segment {
                queries: 3,
                keys: 7,
                causal_after: None,
            },
            Segment {
                queries: 130,
                keys: 140,
                causal_after: Some(10),
            },
            Segment {
                queries: 5,
                keys: 5,
                causal_after: None,
            },
        ];
        let (tq, tk) = (138, 152);
        let q = Tensor::randn(0f32, 1.0, (heads, tq, hd), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (kv, tk, hd), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (kv, tk, hd), &dev).unwrap();
        for c in [Compute::default(), Compute::Generic] {
            let got = head_major_segments(c, &q, &k, &v, &segs).unwrap();
            let (mut qa, mut ka) = (0, 0);
            for s in &segs {
                let alone = head_major_masked(
                    c,
                    &q.narrow(1, qa, s.queries).unwrap(),
                    &k.narrow(1, ka, s.keys).unwrap(),
                    &v.narrow(1, ka, s.keys).unwrap(),
                    s.causal_after,
                )
                .unwrap();
                let rows = got.narrow(0, qa, s.queries).unwrap();
                assert_eq!(max_diff(&rows, &alone), 0.0, "{c:?} {s:?}");
                qa += s.queries;
                ka += s.keys;
            }
            let short = [segs[0], segs[1]];
            assert!(head_major_segments(c, &q, &k, &v, &short).is_err());
        }
    }
}
