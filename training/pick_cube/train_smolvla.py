#!/usr/bin/env python3
"""Trains the SmolVLA demo policy: LeRobot's own SmolVLA (`SmolVLAPolicy.forward`, its
AdamW and cosine-schedule presets, its pre- and post-processors from
`make_smolvla_pre_post_processors` with the dataset's statistics), built from scratch at
dimensions that train on two CPU cores, on the pick-cube demonstrations.

    .venv-lerobot/bin/python training/pick_cube/make_dataset.py --out data/pick_cube --episodes 600
    .venv-lerobot/bin/python training/pick_cube/train_smolvla.py --dataset data/pick_cube \
        --out models/demo-smolvla --work runs/pick_cube_smolvla --size p16-deep --steps 16000 --early-weight 4 \
        --recolour

The result is LeRobot's `save_pretrained` directory (config.json, model.safetensors,
the processors and their normaliser statistics) plus the VLM's SmolVLM config as
vlm_config.json and the small tokenizer.json it was trained with, beside it, where
vla-serve reads both (`--model demo-smolvla`).

The same loop as train.py (common.py): deterministic from --seed, resumable from
--work/checkpoint.pt (a rerun with the same arguments continues; with another --steps
the cosine schedule is rebuilt to end at the new total), progress (loss, step time) to
stdout and --work/train.log, and the policy directory written at each checkpoint.
--early-weight and --recolour are train.py's (docs/demo-policy.md says why they matter:
the first frames, where only the instruction tells which cube, drawn more often; the
cubes' colours permuted in the cameras and the instruction alike).

What it builds (tests/reference/smolvla_offline.py): SmolVLA's VLM is a SmolVLM named by
`vlm_model_name`, which LeRobot reads with `AutoConfig` / `AutoProcessor` /
`AutoTokenizer.from_pretrained`. The script writes a local SmolVLM directory to
--work/vlm (a SmolVLM config at the dimensions below, a processor, and a small
byte-level BPE tokenizer, shaped as SmolVLM2's, trained on the task's prompts) and
points `vlm_model_name` there, so nothing is read from the hub. After each save, the
directory's config.json and its preprocessor's tokenizer step name the VLM
`vla-serve/pick_cube-smolvlm` instead of that local path (vla-serve reads the heads from
vlm_config.json, not from the name). To load the result with LeRobot itself, point
`vlm_model_name` and the tokenizer step back at --work/vlm (`load_saved` in
smolvla_offline.py does), or rewrite that directory with `write_vlm_dir` at these
dimensions and prompts.

From scratch: LeRobot's defaults fine-tune the action expert on a pretrained, frozen
VLM (`load_vlm_weights`, `train_expert_only`, `freeze_vision_encoder`); here the VLM is
built from its config (`load_vlm_weights=False`) and trained too (the other two False).
Even then LeRobot freezes the VLM's last layer whole, its lm_head and its final norm
(their outputs are never used); but that layer's input norm and K / V projections are
what the expert's last layer attends to, so the script trains those three (the rest of
that layer, the lm_head and the norm stay at their initial values, saved but unused).
The peak learning rate is 5e-4, as train.py's pi0 (LeRobot's SmolVLA preset, 1e-4, is
for an expert trained on a pretrained VLM; 1.5 M parameters from scratch take more:
measured below), with the preset's betas (0.9, 0.95), weight decay, gradient clip
10 and its decay to 1/40 of the peak; 500 warmup steps (a tenth of a run under 5,000), as
train.py.

Dimensions (--size; p16-deep, the default, is the shipped demo's), all float32:
  p16: SigLIP 144 wide x 3 layers (2 heads of 72, MLP 288) on the dataset's 64 px
      cameras in 16 px patches, 16 tokens a camera, the connector's scale factor 1 (no
      pixel shuffle: 16 prefix tokens a camera), as the pi0 demo's ViT; text model 128 x 3
      (4 heads over 2 K/V heads of 32, MLP 256), every layer kept, as wide and deep as the
      pi0 demo's VLM; the expert 0.75 as wide (96, the same heads, MLP 256), its layers
      self-, cross- and self-attention. 1.51 M parameters (1.34 M trained), 6.1 MB.
  p16-deep: p16 with 4 text (and expert) layers: 1.76 M parameters (1.60 M trained),
      7.1 MB. The fourth layer is what made the policy read its instruction: p16 (the
      first demo) did not, at any step, and p16-deep did by step 8,000
      (docs/demo-smolvla.md).
  p8: 8 px patches (64 ViT tokens a camera) shuffled 2 x 2 into 16, on a ViT 96 wide
      (MLP 192); text 128 x 3.
  p8-wide: p8's patches on p16's ViT, text 128 x 4.
At these sizes the step's cost follows the layer count and the ViT's tokens times its
width. Each size's step (batch 32, this script's batches and preprocessor) relative to
the pi0 demo's (train.py), timed in one process round by round, median of 15-30 rounds:
p16 0.87-0.95, p16-deep 1.01-1.11, p8 1.22-1.32, p8-wide 1.5-2.0. p16 is the size whose
step is the pi0 demo's or less. Absolute, p16: about 155 ms with 2 threads on a quiet
2-core machine (the pi0 demo's 154 ms in the same run), about 240 ms with one thread;
beside cargo builds, 2 threads took 1-2 s a step while one thread stayed at 230-280 ms,
so on a busy machine pass --threads 1. 16,000 steps: about 45 minutes quiet, 65-75
minutes with one thread; the first run also spends a few minutes (up to 9 beside a
build) reading the frames into --work/frames.pt, which train.py's cache is identical
to and can be copied from.

The peak learning rate, measured (1,000-step runs of this script, --early-weight 4
--recolour, the schedule scaled to 1,000 steps; mean loss over the last 100): 1e-4
(LeRobot's preset) 0.890, 5e-4 0.690, 1e-3 0.684.

Rest of the shape: chunk 10, 5 actions executed a chunk (as the pi0 demo), state and
action (4 each) padded to 8, prompts padded to at most 12 tokens, 10 Euler steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import shutil
import sys

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / "tests" / "reference"))

import smolvla_offline as so  # noqa: E402  (sets the hub offline before transformers loads)

from common import add_arguments, features, image_size, open_dataset, start, train  # noqa: E402
from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors  # noqa: E402

HORIZON, N_ACTION_STEPS, MAX_DIM, MAX_TOKENS = 10, 5, 8, 12
# The name the saved directory records for its VLM (the local one is a scratch path).
VLM_NAME = "vla-serve/pick_cube-smolvlm"
# LeRobot's SmolVLA scheduler preset decays to 2.5e-6 from a peak of 1e-4.
DECAY_RATIO = 2.5e-6 / 1e-4

COMMON = dict(
    image_size=64, text_width=128, text_heads=4, text_kv_heads=2, head_dim=32, text_mlp=256, vocab_size=None,
    chunk_size=HORIZON, n_action_steps=N_ACTION_STEPS, max_state_dim=MAX_DIM, max_action_dim=MAX_DIM,
    tokenizer_max_length=MAX_TOKENS, resize=64, expert_width_multiplier=0.75,
    self_attn_every_n_layers=2, attention_mode="cross_attn",
)
SIZES = {
    # The demo's: the pi0 demo's ViT and cameras (16 tokens of 16 px), its VLM's width and depth.
    "p16": so.Dims(patch_size=16, scale_factor=1, vision_width=144, vision_layers=3, vision_heads=2, vision_mlp=288,
                   text_layers=3, num_vlm_layers=3, **COMMON),
    "p16-deep": so.Dims(patch_size=16, scale_factor=1, vision_width=144, vision_layers=3, vision_heads=2,
                        vision_mlp=288, text_layers=4, num_vlm_layers=4, **COMMON),
    "p8": so.Dims(patch_size=8, scale_factor=2, vision_width=96, vision_layers=3, vision_heads=2, vision_mlp=192,
                  text_layers=3, num_vlm_layers=3, **COMMON),
    "p8-wide": so.Dims(patch_size=8, scale_factor=2, vision_width=144, vision_layers=3, vision_heads=2,
                       vision_mlp=288, text_layers=4, num_vlm_layers=4, **COMMON),
}


def train_last_layer_kv(policy) -> None:
    """LeRobot freezes the VLM's last layer whole when the VLM is trained (its output is
    unused); its input norm and K / V projections still feed the expert's last layer."""
    last = policy.model.vlm_with_expert.get_vlm_model().text_model.layers[-1]
    for module in (last.input_layernorm, last.self_attn.k_proj, last.self_attn.v_proj):
        for p in module.parameters():
            p.requires_grad = True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(ap, lr=5e-4, lr_help="peak learning rate (LeRobot's SmolVLA preset: 1e-4, for an expert on a pretrained VLM)",
                  batch_flags=("--batch-size", "--batch"))
    ap.add_argument("--size", choices=sorted(SIZES), default="p16-deep", help="the model's dimensions (see above)")
    ap.add_argument("--attention-mode", choices=("cross_attn", "self_attn"), default="cross_attn",
                    help="LeRobot's attention_mode: how the expert's layers reach the prefix (cross_attn: every "
                         "other layer cross-attends to the VLM's keys and values; self_attn: every layer attends "
                         "to prefix and suffix together, as pi0's)")
    args = ap.parse_args()
    say = start(args)

    ds = open_dataset(args.dataset, HORIZON)
    dims = dataclasses.replace(SIZES[args.size], attention_mode=args.attention_mode)
    if image_size(ds) != dims.image_size:
        raise SystemExit(f"the dataset's cameras are {image_size(ds)} px; the model is built for {dims.image_size}")
    prompts = sorted(set(ds.meta.tasks.index))
    # SmolVLA appends "\n" to every task before tokenizing.
    vlm_dir = so.write_vlm_dir(args.work / "vlm", dims, [p + "\n" for p in prompts])

    policy = so.build_policy(
        dims, vlm_dir, seed=None, **features(ds),
        train_expert_only=False, freeze_vision_encoder=False, load_vlm_weights=False,
        optimizer_lr=args.lr, scheduler_decay_lr=args.lr * DECAY_RATIO,
        scheduler_warmup_steps=min(500, args.steps // 10), scheduler_decay_steps=args.steps,
    )
    train_last_layer_kv(policy)
    cfg = policy.config
    pre, post = make_smolvla_pre_post_processors(cfg, ds.meta.stats)
    n_params = sum(p.numel() for p in policy.parameters())
    n_trained = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    say(f"policy ({args.size}): {n_params / 1e6:.2f} M parameters, {n_trained / 1e6:.2f} M trained; "
        f"{len(ds)} frames, {ds.meta.total_episodes} episodes; prompts {prompts}")

    optimizer = cfg.get_optimizer_preset().build(policy.parameters())
    scheduler = cfg.get_scheduler_preset().build(optimizer, args.steps)

    def write_policy() -> None:
        policy.save_pretrained(args.out)
        pre.save_pretrained(args.out)
        post.save_pretrained(args.out)
        shutil.copyfile(vlm_dir / "tokenizer.json", args.out / "tokenizer.json")
        shutil.copyfile(vlm_dir / "config.json", args.out / "vlm_config.json")
        so.rewrite_vlm_name(args.out, VLM_NAME)

    train(args, ds, policy, pre, optimizer, scheduler, cfg.optimizer_grad_clip_norm, write_policy, say)


if __name__ == "__main__":
    main()
