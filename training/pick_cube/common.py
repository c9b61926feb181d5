"""What the pick-cube training scripts (train.py for pi0, train_smolvla.py for SmolVLA)
share: the options, the demonstrations in memory, the batches drawn from them (the
early-frame weighting, the recolouring and shift augmentations), and the training loop
with its checkpoints, its log and the policy directory written at each checkpoint.

The loop is deterministic from --seed and resumable: every --checkpoint-every steps the
weights, the optimiser, the schedule and the RNG states go to --work/checkpoint.pt, and
a rerun with the same arguments continues from there.
"""

from __future__ import annotations

import argparse
import itertools
import json
import pathlib
import time
from collections.abc import Callable

import numpy as np
import torch

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from vla_serve.tasks.pick_cube import COLOURS

REPO_ID = "vla-serve/pick_cube"
CAMERAS = ("observation.images.scene", "observation.images.wrist")


def add_arguments(ap: argparse.ArgumentParser, *, lr: float, lr_help: str,
                  batch_flags: tuple[str, ...] = ("--batch",)) -> None:
    """The options both scripts take (each adds its model's own after these)."""
    ap.add_argument("--dataset", type=pathlib.Path, required=True)
    ap.add_argument("--out", type=pathlib.Path, required=True, help="the policy directory to write")
    ap.add_argument("--work", type=pathlib.Path, required=True, help="checkpoint and log directory")
    ap.add_argument("--steps", type=int, default=16_000)
    ap.add_argument(*batch_flags, dest="batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=lr, help=lr_help)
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


def start(args: argparse.Namespace) -> Callable[[str], None]:
    """Threads, the global seed, the output and work directories; returns the logger
    (stdout and --work/train.log)."""
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    args.work.mkdir(parents=True, exist_ok=True)
    log = open(args.work / "train.log", "a")

    def say(msg: str) -> None:
        print(msg, flush=True)
        log.write(msg + "\n")
        log.flush()

    return say


def open_dataset(root: pathlib.Path, horizon: int) -> LeRobotDataset:
    """The demonstrations, each frame with its next `horizon` actions."""
    # The metadata alone gives the frame rate the action chunk's timestamps need.
    fps = LeRobotDatasetMetadata(REPO_ID, root=root).fps
    return LeRobotDataset(REPO_ID, root=root, delta_timestamps={"action": [i / fps for i in range(horizon)]})


def image_size(ds: LeRobotDataset) -> int:
    return ds.meta.features[CAMERAS[0]]["shape"][0]


def features(ds: LeRobotDataset) -> dict[str, dict[str, PolicyFeature]]:
    """The policy's input and output features: the two cameras, the state, the action."""
    size = image_size(ds)
    return dict(
        input_features={
            **{c: PolicyFeature(FeatureType.VISUAL, (3, size, size)) for c in CAMERAS},
            "observation.state": PolicyFeature(FeatureType.STATE, tuple(ds.meta.features["observation.state"]["shape"])),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, tuple(ds.meta.features["action"]["shape"]))},
    )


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


def early_weights(ds: LeRobotDataset, early_frames: int, early_weight: float) -> torch.Tensor:
    """Each frame's weight in the draw. Where the gripper starts, every cube is a plausible
    goal until the instruction is read; later, the cube the gripper is heading for is
    visible in the wrist camera. Drawing those first frames more often makes the
    instruction matter to the loss."""
    frame_index = torch.tensor(ds.hf_dataset.with_format(None)["frame_index"])
    return torch.where(frame_index < early_frames, early_weight, 1.0)


def draw(frames: dict, weights: torch.Tensor, args: argparse.Namespace, g: torch.Generator) -> dict:
    """One training batch, raw (images in [0, 1], robot units) as the preprocessor takes it."""
    n = len(frames["task"])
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
    return batch


def train(args: argparse.Namespace, ds: LeRobotDataset, policy: torch.nn.Module, pre: Callable,
          optimizer: torch.optim.Optimizer, scheduler, grad_clip_norm: float,
          write_policy: Callable[[], None], say: Callable[[str], None]) -> None:
    """LeRobot's training step (`policy.forward`, backward, gradient clipping, the
    optimiser and schedule steps) from the last checkpoint to --steps. `write_policy`
    writes the policy directory (at each checkpoint)."""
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
    weights = early_weights(ds, args.early_frames, args.early_weight)

    def save(step: int) -> None:
        torch.save({"policy": policy.state_dict(), "optimizer": optimizer.state_dict(),
                    "scheduler": scheduler.state_dict(), "generator": g.get_state(),
                    "torch_rng": torch.get_rng_state(), "step": step}, ckpt.with_suffix(".tmp"))
        ckpt.with_suffix(".tmp").replace(ckpt)
        write_policy()
        (args.work / "progress.json").write_text(json.dumps({"step": step}))

    policy.train()
    times, losses = [], []
    for step in range(start, args.steps):
        t = time.time()
        batch = pre(draw(frames, weights, args, g))
        loss, _ = policy.forward(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), grad_clip_norm)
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
