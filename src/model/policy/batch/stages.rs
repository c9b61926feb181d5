//! The batch's ViT and prefix stages: full chunks as one ViT call per reuse mode, whole
//! prefixes as one stack call; reuse chunks and prefix-reuse prefixes alone.

use candle_core::Tensor;

use super::{own, shared, split_rows, Act, BatchItem};
use crate::model::error::Result;
use crate::model::layers::gemma::{Context, KvCache, Sequence};
use crate::model::layers::vit_cache::{LayerCache, VitCache};
use crate::model::policy::types::ReuseFacts;
use crate::model::policy::Policy;
use crate::model::reuse::{ChunkKind, ChunkPlan, FullReason, ReuseMode};

/// A full chunk of the batch: the act's index and why it runs in full.
type FullChunk = (usize, FullReason);

impl Policy {
    /// Full chunks through the ViT together, one call per reuse mode; reuse chunks alone.
    pub(super) fn vit_stage(&self, items: &mut [BatchItem], acts: &mut [Act]) {
        let mut groups: Vec<(Option<ReuseMode>, Vec<FullChunk>)> = Vec::new();
        for (a, act) in acts.iter_mut().enumerate() {
            let it = &mut items[act.item];
            let reuse = it.opts.reuse.as_ref();
            let key = act.key.as_ref().expect("taken once, here");
            match it.session.plan(key, reuse) {
                ChunkPlan::Reuse => {
                    let key = act.key.take().expect("taken once, here");
                    match self.encode_images(it.session, &act.prepared, key, reuse) {
                        Ok(images) => act.images = Some(images),
                        Err(e) => act.failed = Some(e),
                    }
                }
                ChunkPlan::Full(reason) => {
                    let mode = reuse.map(|r| r.mode);
                    match groups.iter_mut().find(|(m, _)| *m == mode) {
                        Some((_, members)) => members.push((a, reason)),
                        None => groups.push((mode, vec![(a, reason)])),
                    }
                }
            }
        }
        for (mode, members) in groups {
            if let Err(e) = self.vit_full(items, acts, mode, &members) {
                for &(a, _) in &members {
                    acts[a].failed = Some(shared(&e));
                }
            }
        }
    }

    /// One ViT call over the full chunks `members` (acts and their reasons), each
    /// request's tokens and reference cache split back out.
    fn vit_full(
        &self,
        items: &mut [BatchItem],
        acts: &mut [Act],
        mode: Option<ReuseMode>,
        members: &[FullChunk],
    ) -> Result<()> {
        let batched = members.len() > 1;
        let cameras: Vec<usize> = members
            .iter()
            .map(|&(a, _)| acts[a].prepared.cameras.len())
            .collect();
        let total: usize = cameras.iter().sum();
        let patches: Vec<&Tensor> = members
            .iter()
            .map(|&(a, _)| &acts[a].prepared.patches)
            .collect();
        let patches = match patches.as_slice() {
            [one] => (*one).clone(),
            all => Tensor::cat(all, 0)?,
        };
        let (tokens, cache) = self.vit.forward_full(self.compute, &patches, total, mode)?;
        let per_camera = self.cfg.vision.tokens_per_image();
        let out_per_camera = tokens.dim(0)? / total;
        let out_rows: Vec<usize> = cameras.iter().map(|c| c * out_per_camera).collect();
        let in_rows: Vec<usize> = cameras.iter().map(|c| c * per_camera).collect();
        let tokens = split_rows(&tokens, &out_rows)?;
        let mut caches: Vec<Option<VitCache>> = members.iter().map(|_| None).collect();
        if let Some(cache) = cache {
            let mut per: Vec<Vec<LayerCache>> = members.iter().map(|_| Vec::new()).collect();
            for layer in cache.layers {
                let k = split_rows(&layer.k, &in_rows)?;
                let v = split_rows(&layer.v, &in_rows)?;
                let inherited = split_rows(&layer.inherited, &in_rows)?;
                for (i, ((k, v), inherited)) in k.into_iter().zip(v).zip(inherited).enumerate() {
                    per[i].push(LayerCache {
                        k: own(k, batched)?,
                        v: own(v, batched)?,
                        inherited: own(inherited, batched)?,
                    });
                }
            }
            for (slot, layers) in caches.iter_mut().zip(per) {
                *slot = Some(VitCache { layers });
            }
        }
        for ((&(a, reason), tokens), cache) in members.iter().zip(tokens).zip(caches) {
            let act = &mut acts[a];
            let total = act.prepared.cameras.len() * per_camera;
            let key = act.key.take().expect("taken once, here");
            items[act.item].session.store_full(key, cache);
            let facts = ReuseFacts {
                kind: ChunkKind::Full,
                full_reason: Some(reason),
                tokens_recomputed: total,
                tokens_total: total,
                prefix_tokens_recomputed: 0,
                prefix_tokens_total: 0,
                drift: None,
            };
            act.images = Some((tokens, facts, None));
        }
        Ok(())
    }

