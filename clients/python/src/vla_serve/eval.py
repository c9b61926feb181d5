"""Closed-loop evaluation of a served policy: episodes of a simulated task, run against a
vla-serve (gRPC) or any openpi-protocol server (websocket), with the success rate and
what the server reported about each chunk.

    python -m vla_serve.eval --host localhost --port 50051 --episodes 200 --first-seed 0
    python -m vla_serve.eval --task libero --suite libero_spatial --protocol openpi --port 8000 ...

Episode k is the task's episode of seed ``first-seed + k``: the same scene and
instruction whatever the server's settings, so two runs over the same seeds are paired
episode by episode. Each episode is one server session (a fresh one: cold caches).

The robot asks for a chunk, executes its first ``--replan`` actions and asks again, until
the task succeeds or runs out of steps. With ``--rtc`` execution is asynchronous, in
simulated time: after ``--replan`` actions the observation is taken and sent with
``rtc {executed, delay}``, the robot executes ``--delay`` more actions of the old chunk
while the call "runs", then continues with the new chunk at index ``--delay``, as
vla-serve's ActionBroker does on a real robot (which measures the delay instead of
fixing it). ``--no-guidance`` asks the server to measure the boundary jump without
pulling the new chunk toward the old one. Every gRPC Act also says how many actions of
the last chunk the robot had executed when it took the observation (``executed``), what
the ``warm-N`` sampler shifts that chunk by.

``--baseline`` also asks the server, for every observation, for the chunk of 10 Euler
steps with no token reuse from the same noise (in a shadow session, so the episode's own
caches are untouched) and reports the action error of the served chunks to it: the
action error to the baseline on the same observations.

It prints the success rate with its Wilson 95 % interval, the Act latency (the server's
own total, median and p95), the share of chunks computed with token reuse, with a
warm-start sampler the share of chunks started warm (and why the others were cold), and
with ``--rtc`` the boundary jump; ``--json`` writes all of it with every episode, ``--video``
an MP4 or GIF of the first ``--video-episodes`` episodes, each frame captioned with the
episode's seed and instruction. The video is encoded last, once the summary is printed
and the JSON written: a video that cannot be written is an error of its own (exit
status 1) that loses none of the results.
"""

from __future__ import annotations

import argparse
import collections
import concurrent.futures
import json
import math
import pathlib
import statistics
import sys
import threading
import time
from typing import Any, Optional

import numpy as np

from . import video
from .eval_policies import GrpcPolicy, OpenpiPolicy  # noqa: F401  (the eval's two servers)


def wilson(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95 % by default)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def paired_difference(first: list[bool], second: list[bool], z: float = 1.959964) -> tuple[float, float, float]:
    """The difference of two success rates over the same episodes (``first`` minus
    ``second``, episode by episode) with Newcombe's 95 % interval for paired proportions
    (his method 10: each rate's Wilson interval, joined through the correlation of the
    pairs). Paired episodes mostly agree, so this interval is much narrower than the two
    rates' own intervals suggest."""
    if len(first) != len(second):
        raise ValueError(f"paired rows need the same episodes: {len(first)} against {len(second)}")
    n = len(first)
    if n == 0:
        return (0.0, -1.0, 1.0)
    both = sum(1 for x, y in zip(first, second) if x and y)
    only_first = sum(1 for x, y in zip(first, second) if x and not y)
    only_second = sum(1 for x, y in zip(first, second) if y and not x)
    neither = n - both - only_first - only_second
    p1, p2 = (both + only_first) / n, (both + only_second) / n
    l1, u1 = wilson(both + only_first, n, z)
    l2, u2 = wilson(both + only_second, n, z)
    den = (both + only_first) * (only_second + neither) * (both + only_second) * (only_first + neither)
    # A margin of 0 or n leaves the correlation undefined: taken as 0 (unpaired).
    phi = 0.0 if den == 0 else (both * neither - only_first * only_second) / math.sqrt(den)
    lower = math.sqrt(max(0.0, (p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2))
    upper = math.sqrt(max(0.0, (u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2))
    diff = p1 - p2
    return (diff, max(-1.0, diff - lower), min(1.0, diff + upper))


def percentile(xs: list[float], q: float) -> Optional[float]:
    if not xs:
        return None
    s = sorted(xs)
    return s[min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))]


