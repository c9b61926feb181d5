#!/usr/bin/env python3
"""Side-by-side speed: LeRobot's PyTorch pi0 against `vla-serve bench`, in one run, on
the `small` preset's dimensions (CPU, f32, 2 threads each), or with `--preset pi0-random` at
the real pi0's, and with `--device cuda` on a GPU, where a CUDA build of vla-serve runs
too (`cargo build --release --features cuda`) and both sides default to bf16 (`--dtype`).

Setup (Python >= 3.12; PyPI's torch wheel, CPU is used):

    python3.12 -m venv .venv-lerobot
    .venv-lerobot/bin/pip install "lerobot[pi]==0.6.1"
    cargo build --release
    target/release/vla-serve calibrate --model small --out adaptor.safetensors   # optional
    .venv-lerobot/bin/python tests/reference/bench_lerobot.py --vla-serve target/release/vla-serve \
        [--adaptor adaptor.safetensors] [--rounds 3]

LeRobot builds pi0 at the real pi0 sizes only, so for `small` this script shrinks it
(src/model/config.rs) by replacing `get_gemma_config` and the SigLIP and vocabulary sizes
its model constructor hard-codes. Both run the same weights: `vla-serve export` writes the
preset's seeded ones under pi0's tensor names, and LeRobot's model loads them. Timing is per stage inside LeRobot's own `sample_actions` (the ViT, the prefix
forward, the 10- or 2-step expert loop), medians over `--runs` calls after warm-up.
The machine may be shared: the script runs `--rounds` interleaved rounds (LeRobot, then
the vla-serve runs) and takes each speed-up within its round, reporting the median and
every round's figure. Both sides start from the same noise, so the action error of the
2-step runs is against their own side's 10 steps.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import tempfile
import time

import torch
from safetensors.torch import load_file

from lerobot.policies.pi0 import modeling_pi0
from lerobot.policies.pi0.configuration_pi0 import PI0Config

# The `small` preset (src/model/config.rs).
VISION = dict(hidden_size=384, num_hidden_layers=9, intermediate_size=1536, num_attention_heads=6, patch_size=14)
VLM = modeling_pi0.GemmaConfig(width=512, depth=6, mlp_dim=4096, num_heads=4, num_kv_heads=1, head_dim=128)
EXPERT = modeling_pi0.GemmaConfig(width=256, depth=6, mlp_dim=1024, num_heads=4, num_kv_heads=1, head_dim=128)
VOCAB = 1024
CAMERAS = 2
# The bench's default prompt fills pi0's 48-token limit (byte-level tokens, BOS and "\n").
MAX_TOKENS = 48


def shrink_lerobot() -> None:
    modeling_pi0.get_gemma_config = lambda variant: {"gemma_2b": VLM, "gemma_300m": EXPERT}[variant]
    inner = modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma.__init__

    def init(self, config):
        for k, v in VISION.items():
            setattr(config.vision_config, k, v)
        config.vision_config.projection_dim = VLM.width
        config.text_config.vocab_size = VOCAB
        config._vocab_size = VOCAB  # noqa: SLF001
        config.image_token_index = VOCAB
        inner(self, config)

    modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma.__init__ = init


def sync(device: str) -> None:
    """Waits for the GPU's queued work, so a clock read after it measures that work."""
    if device == "cuda":
        torch.cuda.synchronize()


class StageClock:
    """Accumulates the wall time of wrapped methods during one call."""

    def __init__(self, device: str = "cpu") -> None:
        self.t: dict[str, float] = {}
        self.device = device

    def wrap(self, obj, name: str, label: str, first_only: bool = False) -> None:
        inner = getattr(obj, name)

        def timed(*a, **kw):
            if first_only and label in self.t:
                return inner(*a, **kw)
            sync(self.device)
            start = time.perf_counter()
            out = inner(*a, **kw)
            sync(self.device)
            self.t[label] = self.t.get(label, 0.0) + time.perf_counter() - start
            return out

        setattr(obj, name, timed)