    /// Whole prefixes as one stack call (and their state tokens as one more); prefixes
    /// that reuse the session's last K/V alone.
    pub(super) fn prefix_stage(&self, items: &mut [BatchItem], acts: &mut [Act]) {
        let mut whole = Vec::new();
        for (a, act) in acts.iter_mut().enumerate() {
            let it = &mut items[act.item];
            let (tokens, facts, rows) = act.images.as_mut().expect("the ViT stage ran");
            let llm = it.opts.reuse.is_some_and(|r| r.llm);
            if llm && rows.is_some() && it.session.prefix_len() == Some(tokens.dim(0).unwrap_or(0))
            {
                let run = self.run_prefix(
                    it.session,
                    tokens,
                    &act.prepared,
                    it.opts,
                    rows.as_deref(),
                    facts,
                );
                match run {
                    Ok(ctx) => act.ctx = Some(ctx),
                    Err(e) => {
                        it.session.clear();
                        act.failed = Some(e);
                    }
                }
            } else {
                whole.push(a);
            }
        }
        if whole.is_empty() {
            return;
        }
        if let Err(e) = self.prefix_whole(items, acts, &whole) {
            for &a in &whole {
                items[acts[a].item].session.clear();
                acts[a].failed = Some(shared(&e));
            }
        }
    }

    fn prefix_whole(
        &self,
        items: &mut [BatchItem],
        acts: &mut [Act],
        members: &[usize],
    ) -> Result<()> {
        let batched = members.len() > 1;
        let mut rows = Vec::with_capacity(members.len());
        let mut positions = Vec::new();
        for &a in members {
            let (tokens, _, _) = acts[a].images.as_ref().expect("the ViT stage ran");
            let x = Tensor::cat(&[tokens, &self.language(&acts[a].prepared)?], 0)?;
            positions.extend(0..x.dim(0)? as u32);
            rows.push(x);
        }
        let x = match rows.as_slice() {
            [one] => one.clone(),
            all => Tensor::cat(all, 0)?,
        };
        let mut sequences: Vec<Sequence> = rows
            .iter()
            .map(|r| Sequence {
                tokens: r.dim(0).unwrap_or(0),
                context: Context::None,
            })
            .collect();
        let (_, kvs) =
            self.vlm
                .forward_batch(self.compute, &x, &positions, &mut sequences, None, false)?;
        let mut states = Vec::with_capacity(members.len());
        for &a in members {
            states.push(Tensor::new(
                acts[a].prepared.state.as_slice(),
                &self.device,
            )?);
        }
        for (&a, kv) in members.iter().zip(&kvs) {
            let act = &mut acts[a];
            let it = &mut items[act.item];
            let (tokens, facts, _) = act.images.as_mut().expect("the ViT stage ran");
            let images = tokens.dim(0)?;
            let kept = match it.opts.reuse.is_some_and(|r| r.llm) {
                true => Some(own_cache(kv.head(images)?, batched)?),
                false => None,
            };
            it.session.store_prefix(kept);
            facts.prefix_tokens_recomputed = images + act.prepared.token_ids.len();
            facts.prefix_tokens_total = facts.prefix_tokens_recomputed;
        }
        let states: Vec<&Tensor> = states.iter().collect();
        let ctxs = self
            .expert
            .contexts(self.compute, kvs, &states, &self.vlm)?;
        for (&a, ctx) in members.iter().zip(ctxs) {
            acts[a].ctx = Some(ctx);
        }
        Ok(())
    }
}

/// [`own`] for every layer of a K/V cache.
fn own_cache(kv: KvCache, batched: bool) -> Result<KvCache> {
    let all = |t: Vec<Tensor>| -> Result<Vec<Tensor>> {
        t.into_iter().map(|t| own(t, batched)).collect()
    };
    Ok(KvCache {
        k: all(kv.k)?,
        v: all(kv.v)?,
    })
}
