#!/usr/bin/env bash
# The GPU benchmark in one command, on a machine with an NVIDIA GPU and its driver:
#   tests/reference/bench_gpu.sh            (or VLA_SERVE_BIN=path/to/cuda/vla-serve ...)
# Builds the CUDA binary (unless VLA_SERVE_BIN names one; with nvcc on PATH as usual,
# without it from PyPI's wheels as .ci/check-cuda does), runs `vla-serve bench` on the
# GPU at the `small`, `pi0-random` and `pi05-random` dimensions (seeded weights) in bf16 (DTYPE=f32 or
# f16 to compare), then, when Python
# with a CUDA torch and lerobot[pi]==0.6.1 is importable ($PYTHON, default python3),
# LeRobot's PyTorch pi0 against vla-serve on the same GPU and the same weights
# (tests/reference/bench_lerobot.py --device cuda --preset pi0-random), which prints one table
# with per-stage ms and the ratios. Everything lands in $OUT (default bench-gpu/).
set -euo pipefail
cd "$(dirname "$0")/../.."

if ! gpu=$(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null); then
    echo "no NVIDIA GPU here (nvidia-smi failed): this benchmark needs one" >&2
    exit 1
fi
echo "GPU: $gpu"
bin=${VLA_SERVE_BIN:-}
if [ -z "$bin" ]; then
    if command -v nvcc >/dev/null; then
        cargo build --release --features cuda
        bin=target/release/vla-serve
    else
        # No CUDA toolkit here: the build from PyPI's NVIDIA wheels that CI makes, run
        # with the wheels' libraries and this machine's driver.
        ./.ci/check-cuda
        bin=target/cuda/release/vla-serve
        cu="$(.venv-cuda/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/nvidia/cu13"
        export LD_LIBRARY_PATH="$cu/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
    fi
fi
out=${OUT:-bench-gpu}
acts=${ACTS:-20}
dtype=${DTYPE:-bf16}
mkdir -p "$out"

for model in small pi0-random pi05-random; do
    echo "== vla-serve bench --model $model --dtype $dtype"
    "$bin" bench --model "$model" --device cuda --dtype "$dtype" --acts "$acts" \
        --json "$out/$model.json" |
        tee "$out/$model.md"
done

py=${PYTHON:-python3}
if "$py" -c 'import torch, lerobot; assert torch.cuda.is_available()' 2>/dev/null; then
    echo "== LeRobot PyTorch pi0 against vla-serve, same GPU and weights"
    # LeRobot has float32 and bfloat16 only.
    torch_dtype=bfloat16
    [ "$dtype" = f32 ] && torch_dtype=float32
    "$py" tests/reference/bench_lerobot.py --vla-serve "$bin" --device cuda --preset pi0-random \
        --dtype "$torch_dtype" --rounds "${ROUNDS:-3}" --json "$out/lerobot-pi0-random.json" | tee "$out/lerobot-pi0-random.md"
else
    echo "no CUDA torch with lerobot in $py: skipped the PyTorch comparison" \
        "(pip install \"lerobot[pi]==0.6.1\" with a CUDA torch)" >&2
fi
echo "results in $out/"
