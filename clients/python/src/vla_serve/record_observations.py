"""Observations of the pick-cube task for ``vla-serve calibrate --observations``: the
scripted expert runs episodes (seeds from ``--first-seed``, kept apart from the
evaluation's) and every ``--every``-th frame is written in calibrate's recorded format,
one instruction per frame.

    python -m vla_serve.record_observations --out pick_cube_obs.safetensors \\
        --cameras observation.images.scene,observation.images.wrist

``--cameras`` names the model's cameras (``GetMetadata`` lists them) for the task's scene
and wrist views, in that order.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m vla_serve.record_observations", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--cameras", required=True, help="the model's names for the scene and wrist cameras")
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--first-seed", type=int, default=50_000)
    ap.add_argument("--every", type=int, default=3)
    ap.add_argument("--image-size", type=int, default=64)
    args = ap.parse_args(argv)
    try:
        from safetensors.numpy import save_file
    except ImportError:
        raise SystemExit("needs safetensors: pip install 'vla-serve[sim]'") from None
    from .tasks.pick_cube import CAMERAS, PickCube

    names = [c.strip() for c in args.cameras.split(",")]
    if len(names) != len(CAMERAS):
        ap.error(f"--cameras needs {len(CAMERAS)} names (for {', '.join(CAMERAS)}), got {len(names)}")
    env = PickCube(args.image_size)
    images: dict[str, list] = {n: [] for n in names}
    states, prompts = [], []
    for k in range(args.episodes):
        obs = env.reset(args.first_seed + k)
        while True:
            if env.steps % args.every == 0:
                for n, c in zip(names, CAMERAS):
                    images[n].append(obs["images"][c])
                states.append(obs["state"])
                prompts.append(obs["prompt"])
            if env.done:
                break
            obs = env.step(env.expert_action())
    env.close()
    tensors = {f"images.{n}": np.stack(v) for n, v in images.items()}
    tensors["state"] = np.stack(states).astype(np.float32)
    save_file(tensors, str(args.out), metadata={"prompts": json.dumps(prompts)})
    print(f"wrote {args.out}: {len(states)} observations from {args.episodes} episodes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