def peak_rss_mib(pid: int) -> float:
    """VmHWM of a running process (0 once it is gone). The child's own figure: getrusage's
    children maximum would include the memory it inherited from this process at fork."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def bench_lerobot(runs: int, warmup: int, steps: int, model, inputs, noise, device: str = "cpu") -> tuple[dict, torch.Tensor]:
    clock = StageClock(device)
    clock.wrap(model.paligemma_with_expert, "embed_image", "vit")
    clock.wrap(model, "embed_prefix", "embed_prefix")
    # The first forward of a call is the prefix; the later ones are expert steps.
    clock.wrap(model.paligemma_with_expert, "forward", "prefix_llm", first_only=True)
    rows = []
    actions = None
    for i in range(warmup + runs):
        clock.t = {}
        sync(device)
        start = time.perf_counter()
        with torch.inference_mode():
            actions = model.sample_actions(*inputs, noise=noise, num_steps=steps)
        sync(device)
        total = time.perf_counter() - start
        if i >= warmup:
            vit = clock.t["vit"]
            llm = clock.t["prefix_llm"]
            prefix = clock.t["embed_prefix"] + llm
            rows.append({"vit": vit, "llm": llm, "prefix": prefix, "action": total - prefix, "total": total})
    # Restore the wrapped methods for the next call.
    for obj, name in [(model.paligemma_with_expert, "embed_image"), (model, "embed_prefix"), (model.paligemma_with_expert, "forward")]:
        delattr(obj, name)
    return {k: statistics.median(r[k] for r in rows) * 1e3 for k in rows[0]}, actions


def matmul_gflops(m: int, k: int, n: int, reps: int = 20, device: str = "cpu", dtype: torch.dtype = torch.float32) -> float:
    """torch's dense matmul throughput at one shape (median of `reps`)."""
    a, b = torch.randn(m, k, device=device, dtype=dtype), torch.randn(k, n, device=device, dtype=dtype)
    for _ in range(3):
        a @ b
    times = []
    for _ in range(reps):
        sync(device)
        start = time.perf_counter()
        a @ b
        sync(device)
        times.append(time.perf_counter() - start)
    return 2 * m * k * n / statistics.median(times) / 1e9


def run_vla_serve(args, rows: str, refresh: int, rho: float, model: str | None = None) -> tuple[dict, float]:
    """One `vla-serve bench` process: its JSON report and its peak RSS (MiB). `model` is
    what `--model` gets (a preset or a model directory; default `args.preset`)."""
    with tempfile.NamedTemporaryFile(suffix=".json") as f:
        cmd = [args.vla_serve, "bench", "--model", model or args.preset, "--acts", str(args.runs), "--warmup", str(args.warmup),
               "--refresh-every", str(refresh), "--rho", str(rho), "--json", f.name, "--rows", rows,
               "--dtype", VLA_DTYPE[args.dtype], "--device", "cuda" if args.device == "cuda" else "cpu"]
        if args.adaptor:
            cmd += ["--adaptor", args.adaptor]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL)
        rss = 0.0
        while proc.poll() is None:
            rss = max(rss, peak_rss_mib(proc.pid))
            time.sleep(0.05)
        assert proc.returncode == 0, "vla-serve bench failed"
        return json.load(open(f.name)), rss


# LeRobot's dtype names and vla-serve's.
VLA_DTYPE = {"float32": "f32", "bfloat16": "bf16"}

# (label, bench row, refresh period, rho) of the vla-serve runs compared.
VLA_ROWS = [
    ("vla-serve, 10 steps, no reuse", "baseline", 2, 0.4),
    ("vla-serve, 2-step + ViT reuse (attention; the paper's)", "both-attention", 2, 0.4),
    ("vla-serve, 2-step + ViT reuse (layer)", "both-layer", 2, 0.4),
    ("vla-serve, 2-step + ViT + prefix reuse (attention)", "both-attention-llm", 2, 0.4),
    ("vla-serve, 2-step + ViT + prefix reuse (layer)", "both-layer-llm", 2, 0.4),
    ("vla-serve, 2-step + ViT + prefix reuse (attention), refresh 4", "both-attention-llm", 4, 0.4),
    ("vla-serve, 2-step + ViT + prefix reuse (layer), refresh 4", "both-layer-llm", 4, 0.4),
    ("vla-serve, 2-step + ViT + prefix reuse (attention), refresh 4, rho 0.3", "both-attention-llm", 4, 0.3),
    ("vla-serve, 2-step + ViT + prefix reuse (layer), refresh 4, rho 0.3", "both-layer-llm", 4, 0.3),
]


