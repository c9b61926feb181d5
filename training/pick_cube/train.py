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
import itertools
import json
import pathlib
import time

import numpy as np
import torch
import transformers
from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, processors, trainers

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.pi0 import modeling_pi0
from lerobot.policies.pi0.configuration_pi0 import PI0Config
from lerobot.policies.pi0.processor_pi0 import make_pi0_pre_post_processors
from vla_serve.tasks.pick_cube import COLOURS

CAMERAS = ("observation.images.scene", "observation.images.wrist")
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


def load_frames(ds: LeRobotDataset) -> dict[str, torch.Tensor | list[str]]:
    """Every training sample in memory: images as uint8, the state, the next HORIZON
    actions and their padding flags, the task."""
    out: dict[str, list] = {k: [] for k in (*CAMERAS, "observation.state", "action", "action_is_pad", "task")}
    for i in range(len(ds)):
        item = ds[i]
        for c in CAMERAS:
            out[c].append((item[c] * 255).round().to(torch.uint8))
        for k in ("observation.state", "action", "action_is_pad", "task"):
            out[k].append(item[k])
    return {k: (v if k == "task" else torch.stack(v)) for k, v in out.items()}


def shift(images: torch.Tensor, pad: int, g: torch.Generator) -> torch.Tensor:
    """Random translations of up to `pad` pixels (replicate padding), one per image."""
    if pad == 0:
        return images
    n, _, h, w = images.shape
    padded = torch.nn.functional.pad(images, (pad, pad, pad, pad), mode="replicate")
    dx = torch.randint(0, 2 * pad + 1, (n,), generator=g)
    dy = torch.randint(0, 2 * pad + 1, (n,), generator=g)
    return torch.stack([padded[i, :, dy[i] : dy[i] + h, dx[i] : dx[i] + w] for i in range(n)])


# The cubes' colours, in the task's order (red, green, blue: each one's dominant channel
# is its index), and the saturation above which a pixel is a cube's: the table's wood is
# about 0.3, a lit cube face 0.7 or more.
COLOUR_NAMES = tuple(COLOURS)
CUBE_RGB = torch.tensor(list(COLOURS.values()))
CUBE_SATURATION = 0.45
PERMUTATIONS = torch.tensor(list(itertools.permutations(range(len(COLOURS)))))


