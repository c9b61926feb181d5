#!/usr/bin/env python3
"""Side by side: LeRobot 0.6.1's own async-inference stack against vla-serve, both
driven by LeRobot's unmodified `RobotClient` (lerobot.async_inference.robot_client)
with the robot double of tests/lerobot_client/robot_double.py, over the
`transport.AsyncInference` gRPC service.

    .venv-lerobot/bin/python tests/reference/bench_lerobot_async.py \
        [--vla-serve target/release/vla-serve] [--model-dir DIR] [--actions 150] \
        [--clients 1,2] [--json out.json]

Servers, each serving the same policy directory:

- LeRobot's `policy_server` (tests/lerobot_client/policy_server_launcher.py: LeRobot's
  server unmodified, with the load-time patches that let it load this repo's small
  models offline), `--torch-threads` intra-op threads (default 2);
- vla-serve, one row per entry of VLA_ROWS below (label, extra `serve` arguments), each
  started as `BIN serve --model MODEL --http-addr 127.0.0.1:0 --grpc-addr 127.0.0.1:0
  EXTRA...`; the client connects to the address of its "gRPC listening on ADDR" line.
  Only with `--vla-serve`. MODEL is `--model-dir` when given, else the `small` preset
  itself (the same seeded weights the export holds, as bench_lerobot.py compares them),
  with `--lerobot-rename` mapping the robot's `top` / `wrist` cameras onto the preset's
  `base_0_rgb` / `left_wrist_0_rgb`.

The policy directory: `--model-dir`, or by default the `small` preset's seeded weights
(`vla-serve export --model small`, as bench_lerobot.py does it) saved as a LeRobot pi0
directory by LeRobot's own `save_pretrained`, with LeRobot built at `small`'s sizes by
bench_lerobot.py's `shrink_lerobot`, the fixtures' seeded normaliser statistics
(make_fixtures.py's `dataset_stats`: state 6, action 7), cameras `top` and `wrist` at
224 x 224, and the fixtures' tokenizer.json. `export` runs from `--vla-serve`, else
target/release/vla-serve; or give `--export-from DIR` (an existing `vla-serve export
--model small` directory). (vla-serve does not load that directory itself: its
config.json does not say the ViT's head count, and small's 6 heads of 64 are not
SigLIP's 72-wide heads, which the loader assumes.) `--model-dir models/demo` is a
directory both servers load.

For every server and every client count (fresh server each time, one warm-up client
first): the clients run at once, each until its robot executed `--actions` actions.
Reported per row: chunk latency (a chunk's receive time minus its observation's
timestamp, which LeRobot's protocol carries in the first TimedAction) median and p95
over all clients' chunks, executed actions per second (per client, mean; and summed),
chunks received, chunks that answered another client's observation (LeRobot's server
keeps one observation queue for all clients), and errors logged by the clients.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests" / "lerobot_client"))
sys.path.insert(0, str(REPO / "tests" / "reference"))

import harness  # noqa: E402  (imports LeRobot's robot_client)
import lerobot_offline  # noqa: E402
import robot_double  # noqa: E402
import servers  # noqa: E402

FIXTURE_TOKENIZER = REPO / "tests" / "fixtures" / "lerobot" / "tokenizer.json"
DEFAULT_BIN = REPO / "target" / "release" / "vla-serve"  # runs `export` when --vla-serve is not given

# (label, extra `vla-serve serve` arguments): one row each, for each client count.
VLA_ROWS: list[tuple[str, list[str]]] = [
    ("vla-serve, accelerations on (default flags)", []),
    ("vla-serve, accelerations off", ["--sampler", "euler-10", "--no-reuse"]),
]


def cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def export_small_as_lerobot(out: Path, *, vla_serve: str | None, export_from: str | None) -> Path:
    """The `small` preset's seeded weights as a LeRobot pi0 directory (see the module doc)."""
    import torch
    from safetensors.torch import load_file

    import bench_lerobot
    import make_fixtures
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.pi0 import modeling_pi0
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from lerobot.policies.pi0.processor_pi0 import make_pi0_pre_post_processors

    lerobot_offline.set_offline_env()
    lerobot_offline.use_local_tokenizer(FIXTURE_TOKENIZER)
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(export_from) if export_from else Path(tmp)
        if not export_from:
            if not vla_serve:
                raise SystemExit("the default model needs --vla-serve (for `export`) or --export-from DIR; or give --model-dir")
            subprocess.run([vla_serve, "export", "--model", "small", "--out", str(src)], check=True,
                           stdout=subprocess.DEVNULL)
        exported = json.loads((src / "config.json").read_text())
        assert exported["vision"]["width"] == bench_lerobot.VISION["hidden_size"], "not the small preset"
        weights = load_file(str(src / "model.safetensors"))

    bench_lerobot.shrink_lerobot()
    size = exported["vision"]["image_size"]
    cfg = PI0Config(
        dtype="float32", chunk_size=exported["action_horizon"], n_action_steps=exported["action_horizon"],
        max_state_dim=exported["state_dim"], max_action_dim=exported["action_dim"],
        tokenizer_max_length=exported["max_prompt_tokens"], image_resolution=(size, size),
        input_features={
            **{k: PolicyFeature(FeatureType.VISUAL, (3, size, size)) for k in make_fixtures.CAMERAS},
            "observation.state": PolicyFeature(FeatureType.STATE, (make_fixtures.STATE_DIM,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (make_fixtures.ACTION_DIM,))},
    )
    policy = modeling_pi0.PI0Policy(cfg)
    # LeRobot's expert LM head is never used but saved at 257152 rows; keep it small, as
    # make_fixtures.py does.
    pwe = policy.model.paligemma_with_expert
    pwe.gemma_expert.lm_head = torch.nn.Linear(bench_lerobot.EXPERT.width, bench_lerobot.VOCAB, bias=False)
    missing, unexpected = policy.model.load_state_dict(weights, strict=False)
    assert not unexpected, f"tensors LeRobot does not know: {unexpected}"
    assert all("lm_head" in k for k in missing), f"weights missing: {missing}"
    policy.eval()
    pre, post = make_pi0_pre_post_processors(cfg, make_fixtures.dataset_stats(4))
    out.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    shutil.copy(FIXTURE_TOKENIZER, out / "tokenizer.json")
    return out


def run_row(name: str, make_server, n_clients: int, args, model_dir: Path) -> dict:
    cams = tuple(int(x) for x in args.camera.split("x"))
    configs = [robot_double.config_for_policy(model_dir, camera_hw=cams, image_seed=i, action_gain=args.gain)
               for i in range(n_clients)]
    common = dict(policy_type=args.policy_type, pretrained_name_or_path=str(model_dir),
                  actions_per_chunk=args.actions_per_chunk, fps=args.fps,
                  chunk_size_threshold=args.chunk_size_threshold, task=args.task, timeout_s=args.timeout_s)
    t0 = time.time()
    with make_server() as srv:
        start_s = time.time() - t0
        if args.warmup_actions:
            warm = harness.run_client(srv.address, robot_double.config_for_policy(model_dir, camera_hw=cams),
                                      label="warmup", max_actions=args.warmup_actions, **common)
            if not warm.start_ok:
                why = (warm.errors or ["no error logged"])[0].replace("\n", " ")
                raise RuntimeError(f"the warm-up client could not start: {why}\nserver log:\n{srv.log_tail()}")
        results = harness.run_clients(srv.address, configs, labels=[f"c{i}" for i in range(n_clients)],
                                      max_actions=args.actions, **common)
    lat = [x for r in results for x in r.latencies_ms()]
    aps = [r.actions_per_second for r in results if r.actions_per_second]
    row = {
        "server": name,
        "clients": n_clients,
        "server_start_s": start_s,
        "chunk_latency_ms_median": harness.percentile(lat, 50),
        "chunk_latency_ms_p95": harness.percentile(lat, 95),
        "actions_per_second_per_client": statistics.mean(aps) if aps else None,
        "actions_per_second_total": sum(aps) if aps else None,
        "actions_executed": [r.actions_executed for r in results],
        "chunks": sum(len(r.chunks) for r in results),
        "foreign_chunks": sum(r.summary()["foreign_chunks"] for r in results),
        "errors": sum(len(r.errors) for r in results),
        "timed_out": any(r.timed_out for r in results),
        "clients_detail": [r.to_dict(with_records=args.json_records) for r in results],
    }
    return row


def fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--vla-serve", default=None, help="vla-serve binary: adds its rows (VLA_ROWS)")
    p.add_argument("--model-dir", default=None, help="LeRobot pi0 / pi0.5 directory both serve (default: small, exported)")
    p.add_argument("--export-from", default=None, help="an existing `vla-serve export --model small` directory")
    p.add_argument("--keep-export", default=None,
                   help="write the exported LeRobot directory here and keep it (reuse it later with --model-dir)")
    p.add_argument("--policy-type", default=None, help="pi0 / pi05 (default: the directory's config.json type)")
    p.add_argument("--actions", type=int, default=150, help="executed actions per client")
    p.add_argument("--warmup-actions", type=int, default=10, help="one client first, not measured (0: none)")
    p.add_argument("--clients", default="1,2")
    p.add_argument("--fps", type=int, default=30)
    p.add_argument("--actions-per-chunk", type=int, default=None, help="default: the policy's chunk_size")
    p.add_argument("--chunk-size-threshold", type=float, default=0.5)
    p.add_argument("--camera", default="240x320", help="the double's camera HxW (the servers resize)")
    p.add_argument("--gain", type=float, default=1.0, help="the double's state += gain * action")
    p.add_argument("--task", default="pick up the cube")
    p.add_argument("--timeout-s", type=float, default=600.0, help="per client run")
    p.add_argument("--obs-queue-timeout", type=float, default=1.0, help="LeRobot's server: GetActions' wait")
    p.add_argument("--torch-threads", type=int, default=2, help="LeRobot's server: torch intra-op threads")
    p.add_argument("--skip-lerobot", action="store_true")
    p.add_argument("--nice", type=int, default=0, help="run the servers under nice -n N")
    p.add_argument("--json", default=None)
    p.add_argument("--json-records", action="store_true", help="every chunk / RPC / action in the JSON")
    args = p.parse_args()
    counts = [int(x) for x in args.clients.split(",")]

    keep = None
    if args.model_dir:
        model_dir = Path(args.model_dir).resolve()
    else:
        keep = Path(args.keep_export or tempfile.mkdtemp(prefix="small-lerobot-")).resolve()
        t = time.time()
        exporter = args.vla_serve or (str(DEFAULT_BIN) if DEFAULT_BIN.exists() else None)
        model_dir = export_small_as_lerobot(keep, vla_serve=exporter, export_from=args.export_from)
        print(f"exported small as a LeRobot directory: {model_dir} ({time.time() - t:.0f} s)", file=sys.stderr)
    cfg = json.loads((model_dir / "config.json").read_text())
    args.policy_type = args.policy_type or cfg["type"]
    if args.model_dir:
        vla_model, vla_common = model_dir, []
    else:
        import make_fixtures

        slots = ["observation.images.base_0_rgb", "observation.images.left_wrist_0_rgb"]
        renames = [f"{robot}={slot}" for robot, slot in zip(make_fixtures.CAMERAS, slots)]
        vla_model, vla_common = "small", ["--lerobot-rename", ",".join(renames)]

    rows = []
    todo = []
    if not args.skip_lerobot:
        todo.append((f"LeRobot policy_server (torch {args.torch_threads} threads)",
                     lambda: servers.LeRobotServer(obs_queue_timeout=args.obs_queue_timeout,
                                                   torch_threads=args.torch_threads, nice=args.nice)))
    if args.vla_serve:
        for label, extra in VLA_ROWS:
            todo.append((label, lambda extra=extra: servers.VlaServeServer(
                args.vla_serve, vla_model, [*vla_common, *extra], nice=args.nice)))
    for name, make in todo:
        for n in counts:
            print(f"running: {name}, {n} client(s)", file=sys.stderr, flush=True)
            try:
                rows.append(run_row(name, make, n, args, model_dir))
            except Exception as e:  # noqa: BLE001  (one server failing does not hide the others' rows)
                print(f"  failed: {e}", file=sys.stderr)
                rows.append({"server": name, "clients": n, "failed": str(e)})

    feats = cfg["input_features"]
    cams = [k for k, v in feats.items() if v["type"] == "VISUAL"]
    print(f"\nLeRobot {importlib.metadata.version('lerobot')} RobotClient (unmodified) + robot double; "
          f"policy {model_dir} ({cfg['type']}, chunk {cfg['chunk_size']}, {len(cams)} cameras at "
          f"{feats[cams[0]]['shape'][1:]} fed {args.camera}); {args.actions} executed actions per client at "
          f"{args.fps} fps, chunk_size_threshold {args.chunk_size_threshold}, actions_per_chunk "
          f"{args.actions_per_chunk or cfg['chunk_size']}")
    print(f"CPU: {cpu_name()} ({os.cpu_count()} logical cores), load average {os.getloadavg()[0]:.2f} at the end\n")
    print("| server | clients | chunk latency median ms | chunk latency p95 ms | executed actions/s per client | "
          "total actions/s | chunks | chunks for another client | client errors |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "failed" in r:
            print(f"| {r['server']} | {r['clients']} | failed: {r['failed'].splitlines()[0][:160]} | | | | | | |")
            continue
        print(f"| {r['server']} | {r['clients']} | {fmt(r['chunk_latency_ms_median'], '.0f')} | "
              f"{fmt(r['chunk_latency_ms_p95'], '.0f')} | {fmt(r['actions_per_second_per_client'], '.1f')} | "
              f"{fmt(r['actions_per_second_total'], '.1f')} | {r['chunks']} | {r['foreign_chunks']} | "
              f"{r['errors']}{' (timed out)' if r['timed_out'] else ''} |")
    print("\nChunk latency: receive time minus the observation's timestamp (the first TimedAction's), "
          "so it includes the wait in the server's queue. Actions/s: (executed - 1) / (last - first execution time); "
          f"at most {args.fps} (the client executes one action per control tick).")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"cpu": cpu_name(), "cores": os.cpu_count(), "model_dir": str(model_dir),
                       "vla_model": str(vla_model), "vla_common_args": vla_common,
                       "args": vars(args), "vla_rows": VLA_ROWS, "rows": rows}, f, indent=2, default=str)
    if keep is not None and not args.keep_export:
        shutil.rmtree(keep, ignore_errors=True)


if __name__ == "__main__":
    main()
