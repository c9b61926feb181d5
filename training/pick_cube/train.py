#!/usr/bin/env python3
"""Trains the demo policy: LeRobot's own pi0 (`PI0Policy.forward`, its AdamW and cosine
schedule presets, its pre- and post-processors with the dataset's statistics), shrunk
to dimensions that train on two CPU cores, on the pick-cube demonstrations.

    .venv-lerobot/bin/python training/pick_cube/make_dataset.py --out data/pick_cube
    .venv-lerobot/bin/python training/pick_cube/train.py --dataset data/pick_cube \
        --out models/demo --work runs/pick_cube --early-weight 4 --recolour

The result is LeRobot's `save_pretrained` directory (config.json, model.safetensors,
the processors and their normaliser statistics) plus the small tokenizer.json it was
trained with, which vla-serve loads as any LeRobot pi0 directory.

The options, the batches and the loop are common.py's (shared with train_smolvla.py).
Deterministic from --seed, and resumable: every --checkpoint-every steps the weights,
the optimiser, the schedule and the RNG states go to --work/checkpoint.pt; a rerun with
the same arguments continues from there (with another --steps, the cosine schedule is
rebuilt to end at the new total). Progress (loss, step time) is logged to stdout
and --work/train.log as it goes, and the policy directory is written at each checkpoint,
so a stopped run still leaves a usable (if less trained) policy.

LeRobot builds pi0 at the real sizes only: the script replaces its Gemma variants and
its SigLIP and vocabulary sizes before building (as tests/reference/make_fixtures.py
does). LeRobot's joint prefix + suffix forward, the one training uses, hard-codes 8
attention heads, so both Gemma stacks have 8 heads of 16; the ViT has heads of 72, as
SigLIP So400m does. PaliGemma's tokenizer is replaced by a small BPE one trained on the
task's prompts: the saved preprocessor still names google/paligemma-3b-pt-224, and
vla-serve reads tokenizer.json from the model directory.
"""

from __future__ import annotations

import argparse
import pathlib

import torch
import transformers
from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, processors, trainers

from common import add_arguments, features, image_size, open_dataset, start, train
from lerobot.policies.pi0 import modeling_pi0
from lerobot.policies.pi0.configuration_pi0 import PI0Config
from lerobot.policies.pi0.processor_pi0 import make_pi0_pre_post_processors

VISION = dict(hidden_size=144, num_hidden_layers=3, intermediate_size=288, num_attention_heads=2)
VLM = dict(width=128, depth=3, mlp_dim=256, num_heads=8, num_kv_heads=1, head_dim=16)
EXPERT = dict(width=64, depth=3, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16)
VOCAB = 64
HORIZON, N_ACTION_STEPS, MAX_DIM, MAX_TOKENS = 10, 5, 8, 12


def make_tokenizer(path: pathlib.Path, prompts: list[str]) -> transformers.PreTrainedTokenizerFast:
    """A small SentencePiece-style BPE with Gemma's special ids (pad 0, eos 1, bos 2)
    and BOS added by its post-processor, as PaliGemma's tokenizer.json does."""
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.normalizer = normalizers.Replace(" ", "\u2581")
    tok.pre_tokenizer = pre_tokenizers.Metaspace()
    trainer = trainers.BpeTrainer(vocab_size=VOCAB, special_tokens=["<pad>", "<eos>", "<bos>", "<unk>"])
    tok.train_from_iterator([p + "\n" for p in prompts] * 8, trainer)
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", 2)])
    tok.save(str(path))
    return transformers.PreTrainedTokenizerFast(
        tokenizer_file=str(path), bos_token="<bos>", eos_token="<eos>", pad_token="<pad>", unk_token="<unk>",
    )


def shrink(image_size: int, patch: int) -> None:
    modeling_pi0.get_gemma_config = lambda v: {
        "gemma_2b": modeling_pi0.GemmaConfig(**VLM),
        "gemma_300m": modeling_pi0.GemmaConfig(**EXPERT),
    }[v]
    cls = modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma
    inner = cls.__init__

    def init(self, config):
        for k, v in {**VISION, "patch_size": patch, "image_size": image_size}.items():
            setattr(config.vision_config, k, v)
        config.vision_config.projection_dim = VLM["width"]
        config.text_config.vocab_size = VOCAB
        config._vocab_size = VOCAB  # noqa: SLF001
        config.image_token_index = VOCAB
        inner(self, config)

    cls.__init__ = init


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(ap, lr=5e-4, lr_help="peak learning rate (LeRobot's preset: 2.5e-5, for fine-tuning)")
    ap.add_argument("--patch", type=int, default=16)
    args = ap.parse_args()
    say = start(args)

    ds = open_dataset(args.dataset, HORIZON)
    size = image_size(ds)
    prompts = sorted(set(ds.meta.tasks.index))
    tokenizer = make_tokenizer(args.out / "tokenizer.json", prompts)
    # LeRobot's TokenizerProcessorStep loads google/paligemma-3b-pt-224 from the hub.
    import lerobot.processor.tokenizer_processor as tp

    tp.AutoTokenizer.from_pretrained = lambda name, *a, **k: tokenizer
    shrink(size, args.patch)

    cfg = PI0Config(
        dtype="float32", device="cpu", chunk_size=HORIZON, n_action_steps=N_ACTION_STEPS, max_state_dim=MAX_DIM,
        max_action_dim=MAX_DIM, image_resolution=(size, size), tokenizer_max_length=MAX_TOKENS,
        optimizer_lr=args.lr, scheduler_decay_lr=args.lr / 10, scheduler_warmup_steps=min(500, args.steps // 10),
        scheduler_decay_steps=args.steps, **features(ds),
    )
    policy = modeling_pi0.PI0Policy(cfg)
    # The action expert's LM head is never used, but LeRobot builds it with PaliGemma's
    # 257,152-row vocabulary; one the size of ours keeps the directory small.
    policy.model.paligemma_with_expert.gemma_expert.lm_head = torch.nn.Linear(EXPERT["width"], VOCAB, bias=False)
    pre, post = make_pi0_pre_post_processors(cfg, ds.meta.stats)
    n_params = sum(p.numel() for p in policy.parameters())
    say(f"policy: {n_params / 1e6:.2f} M parameters; {len(ds)} frames, {ds.meta.total_episodes} episodes; prompts {prompts}")

    optimizer = cfg.get_optimizer_preset().build(policy.parameters())
    scheduler = cfg.get_scheduler_preset().build(optimizer, args.steps)

    def write_policy() -> None:
        policy.save_pretrained(args.out)
        pre.save_pretrained(args.out)
        post.save_pretrained(args.out)

    train(args, ds, policy, pre, optimizer, scheduler, cfg.optimizer_grad_clip_norm, write_policy, say)


if __name__ == "__main__":
    main()