def make_task(args):
    """The task at its own camera resolution (64 px pick-cube, 224 px LIBERO as openpi
    renders it) and step limit, unless `--image-size` / `--max-steps` say otherwise."""
    if args.task == "pick-cube":
        from .tasks.pick_cube import PickCube

        task = PickCube(image_size=args.image_size or 64)
    else:
        from .tasks.libero import LiberoTask

        task = LiberoTask(args.suite, image_size=args.image_size or 224)
    if args.max_steps is not None:
        task.max_steps = args.max_steps
    return task


def act_seed(episode_seed: int, k: int) -> int:
    """The noise seed of an episode's k-th chunk: the same in every run of the episode."""
    return (episode_seed * 1_000_003 + k) % (1 << 63)


def run_episode(task, policy, seed: int, args, mapping, frames: Optional[list]) -> dict:
    obs = task.reset(seed)
    session = policy.new_session()
    shadow = f"{session}-baseline" if args.baseline else None
    acts: list[dict] = []
    dims = len(task.action_names)

    def ask(o: dict, rtc: Optional[dict], executed: int) -> np.ndarray:
        k = len(acts)
        r = policy.act(o, session, rtc, act_seed(seed, k), mapping, executed)
        fact = {"server_ms": r["server_ms"], "round_trip_ms": r["round_trip_ms"], "reuse": r["reuse"],
                "drift_refresh": r.get("full_reason") == "drift"}
        if r.get("batch") is not None:
            fact["batch"] = r["batch"]["size"]
        if r.get("warm") is not None:
            fact["warm"] = r["warm"]["warm"]
            fact["warm_cold_reason"] = r["warm"]["cold_reason"] or None
        if r["rtc"] is not None:
            fact["rtc_status"] = r["rtc"]["status"]
            fact["boundary_jump"] = r["rtc"]["boundary_jump"]
        if shadow is not None:
            base = policy.baseline(o, shadow, act_seed(seed, k), mapping)
            n = min(len(base), len(r["actions"]))
            fact["error_to_baseline"] = float(
                np.sqrt(np.mean((r["actions"][:n, :dims] - base[:n, :dims]) ** 2))
            )
        acts.append(fact)
        return r["actions"][:, :dims]

    label = f"seed {seed}: {task.prompt}"

    def record() -> None:
        if frames is not None:
            frames.append(video.caption(task.video_frame(), label))

    def execute(action, observe: bool) -> None:
        # Cameras render only for the observation the next Act sends (or a video).
        nonlocal obs
        seen = task.step(action, observe=observe or frames is not None)
        obs = seen if seen is not None else obs
        record()

    record()
    guidance = not args.no_guidance
    chunk = ask(obs, {"guidance": guidance} if args.rtc else None, 0)
    index = 0
    while not task.done:
        if index >= args.replan or index >= len(chunk):
            if args.rtc:
                seen, executed = obs, index
                # The robot goes on with the old chunk while the call runs. The last of
                # those steps is observed: when the new chunk starts at or past
                # --replan (delay >= replan), the next Act is sent from there at once.
                for i in range(args.delay):
                    if task.done or index >= len(chunk):
                        break
                    execute(chunk[index], observe=i == args.delay - 1)
                    index += 1
                if task.done:
                    break
                meanwhile = index - executed
                chunk = ask(seen, {"executed": executed, "delay": args.delay, "guidance": guidance}, executed)
                index = meanwhile
            else:
                chunk = ask(obs, None, index)
                index = 0
            continue
        execute(chunk[index], observe=index + 1 >= min(args.replan, len(chunk)))
        index += 1
    policy.end_session(session)
    if shadow is not None:
        policy.end_session(shadow)
    episode = {"seed": seed, "prompt": task.prompt, "success": task.success(), "steps": task.steps, "acts": acts}
    if hasattr(task, "outcome"):
        episode["outcome"] = task.outcome()
    return episode


