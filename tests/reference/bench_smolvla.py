#!/usr/bin/env python3
"""Side-by-side speed: LeRobot 0.6.1's PyTorch SmolVLA against `vla-serve bench`, in one
run, on the same seeded weights at smolvla_base's dimensions (SmolVLM2-500M's SigLIP at
512 px over three cameras, 16 of SmolLM2-360M's layers, the 0.75-wide expert, chunk 50),
on the CPU in f32 with 2 threads each.

Setup (Python >= 3.12; PyPI's torch wheel, CPU):

    python3.12 -m venv .venv-lerobot
    .venv-lerobot/bin/pip install "lerobot[smolvla]==0.6.1"
    .venv-lerobot/bin/python tests/reference/make_smolvla_fixtures.py --dims base --out DIR
    cargo build --release --bin vla-serve
    .venv-lerobot/bin/python tests/reference/bench_smolvla.py --model DIR [--rounds 3]

Both sides load the one LeRobot directory: LeRobot through its own loaders
(smolvla_offline.load_saved, the VLM's config and tokenizer from a local directory, no
hub), cast to float32; vla-serve with `bench --model DIR`. The weights are the fixture's
seeded ones, rounded to bfloat16 and stored so; both run them in f32.

The same work on both sides: three 512 x 512 frames (no resize on either side), the bench's
own prompt tokenized by the directory's tokenizer.json as vla-serve does (the task with
"\\n" appended) and given to LeRobot as exactly those tokens, all valid (LeRobot's own
preprocessor would pad them to tokenizer_max_length, 48; vla-serve runs the valid ones
only), a 32-wide padded state, 50 x 32 noise. The token count is checked against the
rows of the prefix matmul reference in vla-serve's report.

LeRobot is timed per stage inside its own `VLAFlowMatching.sample_actions` by wrapping its
methods: vision is `embed_image` (SigLIP and the connector, all cameras), prefix is
`embed_prefix` less vision plus the prefix forward (the first `vlm_with_expert.forward`),
expert is every `denoise_step`; total is the whole call. vla-serve's figures are its
bench's own (ViT, prefix LLM, action; total from the frame's preparation on). Medians over
`--runs` calls after `--warmup`. The machine may be shared: the script runs `--rounds`
interleaved rounds (LeRobot, then the vla-serve runs) and takes each speed-up within its
round, reporting the median and every round's figure. The action error of vla-serve's
accelerated rows is against its own 10-step baseline on the same frame and noise (its
bench's `action_rel_l2`); LeRobot's 10 steps is the reference of its own side.

Without a fitted two-step adaptor (`--adaptor`) vla-serve's two-step rows run the plain
two-step sampler; the output says which.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import statistics
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import smolvla_offline as so  # noqa: E402  (sets the hub offline before transformers loads)

import torch  # noqa: E402
from tokenizers import Tokenizer  # noqa: E402

import bench_lerobot as pi0_bench  # noqa: E402  (this file has its own bench_lerobot())
from bench_lerobot import StageClock, matmul_gflops, run_vla_serve, speedup_rows  # noqa: E402
from make_smolvla_fixtures import CORPUS  # noqa: E402

THREADS = 2
# `vla-serve bench`'s default prompt (src/bench/mod.rs); SmolVLA's preprocessing appends "\n".
PROMPT = "pick up the red block and place it in the bowl"

# (label, bench row, refresh period, rho) of the vla-serve runs compared: pi0's, less
# layer-mode ViT reuse without prefix reuse, plus layer mode at rho 0.2 (what SmolVLA's
# 1,024-token cameras make worth measuring).
VLA_ROWS = [r for r in pi0_bench.VLA_ROWS if r[1] != "both-layer"] + [
    ("vla-serve, 2-step + ViT + prefix reuse (layer), refresh 4, rho 0.2", "both-layer-llm", 4, 0.2),
]
PAPER = VLA_ROWS[1][0]

# The targets against LeRobot's 10 steps in the same run.
TARGET_BASELINE = 1.6
TARGET_PAPER = 2.5


def bench_lerobot(runs: int, warmup: int, model, inputs, noise) -> dict:
    """Per-stage medians (ms) of LeRobot's `sample_actions` at its configured steps."""
    vlm = model.vlm_with_expert
    clock = StageClock()
    clock.wrap(vlm, "embed_image", "vision")
    clock.wrap(model, "embed_prefix", "embed_prefix")
    # The first forward of a call is the prefix's; the later ones are the expert steps'.
    clock.wrap(vlm, "forward", "prefix_forward", first_only=True)
    clock.wrap(model, "denoise_step", "expert")
    steps = 0
    inner = model.denoise_step

    def counted(*a, **kw):
        nonlocal steps
        steps += 1
        return inner(*a, **kw)

    model.denoise_step = counted
    rows = []
    for i in range(warmup + runs):
        clock.t, steps = {}, 0
        start = time.perf_counter()
        with torch.no_grad():
            model.sample_actions(*inputs, noise=noise)
        total = time.perf_counter() - start
        assert steps == model.config.num_steps, f"{steps} denoise steps, expected {model.config.num_steps}"
        if i >= warmup:
            vision = clock.t["vision"]
            prefix = clock.t["embed_prefix"] - vision + clock.t["prefix_forward"]
            rows.append({"vit": vision, "llm": prefix, "action": clock.t["expert"], "total": total})
    for obj, name in [(vlm, "embed_image"), (model, "embed_prefix"), (vlm, "forward"), (model, "denoise_step")]:
        delattr(obj, name)
    return {k: statistics.median(r[k] for r in rows) * 1e3 for k in rows[0]}


