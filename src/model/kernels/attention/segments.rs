//! Head-major attention over a batch of independent sequences (requests of different
//! sessions run as one call): the blocks each sequence would run alone, in one fork.

use candle_core::{Result, Tensor};

use super::{cpu_rows, head_major_candle, row_blocks, run_blocks, slice, Block, HeadRows};
use crate::model::kernels::path::Compute;

/// One sequence of a batched [`head_major_segments`] call: its `queries` query rows attend
/// to its own `keys` key rows, causally after `causal_after` as in
/// [`head_major_masked`](super::head_major_masked).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Segment {
    pub queries: usize,
    pub keys: usize,
    pub causal_after: Option<usize>,
}

/// [`head_major_masked`](super::head_major_masked) over several independent sequences in one call (a batch across
/// sessions): q [heads, sum of queries, hd], k and v [kv_heads, sum of keys, hd], the
/// sequences laid one after another; each sequence's queries see only its own keys.
/// Returns [sum of queries, heads * hd]. On the CPU path every (sequence, head, row block)
/// is one task of a single fork, and each is the block the sequence would run alone, so
/// the rows are bit for bit what each sequence gives on its own.
pub fn head_major_segments(
    c: Compute,
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    segments: &[Segment],
) -> Result<Tensor> {
    let (heads, tq, hd) = q.dims3()?;
    let (kv, tk, k_hd) = k.dims3()?;
    let queries: usize = segments.iter().map(|s| s.queries).sum();
    let keys: usize = segments.iter().map(|s| s.keys).sum();
    let fits = segments
        .iter()
        .all(|s| s.causal_after.is_none_or(|p| p + s.queries <= s.keys));
    if k_hd != hd
        || v.dims3()? != (kv, tk, hd)
        || kv == 0
        || heads % kv != 0
        || queries != tq
        || keys != tk
        || !fits
    {
        candle_core::bail!(
            "head_major_segments: q {:?}, k {:?}, v {:?} do not hold {} sequences of {queries} queries and {keys} keys",
            q.dims(),
            k.dims(),
            v.dims(),
            segments.len()
        );
    }
    let group = heads / kv;
    let flat = |t: &Tensor| -> Result<Tensor> {
        let d = t.dims3()?;
        t.contiguous()?.reshape((d.0 * d.1, d.2))
    };
    let (q2, k2, v2) = (flat(q)?, flat(k)?, flat(v)?);
    if let (Some(isa), Some((qs, q0, _)), Some((ks, k0, _)), Some((vs, v0, _))) =
        (c.fast(), cpu_rows(&q2), cpu_rows(&k2), cpu_rows(&v2))
    {
        let mut blocks = Vec::new();
        let (mut q_at, mut k_at) = (0, 0);
        for s in segments {
            for h in 0..heads {
                let g = h / group;
                for (r, n) in row_blocks(s.queries) {
                    blocks.push(Block {
                        q: HeadRows {
                            offset: q0 + (h * tq + q_at + r) * hd,
                            stride: hd,
                        },
                        k: HeadRows {
                            offset: k0 + (g * tk + k_at) * hd,
                            stride: hd,
                        },
                        v: HeadRows {
                            offset: v0 + (g * tk + k_at) * hd,
                            stride: hd,
                        },
                        out: HeadRows {
                            offset: (q_at + r) * heads * hd + h * hd,
                            stride: heads * hd,
                        },
                        rows: n,
                        keys: s.keys,
                        visible: s.causal_after.map(|p| p + r + 1),
                    });
                }
            }
            q_at += s.queries;
            k_at += s.keys;
        }
        // SAFETY: the shapes are checked above (the sequences' queries and keys add up to
        // q's and k's token axes, kv heads divide the query heads), so each block's rows
        // of the contiguous q, k, v and output lie inside them.
        let out = unsafe {
            run_blocks(
                isa,
                slice(&qs),
                slice(&ks),
                slice(&vs),
                &blocks,
                hd,
                tq * heads * hd,
            )
        };
        return Tensor::from_vec(out, (tq, heads * hd), q.device());
    }
    let (mut q_at, mut k_at) = (0, 0);
    let mut parts = Vec::with_capacity(segments.len());
    for s in segments {
        parts.push(head_major_candle(
            c,
            &q.narrow(1, q_at, s.queries)?,
            &k.narrow(1, k_at, s.keys)?,
            &v.narrow(1, k_at, s.keys)?,
            s.causal_after,
        )?);
        q_at += s.queries;
        k_at += s.keys;
    }
    match parts.len() {
        1 => Ok(parts.pop().expect("one part")),
        _ => Tensor::cat(&parts, 0),
    }
}