def summarise(episodes: list[dict], args) -> dict:
    n = len(episodes)
    k = sum(e["success"] for e in episodes)
    lo, hi = wilson(k, n)
    acts = [a for e in episodes for a in e["acts"]]
    server = [a["server_ms"] for a in acts if a["server_ms"] is not None]
    rtt = [a["round_trip_ms"] for a in acts]
    jumps = [a["boundary_jump"] for a in acts if a.get("boundary_jump") is not None]
    errors = [a["error_to_baseline"] for a in acts if "error_to_baseline" in a]
    warm = [a for a in acts if "warm" in a]
    batched = [a for a in acts if "batch" in a]
    by_prompt: dict[str, list[int]] = {}
    for e in episodes:
        by_prompt.setdefault(e["prompt"], []).append(int(e["success"]))
    outcomes = collections.Counter(e["outcome"] for e in episodes if "outcome" in e)
    return {
        "task": args.task if args.task == "pick-cube" else f"libero/{args.suite}",
        "episodes": n,
        "first_seed": args.first_seed,
        "successes": k,
        "success_rate": k / n if n else None,
        "wilson95": [lo, hi],
        "by_prompt": {p: {"episodes": len(v), "successes": sum(v)} for p, v in sorted(by_prompt.items())},
        "outcomes": dict(sorted(outcomes.items())) or None,
        "acts": len(acts),
        "act_ms_median": statistics.median(server) if server else None,
        "act_ms_p95": percentile(server, 0.95),
        "round_trip_ms_median": statistics.median(rtt) if rtt else None,
        "reuse_share": (sum(a["reuse"] for a in acts) / len(acts)) if acts else None,
        # Chunks the drift rule ran in full (planned as reuse chunks, the scene had moved on).
        "drift_share": (sum(a.get("drift_refresh", False) for a in acts) / len(acts)) if acts else None,
        # Chunks the warm-start sampler started from the last one, and why the others were cold.
        "warm_share": (sum(a["warm"] for a in warm) / len(warm)) if warm else None,
        "warm_cold_reasons": dict(sorted(collections.Counter(
            a["warm_cold_reason"] for a in warm if a["warm_cold_reason"]).items())) or None,
        # The mean size of the server batch each Act ran in (with --robots N, up to N).
        "mean_batch_size": statistics.fmean(a["batch"] for a in batched) if batched else None,
        "boundary_jump_median": statistics.median(jumps) if jumps else None,
        "boundary_jump_p95": percentile(jumps, 0.95),
        "error_to_baseline_mean": statistics.fmean(errors) if errors else None,
        "mean_steps": statistics.fmean(e["steps"] for e in episodes) if episodes else None,
        "replan": args.replan,
        "rtc": {"delay": args.delay, "guidance": not args.no_guidance} if args.rtc else None,
    }


