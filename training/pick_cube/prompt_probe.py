#!/usr/bin/env python3
"""Does a served pick-cube policy read its instruction? For each layout (episode seed),
the first chunk is asked for under each of the three instructions with the same noise,
and under one instruction with two noises; what is compared is where the chunk's first
5 moves take the gripper (the sum of their x, y, z). A policy that reads the colour it is
told heads somewhere else for each instruction, so its chunks differ more across
instructions than across noises; one that ignores the instruction differs across
instructions only as much as the noise moves it.

    target/release/vla-serve serve --model demo-smolvla --sampler euler-10 --no-reuse &
    python training/pick_cube/prompt_probe.py --port 50051 --layouts 20 --first-seed 0

Seeds from 0 are the evaluation's layouts; the demonstrations' are from 100,000
(make_dataset.py). Prints both mean distances (metres) and their ratio.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "clients" / "python" / "src"))

from vla_serve import eval as evaluation  # noqa: E402
from vla_serve.tasks.pick_cube import COLOURS, PickCube  # noqa: E402

MOVES = 5


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=50051, help="the server's gRPC port")
    ap.add_argument("--layouts", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    args = ap.parse_args()

    policy = evaluation.GrpcPolicy(args.host, args.port, None, None)
    task = PickCube()
    mapping = policy.cameras(list(task.cameras))
    prompts = [f"pick up the {c} cube" for c in COLOURS]
    across_prompts, across_noise = [], []
    for seed in range(args.first_seed, args.first_seed + args.layouts):
        obs = task.reset(seed)

        def reach(prompt: str, noise_seed: int) -> np.ndarray:
            # A fresh session each time: no reuse cache, no previous chunk.
            session = f"probe-{seed}-{prompt}-{noise_seed}"
            chunk = policy.act({**obs, "prompt": prompt}, session, None, noise_seed, mapping)["actions"]
            return chunk[:MOVES, :3].sum(axis=0)

        first = {p: reach(p, 1) for p in prompts}
        across_prompts.append(np.mean([np.linalg.norm(first[a] - first[b])
                                       for i, a in enumerate(prompts) for b in prompts[i + 1:]]))
        across_noise.append(np.mean([np.linalg.norm(first[p] - reach(p, 2)) for p in prompts]))
    task.close()
    p, n = float(np.mean(across_prompts)), float(np.mean(across_noise))
    print(f"{args.layouts} layouts from seed {args.first_seed}: the first {MOVES} moves differ by {p:.4f} m across "
          f"instructions and {n:.4f} m across noises (ratio {p / n:.2f}; a policy that ignores the instruction: about 1)")


if __name__ == "__main__":
    main()
