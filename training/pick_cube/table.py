#!/usr/bin/env python3
"""The acceleration table on the trained demo policy: one vla-serve per row, started with
that row's serving configuration, and `python -m vla_serve.eval` over the same episode
seeds in every row (so rows are paired), with `--baseline` for each chunk's action error
to 10 steps without reuse on the same observations.

    cargo build --release
    python training/pick_cube/table.py --vla-serve target/release/vla-serve --episodes 200 \
        --json table.json [--rows a,b,c,d]

| row | serving configuration |
|---|---|
| a  | 10 Euler steps, no reuse (the baseline) |
| b  | plain two-step (the directory's adaptor ignored, at its mid time) |
| c  | two-step with the adaptor in the model directory |
| d  | c + ViT token reuse, rho 0.4, a full chunk every 2 (the paper's configuration) |
| e2, e3, e6 | d at rho 0.2, 0.3, 0.6 |
| f  | d + prefix-LLM token reuse, a full chunk every 4, served as `--llm-reuse` comes: with its drift rule (a planned reuse chunk runs in full when 80 % of a camera's tokens changed) |
| fl, fl3, fl2 | f with `--reuse-mode layer` (reused tokens keep their cached layer outputs, MLP included), at rho 0.4, 0.3, 0.2 |
| ff | f without the drift rule (`--no-drift-rule`): a full chunk every 4 and no other |
| fd | f with the drift rule at `--drift-threshold` (changed fraction; 0.8 is f) |
| dd | d with the drift rule |
| g  | d under asynchronous execution with real-time chunking, guided, 2 actions of delay |
| gu | g unguided (the jump measured, the chunk not pulled toward the old one) |
| g1, gu1 | g and gu with 1 action of delay |
| bm, dm, fm, ffm, fdm | b, d, f, ff and fd without the adaptor: plain two-step at `--mid-time` (the adaptor is fitted at its own) |
| e1 | one Euler step from noise (what warm start's one step starts from instead) |
| w1, w2 | warm start: 1 or 2 Euler steps from the session's last chunk, shifted by the actions executed since and noised to `--warm-start-time` (a chunk with nothing to continue is two-step with the adaptor), no reuse |
| wd1, wd2 | w1, w2 + ViT token reuse as in d |
| wf1, wf2 | w1, w2 + f's reuse (its drift rule's scene cuts start cold) |
| wg, wgu, wg1, wgu1 | wd1 under asynchronous execution with RTC, guided / unguided, delay 2 / 1 |

Each row prints the success rate with its Wilson 95 % interval, the Act latency (the
server's own total), the share of reuse chunks and of chunks the drift rule ran in full; the markdown table at the end says
which rows' intervals overlap row a's and gives each row's difference to row a with its
paired 95 % interval (Newcombe's, over the same episodes).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import threading

REPO = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "clients" / "python" / "src"))

from vla_serve import eval as evaluation  # noqa: E402

TWO_STEP_REUSE = ["--sampler", "two-step", "--reuse-rho", "0.4", "--refresh-every", "2"]
# The warm-start rows' start time (the eval sends each Act's `executed`, its replan count).
WARM = ["--warm-start-time", "{wt}"]
ROWS = {
    "a": ("10 steps, no reuse", ["--sampler", "euler-10", "--no-reuse", "--no-adaptor"], []),
    "b": ("plain 2-step", ["--sampler", "two-step", "--no-reuse", "--no-adaptor", "--two-step-mid-time", "{mid}"], []),
    "c": ("2-step + adaptor", ["--sampler", "two-step", "--no-reuse"], []),
    "d": ("c + ViT reuse rho 0.4, refresh 2", TWO_STEP_REUSE, []),
    "e2": ("d at rho 0.2", ["--sampler", "two-step", "--reuse-rho", "0.2", "--refresh-every", "2"], []),
    "e3": ("d at rho 0.3", ["--sampler", "two-step", "--reuse-rho", "0.3", "--refresh-every", "2"], []),
    "e6": ("d at rho 0.6", ["--sampler", "two-step", "--reuse-rho", "0.6", "--refresh-every", "2"], []),
    "f": ("d + prefix-LLM reuse, refresh 4 (its default drift rule)",
          ["--sampler", "two-step", "--reuse-rho", "0.4", "--refresh-every", "4", "--llm-reuse"], []),
    "fl": ("f with layer-mode ViT reuse (reused tokens skip the MLP too)",
           ["--sampler", "two-step", "--reuse-rho", "0.4", "--refresh-every", "4", "--llm-reuse", "--reuse-mode", "layer"], []),
    "fl3": ("fl at rho 0.3",
            ["--sampler", "two-step", "--reuse-rho", "0.3", "--refresh-every", "4", "--llm-reuse", "--reuse-mode", "layer"], []),
    "fl2": ("fl at rho 0.2",
            ["--sampler", "two-step", "--reuse-rho", "0.2", "--refresh-every", "4", "--llm-reuse", "--reuse-mode", "layer"], []),
    "ff": ("f without the drift rule",
           ["--sampler", "two-step", "--reuse-rho", "0.4", "--refresh-every", "4", "--llm-reuse", "--no-drift-rule"], []),
    "fd": ("f + drift rule, changed fraction {dt}",
           ["--sampler", "two-step", "--reuse-rho", "0.4", "--refresh-every", "4", "--llm-reuse",
            "--drift-threshold", "{dt}", "--drift-metric", "changed-fraction"], []),
    "dd": ("d + drift rule, changed fraction {dt}",
           [*TWO_STEP_REUSE, "--drift-threshold", "{dt}", "--drift-metric", "changed-fraction"], []),
    "bm": ("plain 2-step at mid time {mt}", ["--sampler", "two-step", "--no-reuse", "--no-adaptor", "--two-step-mid-time", "{mt}"], []),
    "dm": ("bm + ViT reuse rho 0.4, refresh 2", [*TWO_STEP_REUSE, "--no-adaptor", "--two-step-mid-time", "{mt}"], []),
    "fm": ("dm + prefix-LLM reuse, refresh 4 (its default drift rule)",
           ["--sampler", "two-step", "--reuse-rho", "0.4", "--refresh-every", "4", "--llm-reuse", "--no-adaptor",
            "--two-step-mid-time", "{mt}"], []),
    "ffm": ("fm without the drift rule",
            ["--sampler", "two-step", "--reuse-rho", "0.4", "--refresh-every", "4", "--llm-reuse", "--no-adaptor",
             "--two-step-mid-time", "{mt}", "--no-drift-rule"], []),
    "fdm": ("fm + drift rule, changed fraction {dt}",
            ["--sampler", "two-step", "--reuse-rho", "0.4", "--refresh-every", "4", "--llm-reuse", "--no-adaptor",
             "--two-step-mid-time", "{mt}", "--drift-threshold", "{dt}", "--drift-metric", "changed-fraction"], []),
    "g": ("d + RTC guided, delay 2", TWO_STEP_REUSE, ["--rtc", "--delay", "2"]),
    "gu": ("d + RTC unguided, delay 2", TWO_STEP_REUSE, ["--rtc", "--delay", "2", "--no-guidance"]),
    "g1": ("d + RTC guided, delay 1", TWO_STEP_REUSE, ["--rtc", "--delay", "1"]),
    "gu1": ("d + RTC unguided, delay 1", TWO_STEP_REUSE, ["--rtc", "--delay", "1", "--no-guidance"]),
    "e1": ("1 Euler step from noise, no reuse", ["--sampler", "euler-1", "--no-reuse", "--no-adaptor"], []),
    "w1": ("warm start, 1 step from τ {wt}, no reuse", ["--sampler", "warm-1", "--no-reuse", *WARM], []),
    "w2": ("warm start, 2 steps from τ {wt}, no reuse", ["--sampler", "warm-2", "--no-reuse", *WARM], []),
    "wd1": ("w1 + ViT reuse rho 0.4, refresh 2", ["--sampler", "warm-1", *TWO_STEP_REUSE[2:], *WARM], []),
    "wd2": ("w2 + ViT reuse rho 0.4, refresh 2", ["--sampler", "warm-2", *TWO_STEP_REUSE[2:], *WARM], []),
    "wf1": ("w1 + f's reuse (prefix reuse, refresh 4, its drift rule: a scene cut starts cold)",
            ["--sampler", "warm-1", "--reuse-rho", "0.4", "--refresh-every", "4", "--llm-reuse", *WARM], []),
    "wf2": ("w2 + f's reuse",
            ["--sampler", "warm-2", "--reuse-rho", "0.4", "--refresh-every", "4", "--llm-reuse", *WARM], []),
    "wg": ("wd1 + RTC guided, delay 2", ["--sampler", "warm-1", *TWO_STEP_REUSE[2:], *WARM], ["--rtc", "--delay", "2"]),
    "wgu": ("wd1 + RTC unguided, delay 2", ["--sampler", "warm-1", *TWO_STEP_REUSE[2:], *WARM],
            ["--rtc", "--delay", "2", "--no-guidance"]),
    "wg1": ("wd1 + RTC guided, delay 1", ["--sampler", "warm-1", *TWO_STEP_REUSE[2:], *WARM], ["--rtc", "--delay", "1"]),
    "wgu1": ("wd1 + RTC unguided, delay 1", ["--sampler", "warm-1", *TWO_STEP_REUSE[2:], *WARM],
             ["--rtc", "--delay", "1", "--no-guidance"]),
}


class Server:
    def __init__(self, binary: str, model: str, flags: list[str]) -> None:
        self.proc = subprocess.Popen(
            [binary, "serve", "--model", model, "--http-addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0", *flags],
            stderr=subprocess.PIPE, text=True, env={**os.environ, "NO_COLOR": "1", "RUST_LOG": "info"},
        )
        self.log: list[str] = []
        for line in self.proc.stderr:
            self.log.append(line)
            m = re.search(r"gRPC listening on (\S+)", line)
            if m:
                self.port = int(m.group(1).rsplit(":", 1)[1])
                break
        else:
            raise RuntimeError("the server did not start:\n" + "".join(self.log))
        threading.Thread(target=lambda: self.log.extend(self.proc.stderr), daemon=True).start()

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(timeout=30)


def adaptor_mid_time(model: str) -> float:
    """The two-step mid time the model directory's adaptor was fitted at (row b runs plain
    two-step there, so that b and c differ by the adaptor alone); 0.3 without one."""
    directory = REPO / "models" / model if model in ("demo", "demo-smolvla") else pathlib.Path(model)
    path = directory / "adaptor.safetensors"
    if not path.exists():
        return 0.3
    from safetensors.numpy import load_file

    mid = load_file(str(path)).get("mid_time")
    return 0.3 if mid is None else float(mid[0])


def overlaps(a: list[float], b: list[float]) -> bool:
    return a[0] <= b[1] and b[0] <= a[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vla-serve", default=str(REPO / "target" / "release" / "vla-serve"))
    ap.add_argument("--model", default="demo", help="demo, demo-smolvla or a model directory")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--rows", default=",".join(ROWS))
    ap.add_argument("--replan", type=int, default=2, help="actions executed per chunk (the eval's --replan)")
    ap.add_argument("--json", type=pathlib.Path, default=None)
    ap.add_argument("--mid-time", type=float, default=0.5,
                    help="the two-step mid time of rows bm, dm, fm, ffm, fdm (plain two-step, no adaptor)")
    ap.add_argument("--drift-threshold", type=float, default=0.8,
                    help="the drift rule's changed fraction in rows dd, fd, fdm")
    ap.add_argument("--warm-start-time", type=float, default=0.7,
                    help="the start time τ of the warm-start rows (w*)")
    args = ap.parse_args()

    results = {}
    mid = adaptor_mid_time(args.model)
    print(f"two-step mid time: {mid:g} (the adaptor's)", flush=True)
    for row in args.rows.split(","):
        label, flags, eval_flags = ROWS[row]
        subs = {"mid": f"{mid:g}", "mt": f"{args.mid_time:g}", "dt": f"{args.drift_threshold:g}",
                "wt": f"{args.warm_start_time:g}"}
        label = label.format(**subs)
        flags = [f.format(**subs) for f in flags]
        server = Server(args.vla_serve, args.model, flags)
        out = pathlib.Path(f"/tmp/vla-eval-{os.getpid()}-{row}.json")
        try:
            evaluation.main(["--port", str(server.port), "--episodes", str(args.episodes), "--first-seed",
                             str(args.first_seed), "--replan", str(args.replan), "--baseline", "--quiet", "--json", str(out),
                             *eval_flags])
        finally:
            server.stop()
        report = json.loads(out.read_text())
        results[row] = {"label": label, "flags": flags + eval_flags, **report["summary"],
                        "success_by_episode": [e["success"] for e in report["episodes"]]}
        out.unlink()
        wants_adaptor = "--no-adaptor" not in flags and "euler-10" not in flags
        if wants_adaptor and not results[row]["server"]["adaptor_fitted"]:
            sys.exit(f"row {row} needs the model directory's adaptor.safetensors (vla-serve calibrate)")
        print(f"-- row {row} ({label}) done\n", flush=True)

    a = results.get("a")
    print("| row | configuration | success | Wilson 95 % | overlaps a | points to a (paired 95 %) "
          "| Act ms (median / p95) | reuse chunks | drift refreshes | warm chunks | error to a | boundary jump |")
    print("|---|---|---:|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for row, r in results.items():
        lo, hi = r["wilson95"]
        ov = to_a = ""
        if a is not None and row != "a":
            ov = "yes" if overlaps(r["wilson95"], a["wilson95"]) else "no"
            # The same seeds in every row, so the difference is paired episode by episode.
            d, d_lo, d_hi = evaluation.paired_difference(r["success_by_episode"], a["success_by_episode"])
            r["points_to_a"] = [100 * d, 100 * d_lo, 100 * d_hi]
            to_a = f"{100 * d:+.1f} ({100 * d_lo:+.1f} to {100 * d_hi:+.1f})"
        jump = "" if r["boundary_jump_median"] is None else f"{r['boundary_jump_median']:.4f}"
        warm = "" if r.get("warm_share") is None else f"{100 * r['warm_share']:.0f} %"
        print(f"| {row} | {r['label']} | {100 * r['success_rate']:.1f} % ({r['successes']}/{r['episodes']}) "
              f"| {100 * lo:.1f}-{100 * hi:.1f} % | {ov} | {to_a} | {r['act_ms_median']:.1f} / {r['act_ms_p95']:.1f} "
              f"| {100 * r['reuse_share']:.0f} % | {100 * r['drift_share']:.0f} % | {warm} | {r['error_to_baseline_mean']:.4f} "
              f"| {jump} |")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