def speedup_rows(table, rounds: list[dict], baseline: str) -> list[dict]:
    """Prints one markdown row per (name, get) of `table`: each stage's median over the
    rounds and the speed-up against `rounds[i][baseline]` taken within each round (their
    median, then every round's); returns the rows as dicts."""
    summary = []
    for name, get in table:
        per_round = [get(rnd) for rnd in rounds]
        ratios = [rnd[baseline]["total"] / r["total"] for rnd, r in zip(rounds, per_round)]
        med = {k: statistics.median(r[k] for r in per_round) for k in ["vit", "llm", "action", "total", "rel_l2"]}
        ratio = statistics.median(ratios)
        each = " / ".join(f"{x:.2f}" for x in ratios)
        print(f"| {name} | {med['vit']:.0f} | {med['llm']:.0f} | {med['action']:.0f} | {med['total']:.0f} | "
              f"{ratio:.2f}x ({each}) | {med['rel_l2']:.4f} |")
        summary.append({"run": name, **med, "speedup": ratio, "speedups": ratios})
    return summary


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    """The options every side-by-side script shares: the binary, the calls per row, the
    interleaved rounds, the adaptor and the JSON report."""
    p.add_argument("--vla-serve", default="target/release/vla-serve")
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--rounds", type=int, default=3,
                   help="interleaved rounds of LeRobot then vla-serve; ratios are taken within a round")
    p.add_argument("--adaptor", default=None, help="fitted two-step adaptor for vla-serve (vla-serve calibrate)")
    p.add_argument("--json", default=None)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_arguments(p)
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"],
                   help="where LeRobot runs (vla-serve takes the GPU when its binary is a CUDA build)")
    p.add_argument("--dtype", default=None, choices=list(VLA_DTYPE),
                   help="both sides' weights and matmuls (LeRobot's PI0Config.dtype); default float32 on the CPU, bfloat16 on a GPU")
    p.add_argument("--preset", default="small", choices=["small", "pi0-random"],
                   help="small: LeRobot shrunk to vla-serve's small preset; pi0-random: the real pi0's dimensions (seeded weights)")
    args = p.parse_args()
    if args.dtype is None:
        args.dtype = "bfloat16" if args.device == "cuda" else "float32"
    torch_dtype = {"float32": torch.float32, "bfloat16": torch.bfloat16}[args.dtype]

    if args.device == "cpu":
        torch.set_num_threads(2)
    torch.manual_seed(0)
    vision, vlm, expert, vocab = dict(VISION), VLM, EXPERT, VOCAB
    if args.preset == "small":
        shrink_lerobot()
    else:
        # LeRobot's own pi0 sizes, which vla-serve's `pi0-random` preset shares.
        vision = dict(hidden_size=1152, num_hidden_layers=27, intermediate_size=4304, num_attention_heads=16, patch_size=14)
        vlm, expert = modeling_pi0.get_gemma_config("gemma_2b"), modeling_pi0.get_gemma_config("gemma_300m")
        vocab = 257152
    cfg = PI0Config(dtype=args.dtype, chunk_size=50, n_action_steps=50, tokenizer_max_length=MAX_TOKENS)
    model = modeling_pi0.PI0Pytorch(cfg).eval()
    with tempfile.TemporaryDirectory() as d:
        subprocess.run([args.vla_serve, "export", "--model", args.preset, "--out", d], check=True, stdout=subprocess.DEVNULL)
        missing, unexpected = model.load_state_dict(load_file(f"{d}/model.safetensors"), strict=False)
    assert not unexpected, f"tensors LeRobot does not know: {unexpected}"
    assert all("lm_head" in k for k in missing), f"weights missing: {missing}"
    model = model.to(args.device)
    params = sum(p.numel() for p in model.parameters())
    embed = model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight
    assert embed.shape == (vocab, vlm.width), f"LeRobot's model is not at {args.preset}'s sizes: embeddings {tuple(embed.shape)}"

    dev = args.device
    images = [torch.rand(1, 3, 224, 224, device=dev) * 2 - 1 for _ in range(CAMERAS)]
    masks = [torch.ones(1, dtype=torch.bool, device=dev) for _ in range(CAMERAS)]
    tokens = torch.randint(0, vocab, (1, MAX_TOKENS), device=dev)
    token_mask = torch.ones(1, MAX_TOKENS, dtype=torch.bool, device=dev)
    state = torch.randn(1, cfg.max_state_dim, device=dev)
    inputs = (images, masks, tokens, token_mask, state)
    noise = torch.randn(1, cfg.chunk_size, cfg.max_action_dim, device=dev)

    # The ViT MLP (2 images x 256 tokens), LLM gate/up (prefix of 560 tokens) and expert
    # gate/up (50 action tokens) shapes: the ones vla-serve's reference measures.
    gflops = {
        "vit_mlp": matmul_gflops(512, vision["hidden_size"], vision["intermediate_size"], device=dev, dtype=torch_dtype),
        "llm_mlp": matmul_gflops(560, vlm.width, 2 * vlm.mlp_dim, device=dev, dtype=torch_dtype),
        "expert_mlp": matmul_gflops(50, expert.width, 2 * expert.mlp_dim, device=dev, dtype=torch_dtype),
    }

    rounds = []
    rust_rss = 0.0
    # One vla-serve process per (refresh, rho), each with its own baseline row.
    runs = {}
    for _, row, refresh, rho in VLA_ROWS:
        runs.setdefault((refresh, rho), []).append(row)
    for _ in range(args.rounds):
        torch_10, a10 = bench_lerobot(args.runs, args.warmup, 10, model, inputs, noise, dev)
        torch_2, a2 = bench_lerobot(args.runs, args.warmup, 2, model, inputs, noise, dev)
        torch_2["rel_l2"] = float((a2 - a10).norm() / a10.norm())
        torch_10["rel_l2"] = 0.0
        reports = {}
        for (refresh, rho), rows in runs.items():
            reports[f"{refresh}/{rho}"], rss = run_vla_serve(args, ",".join(dict.fromkeys(rows)), refresh, rho)
            rust_rss = max(rust_rss, rss)
        rounds.append({"torch_10": torch_10, "torch_2": torch_2, "vla": reports})
    torch_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if dev == "cuda":
        print(f"torch peak GPU memory {torch.cuda.max_memory_allocated() / 2**20:.0f} MiB")

    def ours(rnd: dict, name: str, refresh: int, rho: float) -> dict:
        r = next(x for x in rnd["vla"][f"{refresh}/{rho}"]["rows"] if x["name"] == name)
        return {"vit": r["vit_ms"], "llm": r["llm_ms"], "action": r["action_ms"], "total": r["cycle_ms"],
                "rel_l2": r["action_rel_l2"]}

    table = [("LeRobot PyTorch, 10 steps", lambda rnd: rnd["torch_10"]),
             ("LeRobot PyTorch, 2 steps", lambda rnd: rnd["torch_2"])]
    table += [(label, lambda rnd, n=name, f=refresh, r=rho: ours(rnd, n, f, r)) for label, name, refresh, rho in VLA_ROWS]
    report0 = rounds[0]["vla"]["2/0.4"]
    machine = report0["machine"]
    where = torch.cuda.get_device_name(0) if dev == "cuda" else "CPU, 2 threads"
    print(f"{args.preset} dims, the same seeded weights, {params / 1e6:.1f} M parameters in LeRobot's model (its unused lm_heads included); "
          f"{args.dtype} on both sides; torch {torch.__version__} on {where}; {args.rounds} interleaved rounds of {args.runs} calls per row after {args.warmup} of warm-up")
    print(f"CPU: {machine['cpu']}; vla-serve kernels {machine['kernels_isa']}, gemm {machine['gemm_kernel']}; "
          f"two-step adaptor {'fitted' if report0['adaptor_fitted'] else 'none (plain two-step)'}\n")
    print("| run | ViT ms | prefix LLM ms | action ms | total ms | vs PyTorch 10 steps (median of rounds; each round) | action rel L2 to 10 steps |")
    print("|---|---|---|---|---|---|---|")
    summary = speedup_rows(table, rounds, "torch_10")
    print("\nvla-serve rows with prefix reuse or refresh 4 report the mean Act over the refresh cycle (per-kind medians weighted by their share).")
    print(f"peak RSS: PyTorch process {torch_rss:.0f} MiB, vla-serve bench {rust_rss:.0f} MiB")
    refs = {m["shape"]: m["gflops"] for m in report0["matmul"]}
    print("matmul GFLOP/s at the model's shapes, torch / vla-serve: " + "; ".join(
        f"{k} {gflops[k]:.0f} / {refs.get(k, 0):.0f}" for k in gflops))
    base = next(x for x in report0["rows"] if x["name"] == "baseline")
    print(f"vla-serve baseline stages (round 1): ViT {base['vit_gflops']:.0f} GFLOP/s ({100 * base['vit_gflops'] / refs['vit_mlp']:.0f} % of its reference), "
          f"LLM {base['llm_gflops']:.0f} ({100 * base['llm_gflops'] / refs['llm_mlp']:.0f} %), "
          f"action {base['action_gflops']:.0f} ({100 * base['action_gflops'] / refs['expert_mlp']:.0f} %)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": summary, "rounds": rounds, "torch_rss_mib": torch_rss, "vla_serve_rss_mib": rust_rss,
                       "torch_matmul_gflops": gflops, "vla_serve_matmul": report0["matmul"], "machine": machine}, f, indent=2)


if __name__ == "__main__":
    main()