def recolour(images: list[torch.Tensor], tasks: list[str], g: torch.Generator) -> tuple[list[torch.Tensor], list[str]]:
    """The same sample with the cubes' colours permuted, in every camera and in the
    instruction alike: "red" becomes, say, "blue" and the red cube is painted blue, so the
    action (go to that cube) is unchanged. 600 recorded layouts become 3,600, and a policy
    can no longer learn which way to go from the layout alone and must read the colour it
    is told. A cube pixel keeps its shading: its dominant channel's value over the cube
    colour's sets the brightness of the new colour."""
    n = len(tasks)
    perm = PERMUTATIONS[torch.randint(0, len(PERMUTATIONS), (n,), generator=g)]  # old colour -> new
    out = []
    for batch in images:
        x = batch.float()
        top, channel = x.max(dim=1)  # the dominant channel is the cube's colour index
        saturation = (top - x.min(dim=1).values) / top.clamp(min=1)
        shade = top / CUBE_RGB[channel, channel]
        new = perm.gather(1, channel.flatten(1)).view_as(channel)
        painted = (shade[..., None] * CUBE_RGB[new]).clamp(0, 255).permute(0, 3, 1, 2)
        out.append(torch.where((saturation > CUBE_SATURATION)[:, None], painted, x).round().to(torch.uint8))
    renamed = []
    for task, p in zip(tasks, perm.tolist()):
        word = next(c for c in COLOUR_NAMES if f" {c} " in task)
        renamed.append(task.replace(f" {word} ", f" {COLOUR_NAMES[p[COLOUR_NAMES.index(word)]]} "))
    return out, renamed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=pathlib.Path, required=True)
    ap.add_argument("--out", type=pathlib.Path, required=True, help="the policy directory to write")
    ap.add_argument("--work", type=pathlib.Path, required=True, help="checkpoint and log directory")
    ap.add_argument("--steps", type=int, default=16_000)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=5e-4, help="peak learning rate (LeRobot's preset: 2.5e-5, for fine-tuning)")
    ap.add_argument("--patch", type=int, default=16)
    ap.add_argument("--shift", type=int, default=0, help="random image translation (pixels) as augmentation")
    ap.add_argument("--early-frames", type=int, default=4,
                    help="an episode's first frames, where the instruction alone decides which way to go")
    ap.add_argument("--early-weight", type=float, default=1.0,
                    help="how much more often those frames are drawn (1: uniform)")
    ap.add_argument("--recolour", action="store_true",
                    help="permute the cubes' colours in the images and the instruction alike (augmentation)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--checkpoint-every", type=int, default=1000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--time-only", type=int, default=0, help="time this many steps and exit")
    ap.add_argument("--stop-after", type=int, default=0,
                    help="checkpoint and exit after this step (a later run resumes, with other options if given)")
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    args.work.mkdir(parents=True, exist_ok=True)
    log = open(args.work / "train.log", "a")

    def say(msg: str) -> None:
        print(msg, flush=True)
        log.write(msg + "\n")
        log.flush()

    # The metadata alone gives the frame rate the action chunk's timestamps need.
    fps = LeRobotDatasetMetadata("vla-serve/pick_cube", root=args.dataset).fps
    ds = LeRobotDataset(
        "vla-serve/pick_cube", root=args.dataset, delta_timestamps={"action": [i / fps for i in range(HORIZON)]}
    )
    image_size = ds.meta.features[CAMERAS[0]]["shape"][0]
    prompts = sorted(set(ds.meta.tasks.index))
    tokenizer = make_tokenizer(args.out / "tokenizer.json", prompts)
    # LeRobot's TokenizerProcessorStep loads google/paligemma-3b-pt-224 from the hub.
    import lerobot.processor.tokenizer_processor as tp

    tp.AutoTokenizer.from_pretrained = lambda name, *a, **k: tokenizer
    shrink(image_size, args.patch)

    features = dict(
        input_features={
            **{c: PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)) for c in CAMERAS},
            "observation.state": PolicyFeature(FeatureType.STATE, tuple(ds.meta.features["observation.state"]["shape"])),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, tuple(ds.meta.features["action"]["shape"]))},
    )
    cfg = PI0Config(
        dtype="float32", device="cpu", chunk_size=HORIZON, n_action_steps=N_ACTION_STEPS, max_state_dim=MAX_DIM,
        max_action_dim=MAX_DIM, image_resolution=(image_size, image_size), tokenizer_max_length=MAX_TOKENS,
        optimizer_lr=args.lr, scheduler_decay_lr=args.lr / 10, scheduler_warmup_steps=min(500, args.steps // 10),
        scheduler_decay_steps=args.steps, **features,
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
    g = torch.Generator().manual_seed(args.seed)
    start = 0
    ckpt = args.work / "checkpoint.pt"
    if ckpt.exists() and not args.time_only:
        state = torch.load(ckpt, weights_only=False)
        policy.load_state_dict(state["policy"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        g.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        start = state["step"]
        say(f"resumed at step {start}")

    t0 = time.time()
    cache = args.work / "frames.pt"
    if cache.exists():
        frames = torch.load(cache, weights_only=False)
    else:
        frames = load_frames(ds)
        torch.save(frames, cache)
    say(f"loaded {len(ds)} samples in {time.time() - t0:.0f} s")
    n = len(ds)
    # Where the gripper starts, every cube is a plausible goal until the instruction is
    # read; later, the cube the gripper is heading for is visible in the wrist camera.
    # Drawing those first frames more often makes the instruction matter to the loss.
    frame_index = torch.tensor(ds.hf_dataset.with_format(None)["frame_index"])
    weights = torch.where(frame_index < args.early_frames, args.early_weight, 1.0)

    def save(step: int) -> None:
        torch.save({"policy": policy.state_dict(), "optimizer": optimizer.state_dict(),
                    "scheduler": scheduler.state_dict(), "generator": g.get_state(),
                    "torch_rng": torch.get_rng_state(), "step": step}, ckpt.with_suffix(".tmp"))
        ckpt.with_suffix(".tmp").replace(ckpt)
        policy.save_pretrained(args.out)
        pre.save_pretrained(args.out)
        post.save_pretrained(args.out)
        (args.work / "progress.json").write_text(json.dumps({"step": step}))

    policy.train()
    times, losses = [], []
    for step in range(start, args.steps):
        t = time.time()
        if args.early_weight == 1.0:
            idx = torch.randint(0, n, (args.batch,), generator=g)
        else:
            idx = torch.multinomial(weights, args.batch, replacement=True, generator=g)
        images = [frames[c][idx] for c in CAMERAS]
        tasks = [frames["task"][i] for i in idx.tolist()]
        if args.recolour:
            images, tasks = recolour(images, tasks, g)
        batch = {c: shift(im, args.shift, g).float() / 255 for c, im in zip(CAMERAS, images)}
        batch["observation.state"] = frames["observation.state"][idx]
        batch["action"] = frames["action"][idx]
        batch["action_is_pad"] = frames["action_is_pad"][idx]
        batch["task"] = tasks
        batch = pre(batch)
        loss, _ = policy.forward(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.optimizer_grad_clip_norm)
        optimizer.step()
        scheduler.step()
        times.append(time.time() - t)
        losses.append(loss.item())
        if args.time_only and step + 1 - start >= args.time_only:
            say(f"median step {np.median(times[1:]) * 1000:.0f} ms over {len(times) - 1} steps")
            return
        if (step + 1) % 100 == 0:
            say(f"step {step + 1} loss {np.mean(losses):.4f} lr {scheduler.get_last_lr()[0]:.2e} "
                f"step {np.median(times) * 1000:.0f} ms")
            times, losses = [], []
        if (step + 1) % args.checkpoint_every == 0 or step + 1 in (args.steps, args.stop_after):
            save(step + 1)
        if step + 1 == args.stop_after:
            say(f"stopped after step {step + 1}")
            return
    say("done")


if __name__ == "__main__":
    main()
