#!/usr/bin/env python3
"""Demonstrations of the pick-cube task by its scripted expert, written as a LeRobot
dataset with LeRobot's own API (LeRobotDataset.create / add_frame / save_episode).

    .venv-lerobot/bin/pip install "lerobot[pi]==0.6.1" mujoco ./clients/python
    .venv-lerobot/bin/python training/pick_cube/make_dataset.py --out data/pick_cube

Deterministic from --seed: episode i is the task's episode of seed (seed + i). While
recording, the executed move is the expert's plus Gaussian noise (DART), and now and
then, while the expert travels above the cubes, a push: a few steps of a move in a
random direction. The recorded action is always the expert's clean one, so the data
also shows how to recover from states a wrong policy reaches (overshot, off towards
another cube). After the cube is up the expert holds it for a
few more steps, so "done" states are in the data too.
"""

from __future__ import annotations

import argparse
import pathlib
import shutil
import time

import numpy as np

from lerobot.datasets.lerobot_dataset import LeRobotDataset
from vla_serve.tasks.pick_cube import CAMERAS, PickCube

HOLD_STEPS = 3


def features(size: int) -> dict:
    image = {"dtype": "image", "shape": (size, size, 3), "names": ["height", "width", "channels"]}
    vec = {"dtype": "float32", "shape": (4,), "names": list(PickCube.state_names)}
    return {
        **{f"observation.images.{c}": dict(image) for c in CAMERAS},
        "observation.state": dict(vec),
        "action": {**vec, "names": list(PickCube.action_names)},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--episodes", type=int, default=600)
    ap.add_argument("--seed", type=int, default=100_000, help="episode i uses seed + i (eval seeds start at 0)")
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--noise", type=float, default=0.006, help="std of the executed xyz noise (m)")
    ap.add_argument("--push-prob", type=float, default=0.08, help="chance per travelling step that a push starts")
    ap.add_argument("--push", type=float, default=0.03, help="length of a push's move per step (m)")
    args = ap.parse_args()

    if args.out.exists():
        shutil.rmtree(args.out)
    ds = LeRobotDataset.create(
        repo_id="vla-serve/pick_cube", fps=PickCube.control_hz, features=features(args.image_size),
        root=args.out, robot_type="gantry", use_videos=False,
    )
    env = PickCube(args.image_size)
    noise = np.random.default_rng(args.seed)
    t0, frames, ok = time.time(), 0, 0
    for i in range(args.episodes):
        obs = env.reset(args.seed + i)
        hold, push_left, push = 0, 0, np.zeros(3, dtype=np.float32)
        while env.steps < env.max_steps and hold < HOLD_STEPS:
            action = env.expert_action()
            ds.add_frame({
                **{f"observation.images.{c}": obs["images"][c] for c in CAMERAS},
                "observation.state": obs["state"],
                "action": action,
                "task": obs["prompt"],
            })
            executed = action.copy()
            if push_left == 0 and env.expert_phase == "above" and noise.random() < args.push_prob:
                push_left = int(noise.integers(2, 5))
                d = noise.normal(size=3)
                d[2] = 0.3 * abs(d[2])  # sideways or up: a push down would land on a cube
                push = (d / np.linalg.norm(d) * args.push).astype(np.float32)
            if push_left:
                executed[:3] = push
                push_left -= 1
            else:
                executed[:3] += noise.normal(0, args.noise, 3).astype(np.float32)
            obs = env.step(executed)
            frames += 1
            hold += env.success()
        ok += env.success()
        ds.save_episode()
        if (i + 1) % 50 == 0:
            print(f"{i + 1} episodes, {frames} frames, expert success {ok}/{i + 1}, {time.time() - t0:.0f} s", flush=True)
    ds.finalize()
    print(f"wrote {args.out}: {args.episodes} episodes, {frames} frames, expert success {ok}/{args.episodes}")


if __name__ == "__main__":
    main()