def report(s: dict) -> str:
    lo, hi = s["wilson95"]
    lines = [
        f"{s['task']}: {s['successes']}/{s['episodes']} succeeded = {100 * s['success_rate']:.1f} % "
        f"(Wilson 95 %: {100 * lo:.1f}-{100 * hi:.1f} %), seeds {s['first_seed']}-{s['first_seed'] + s['episodes'] - 1}",
    ]
    if s["act_ms_median"] is not None:
        lines.append(
            f"Act latency (server): median {s['act_ms_median']:.1f} ms, p95 {s['act_ms_p95']:.1f} ms over {s['acts']} Acts"
            f" (round trip median {s['round_trip_ms_median']:.1f} ms)"
        )
    lines.append(f"chunks with token reuse: {100 * (s['reuse_share'] or 0):.1f} %, "
                 f"run in full by the drift rule: {100 * (s.get('drift_share') or 0):.1f} %")
    if s.get("warm_share") is not None:
        cold = ", ".join(f"{k} {v}" for k, v in (s.get("warm_cold_reasons") or {}).items())
        lines.append(f"chunks warm-started from the last one: {100 * s['warm_share']:.1f} %"
                     + (f" (cold: {cold})" if cold else ""))
    if s["boundary_jump_median"] is not None:
        lines.append(f"boundary jump: median {s['boundary_jump_median']:.4f}, p95 {s['boundary_jump_p95']:.4f}")
    if s["error_to_baseline_mean"] is not None:
        lines.append(f"action error to 10 steps without reuse (RMS, same observations): {s['error_to_baseline_mean']:.4f}")
    for p, v in s["by_prompt"].items():
        lines.append(f"  {p}: {v['successes']}/{v['episodes']}")
    if s.get("outcomes"):
        lines.append("outcomes: " + ", ".join(f"{k} {v}" for k, v in s["outcomes"].items()))
    return "\n".join(lines)


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The module's docstring as written, and each option's default after its help
    (where it has one worth showing: not for flags, nor for options off by default)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (
            "%(default)" not in text
            and action.option_strings
            # By identity: a default of 0 is worth showing, and 0 == False.
            and not any(action.default is v for v in (None, False, argparse.SUPPRESS))
        ):
            text += " (default: %(default)s)"
        return text


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m vla_serve.eval", description=__doc__, formatter_class=HelpFormatter)
    ap.add_argument("--host", default="localhost", help="the server's host")
    ap.add_argument("--port", type=int, default=50051,
                    help="the server's port: its gRPC port, or its websocket's with --protocol openpi")
    ap.add_argument("--api-key", default=None, help="the server's API key, if it was started with one")
    ap.add_argument("--protocol", choices=("grpc", "openpi"), default="grpc",
                    help="vla-serve's gRPC API, or the openpi websocket protocol (any openpi server, through "
                         "openpi-client)")
    ap.add_argument("--task", choices=("pick-cube", "libero"), default="pick-cube",
                    help="the simulated task: the demo policy's MuJoCo pick-cube, or LIBERO")
    ap.add_argument("--suite", default="libero_spatial", help="the LIBERO suite, with --task libero")
    ap.add_argument("--episodes", type=int, default=50, help="episodes to run")
    ap.add_argument("--first-seed", type=int, default=0,
                    help="the seed of the first episode; episode k is seed first-seed + k")
    ap.add_argument("--replan", type=int, default=5, help="actions executed from each chunk before the next Act")
    ap.add_argument("--rtc", action="store_true",
                    help="asynchronous execution with real-time chunking (gRPC only)")
    ap.add_argument("--delay", type=int, default=2, help="with --rtc: actions executed while an Act runs")
    ap.add_argument("--no-guidance", action="store_true",
                    help="with --rtc: measure the boundary jump, do not guide the new chunk toward the old")
    ap.add_argument("--baseline", action="store_true",
                    help="also score each chunk against 10 Euler steps without reuse from the same noise (gRPC "
                         "only)")
    ap.add_argument("--sampler", default=None,
                    help="a per-request sampler (two-step, euler, euler-N, warm-N); default: the server's")
    ap.add_argument("--image-size", type=int, default=None,
                    help="camera resolution the task renders (default: 64 pick-cube, 224 LIBERO)")
    ap.add_argument("--max-steps", type=int, default=None,
                    help="steps before an episode counts as failed (default: the task's own, 60 pick-cube, "
                         "openpi's per LIBERO suite)")
    ap.add_argument("--json", type=pathlib.Path, default=None, metavar="FILE",
                    help="write the summary, the server's settings and every episode's Acts here")
    ap.add_argument("--video", type=pathlib.Path, default=None, metavar="FILE",
                    help="write the first --video-episodes episodes here, captioned with their instructions: "
                         f"{', '.join(video.SUFFIXES)} (MP4, MOV and MKV need ffmpeg: imageio-ffmpeg)")
    ap.add_argument("--video-episodes", type=int, default=1, help="episodes recorded with --video")
    ap.add_argument("--quiet", action="store_true", help="no line per episode, only the summary")
    ap.add_argument("--robots", type=int, default=1,
                    help="episodes run at once, each robot with its own connection, session and "
                         "simulator (the server batches their Acts); the episodes and their seeds "
                         "are the same whatever the count")
    return ap


