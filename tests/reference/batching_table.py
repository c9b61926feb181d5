"""The cross-session batching table (and plot) from bench_batching.sh's reports.

    python tests/reference/batching_table.py OUT_DIR

Reads OUT_DIR/MODEL-SETTING-N.json (vla-load's JSON reports) and prints a Markdown table:
per model and session count, chunks per second in all and client p50 / p95 latency with
batching off and on, the ratio of the two, the mean batch size the server reported, and
each setting's speed-up over its own one-session figure. With matplotlib importable it
also draws OUT_DIR/batching.svg (chunks per second against sessions, one line per model
and setting)."""

from __future__ import annotations

import json
import pathlib
import re
import sys
from collections import defaultdict


def load(out: pathlib.Path) -> dict:
    runs: dict = defaultdict(dict)
    for f in sorted(out.glob("*.json")):
        m = re.fullmatch(r"(.+)-(on|off)-(\d+)", f.stem)
        if not m:
            continue
        r = json.loads(f.read_text())
        model, setting, n = m.group(1), m.group(2), int(m.group(3))
        runs[model][(setting, n)] = {
            "fps": r["total_fps"],
            "p50": r["latency_ms"]["p50"],
            "p95": r["latency_ms"]["p95"],
            "batch": r.get("mean_batch_size", 1.0),
            "ok": r["ok"],
            "errors": sum(r["errors"].values()),
        }
    return runs


def table(runs: dict) -> str:
    lines = []
    for model, r in runs.items():
        lines.append(f"\n**{model}**\n")
        lines.append(
            "| sessions | off: chunks/s | off: p50 / p95 ms | on: chunks/s | on: p50 / p95 ms "
            "| on / off | mean batch | off vs 1 session | on vs 1 session | errors off / on |"
        )
        lines.append("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
        sessions = sorted({n for (_, n) in r})
        base = {s: r.get((s, sessions[0]), {}).get("fps") for s in ("off", "on")}
        for n in sessions:
            off, on = r.get(("off", n)), r.get(("on", n))
            if not off or not on:
                continue
            lines.append(
                f"| {n} | {off['fps']:.0f} | {off['p50']:.1f} / {off['p95']:.1f} | {on['fps']:.0f} | "
                f"{on['p50']:.1f} / {on['p95']:.1f} | {on['fps'] / off['fps']:.2f}x | {on['batch']:.2f} | "
                f"{off['fps'] / base['off']:.2f}x | {on['fps'] / base['on']:.2f}x | {off['errors']} / {on['errors']} |"
            )
    return "\n".join(lines)


def plot(runs: dict, path: pathlib.Path) -> bool:
    try:
        import matplotlib

        matplotlib.use("svg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, axes = plt.subplots(1, len(runs), figsize=(5 * len(runs), 3.6), squeeze=False)
    for ax, (model, r) in zip(axes[0], runs.items()):
        for setting, style in (("off", "o--"), ("on", "s-")):
            pts = sorted((n, v["fps"]) for (s, n), v in r.items() if s == setting)
            if pts:
                ax.plot(*zip(*pts), style, label=f"batching {setting}")
        ax.set_xscale("log", base=2)
        ax.set_xlabel("sessions (closed loop)")
        ax.set_ylabel("chunks per second, all sessions")
        ax.set_title(model)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, metadata={"Date": None})
    return True


def main() -> None:
    out = pathlib.Path(sys.argv[1])
    runs = load(out)
    if not runs:
        raise SystemExit(f"no MODEL-SETTING-N.json reports in {out}")
    print(table(runs))
    if plot(runs, out / "batching.svg"):
        print(f"\n(plot: {out / 'batching.svg'})")


if __name__ == "__main__":
    main()