def cpu_facts() -> tuple[str, str]:
    """The CPU's model name and the vector extensions it reports."""
    name, flags = "unknown CPU", set()
    try:
        for line in open("/proc/cpuinfo"):
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                name = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
    except OSError:
        pass
    isa = [f for f in ["sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512_bf16", "amx_tile"] if f in flags]
    return name, " ".join(isa) or "none reported"


def rss_now_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="the LeRobot SmolVLA directory (make_smolvla_fixtures.py --dims base)")
    pi0_bench.add_run_arguments(p)
    args = p.parse_args()
    # What run_vla_serve reads besides: both sides on the CPU in f32.
    args.device, args.dtype = "cpu", "float32"
    model_dir = pathlib.Path(args.model)

    torch.set_num_threads(THREADS)
    # vla-serve's kernels and gemm run on rayon's pool, which takes this.
    os.environ["RAYON_NUM_THREADS"] = str(THREADS)
    torch.manual_seed(0)
    rss_imports = rss_now_mib()

    dims = so.BASE
    with tempfile.TemporaryDirectory() as tmp:
        vlm_dir = so.write_vlm_dir(pathlib.Path(tmp) / "vlm", dims, CORPUS)
        policy, _, _ = so.load_saved(model_dir, vlm_dir)
    policy = policy.to(torch.float32).eval()
    model = policy.model
    cfg = policy.config
    assert cfg.num_steps == 10, f"the directory's num_steps is {cfg.num_steps}"
    params = sum(p.numel() for p in policy.parameters())
    vision_cfg = model.vlm_with_expert.get_vlm_model().vision_model.config
    assert vision_cfg.image_size == dims.image_size and vision_cfg.hidden_size == dims.vision_width, \
        "the directory is not at smolvla_base's dimensions"
    cameras = list(cfg.image_features)
    rss_loaded = rss_now_mib()

    # The prompt exactly as vla-serve tokenizes it: the directory's tokenizer.json, the task
    # with "\n" appended, no special tokens added (the tokenizer has no post-processor).
    ids = Tokenizer.from_file(str(model_dir / "tokenizer.json")).encode(PROMPT + "\n").ids
    assert len(ids) <= cfg.tokenizer_max_length
    size = dims.image_size
    images = [torch.rand(1, 3, size, size) * 2 - 1 for _ in cameras]
    masks = [torch.ones(1, dtype=torch.bool) for _ in cameras]
    tokens = torch.tensor([ids], dtype=torch.long)
    token_mask = torch.ones(1, len(ids), dtype=torch.bool)
    state = torch.zeros(1, cfg.max_state_dim)
    state[0, : cfg.robot_state_feature.shape[0]] = torch.randn(cfg.robot_state_feature.shape[0])
    inputs = (images, masks, tokens, token_mask, state)
    noise = torch.randn(1, cfg.chunk_size, cfg.max_action_dim)
    image_tokens = len(cameras) * (size // dims.patch_size) ** 2 // dims.scale_factor**2

    runs = {}
    for _, row, refresh, rho in VLA_ROWS:
        runs.setdefault((refresh, rho), []).append(row)
    rounds = []
    for i in range(args.rounds):
        started = time.time()
        lerobot = bench_lerobot(args.runs, args.warmup, model, inputs, noise)
        lerobot["rel_l2"] = 0.0
        print(f"round {i + 1}: LeRobot 10 steps {lerobot['total']:.0f} ms ({time.time() - started:.0f} s)", file=sys.stderr)
        reports, rss = {}, {}
        for (refresh, rho), rows in runs.items():
            started = time.time()
            key = f"{refresh}/{rho}"
            reports[key], rss[key] = run_vla_serve(args, ",".join(dict.fromkeys(rows)), refresh, rho, model=str(model_dir))
            print(f"round {i + 1}: vla-serve refresh {refresh} rho {rho} ({time.time() - started:.0f} s)", file=sys.stderr)
        rounds.append({"lerobot": lerobot, "vla": reports, "vla_rss_mib": rss})
    torch_rss = rss_now_mib()
    each_rss = [x for rnd in rounds for x in rnd["vla_rss_mib"].values()]
    rust_rss = max(each_rss)

    report0 = rounds[0]["vla"]["2/0.4"]
    machine = report0["machine"]
    refs = {m["shape"]: m for m in report0["matmul"]}
    assert machine["threads"] == THREADS, f"vla-serve ran {machine['threads']} threads"
    assert machine["dtype"] == "f32" and machine["device"] == "cpu", machine
    # The same prompt on both sides: vla-serve measures its prefix matmul reference over its
    # image and prompt tokens (the state token apart). It counts an image's tokens as its
    # ViT patches, before the connector's pixel shuffle, or as the prefix's image tokens.
    patches = len(cameras) * (size // dims.patch_size) ** 2
    prefix_m = refs["llm_mlp"]["m"]
    assert prefix_m - len(ids) in (image_tokens, patches), \
        f"vla-serve's prefix reference has {prefix_m} rows: not {image_tokens} or {patches} image tokens + {len(ids)} prompt tokens"
    true_prefix = (image_tokens + len(ids), refs["llm_mlp"]["k"], refs["llm_mlp"]["n"])
    # torch's matmul at the shapes vla-serve measured, in the same run (and at the prefix's
    # own shape where vla-serve measured another).
    gflops = {k: matmul_gflops(r["m"], r["k"], r["n"]) for k, r in refs.items()}
    prefix_gflops = gflops["llm_mlp"] if prefix_m == true_prefix[0] else matmul_gflops(*true_prefix)

    def ours(rnd: dict, name: str, refresh: int, rho: float) -> dict:
        r = next(x for x in rnd["vla"][f"{refresh}/{rho}"]["rows"] if x["name"] == name)
        return {"vit": r["vit_ms"], "llm": r["llm_ms"], "action": r["action_ms"], "total": r["cycle_ms"],
                "rel_l2": r["action_rel_l2"]}

    table = [("LeRobot PyTorch SmolVLA, 10 steps", lambda rnd: rnd["lerobot"])]
    table += [(label, lambda rnd, n=name, f=refresh, r=rho: ours(rnd, n, f, r)) for label, name, refresh, rho in VLA_ROWS]

    cpu, flags = cpu_facts()
    adaptor = "fitted" if report0["adaptor_fitted"] else "none fitted: the two-step rows run the plain two-step sampler"
    print(f"smolvla_base dims ({model_dir.name}), the same seeded weights (bf16-rounded), {params / 1e6:.1f} M parameters "
          f"in LeRobot's model; f32 on both sides; torch {torch.__version__}, {THREADS} threads each; "
          f"{len(cameras)} cameras at {size} px, prompt {PROMPT!r} + newline = {len(ids)} tokens on both sides "
          f"(prefix {image_tokens} image + {len(ids)} + 1 state tokens), chunk {cfg.chunk_size}; "
          f"{args.rounds} interleaved rounds of {args.runs} calls per row after {args.warmup} of warm-up")
    print(f"CPU: {cpu} ({flags}); vla-serve: {machine['cpu']}, kernels {machine['kernels_isa']} "
          f"(detected {machine['detected_isa']}), gemm {machine['gemm_kernel']}; two-step adaptor: {adaptor}\n")
    print("| run | vision ms | prefix ms | expert ms | total ms | vs LeRobot 10 steps (median of rounds; each round) | action rel L2 to own 10 steps |")
    print("|---|---|---|---|---|---|---|")
    summary = speedup_rows(table, rounds, "lerobot")
    print("\nvla-serve's rows with reuse report the mean Act over the refresh cycle (per-kind medians weighted by "
          "their share); its total counts the frames' preparation too, LeRobot's is `sample_actions` alone.")
    print(f"peak RSS: LeRobot process {torch_rss:.0f} MiB ({rss_imports:.0f} after its imports, {rss_loaded:.0f} "
          f"after loading and the f32 cast), vla-serve bench {rust_rss:.0f} MiB (the highest of its "
          f"{len(each_rss)} processes; the lowest {min(each_rss):.0f})")
    print("matmul GFLOP/s at the model's shapes (m x k x n), torch / vla-serve: " + "; ".join(
        f"{k} {r['m']}x{r['k']}x{r['n']} {gflops[k]:.0f} / {r['gflops']:.0f}" for k, r in refs.items()))
    if prefix_m != true_prefix[0]:
        print(f"  vla-serve's llm_mlp reference counts {patches // len(cameras)} tokens an image (its ViT patches), "
              f"the prefix has {image_tokens // len(cameras)} after the pixel shuffle: torch at the prefix's own "
              f"{true_prefix[0]}x{true_prefix[1]}x{true_prefix[2]}: {prefix_gflops:.0f} GFLOP/s")
    # Each stage's FLOPs as vla-serve counts them (its GFLOP/s times its time), over each
    # side's own time, as a share of each side's own matmul reference.
    base = next(x for x in report0["rows"] if x["name"] == "baseline")
    torch0 = rounds[0]["lerobot"]
    parts = []
    for stage, key, ref in [("vision", "vit", "vit_mlp"), ("prefix", "llm", "llm_mlp"), ("expert", "action", "expert_mlp")]:
        gflop = base[f"{key}_gflops"] * base[f"{key}_ms"] / 1e3
        ours_g, torch_g = base[f"{key}_gflops"], gflop / (torch0[key] / 1e3)
        torch_ref = prefix_gflops if ref == "llm_mlp" else gflops[ref]
        parts.append(f"{stage} {gflop:.1f} GFLOP: vla-serve {ours_g:.0f} GFLOP/s ({100 * ours_g / refs[ref]['gflops']:.0f} % "
                     f"of its reference), LeRobot {torch_g:.0f} ({100 * torch_g / torch_ref:.0f} % of torch's)")
    print("10-step stages (round 1): " + "; ".join(parts))

    speedup = {s["run"]: s["speedup"] for s in summary}
    b, paper = speedup[VLA_ROWS[0][0]], speedup[PAPER]
    verdict = lambda ok: "met" if ok else "NOT met"  # noqa: E731
    print(f"\ntargets: vla-serve 10 steps {b:.2f}x (>= {TARGET_BASELINE}x: {verdict(b >= TARGET_BASELINE)}); "
          f"the paper's configuration {paper:.2f}x (>= {TARGET_PAPER}x: {verdict(paper >= TARGET_PAPER)}); "
          f"peak memory {rust_rss:.0f} MiB against LeRobot's {torch_rss:.0f} ({verdict(rust_rss < torch_rss)})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": summary, "rounds": rounds, "torch_rss_mib": torch_rss, "vla_serve_rss_mib": rust_rss,
                       "torch_matmul_gflops": gflops, "torch_prefix_matmul_gflops": prefix_gflops,
                       "vla_serve_matmul": report0["matmul"], "machine": machine,
                       "prompt_tokens": len(ids), "image_tokens": image_tokens}, f, indent=2)


if __name__ == "__main__":
    main()