def main(argv: Optional[list[str]] = None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be at least 1")
    if args.replan < 1:
        ap.error("--replan must be at least 1")
    if args.rtc and args.delay < 0:
        ap.error("--delay must be >= 0")
    if args.max_steps is not None and args.max_steps < 1:
        ap.error("--max-steps must be at least 1")
    if args.baseline and args.protocol != "grpc":
        ap.error("--baseline needs the gRPC API's per-request overrides (--protocol grpc)")
    if args.video:
        try:
            video.check(args.video)
        except video.VideoError as e:
            ap.error(f"--video: {e}")

    if args.robots < 1:
        ap.error("--robots must be at least 1")
    if args.robots > 1 and args.video:
        ap.error("--video records one robot's episodes: run it with --robots 1")

    def make_policy() -> Any:
        if args.protocol == "grpc":
            return GrpcPolicy(args.host, args.port, args.api_key, args.sampler)
        return OpenpiPolicy(args.host, args.port, args.api_key)

    policies = [make_policy() for _ in range(args.robots)]
    policy = policies[0]
    episodes: list[dict] = []
    frames: list = []
    max_steps: list[int] = []
    control_hz: list[float] = []
    t0 = time.time()
    lock = threading.Lock()

    def robot(r: int) -> None:
        # Robot r runs episodes r, r + robots, ... one after another, in a simulator of its
        # own made on its own thread (the renderer's GL context belongs to the thread that
        # made it).
        task = make_task(args)
        try:
            mapping = policies[r].cameras(list(task.cameras))
            max_steps.append(task.max_steps)
            control_hz.append(task.control_hz)
            for k in range(r, args.episodes, args.robots):
                record = frames if (args.video and k < args.video_episodes) else None
                e = run_episode(task, policies[r], args.first_seed + k, args, mapping, record)
                with lock:
                    episodes.append(e)
                    if not args.quiet:
                        done, n = sum(x["success"] for x in episodes), len(episodes)
                        print(f"episode {n}/{args.episodes} seed {e['seed']}: "
                              f"{'success' if e['success'] else 'failure'} in {e['steps']} steps "
                              f"({done}/{n}, {time.time() - t0:.0f} s)", flush=True)
        finally:
            task.close()

    try:
        if args.robots == 1:
            robot(0)
        else:
            with concurrent.futures.ThreadPoolExecutor(args.robots) as pool:
                for f in [pool.submit(robot, r) for r in range(args.robots)]:
                    f.result()
    finally:
        # The run is over: its connections go before the encoder starts.
        for p in policies:
            p.close()
    episodes.sort(key=lambda e: e["seed"])
    summary = summarise(episodes, args)
    summary["server"] = policy.describe
    summary["max_steps"] = max_steps[0] if max_steps else None
    summary["wall_s"] = time.time() - t0
    summary["robots"] = args.robots
    print(report(summary), flush=True)
    if args.json:
        args.json.write_text(json.dumps({"summary": summary, "episodes": episodes}, indent=1))
    if args.video and frames:
        try:
            video.write(args.video, frames, control_hz[0])
        except video.VideoError as e:
            kept = f"; the results are complete, above and in {args.json}" if args.json else \
                "; the results above are complete"
            print(f"error: --video {args.video}: {e}{kept}", file=sys.stderr)
            return 1
        print(f"wrote {args.video} ({len(frames)} frames)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
