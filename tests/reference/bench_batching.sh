#!/usr/bin/env bash
# Cross-session batching measured: `vla-load` closed loop (gRPC Act) with 1, 2, 4, 8 and
# 16 sessions against `vla-serve serve`, batching off (--max-batch 1) and on, on each
# model, one server per (model, setting), each run $DURATION s. One command, on a CPU or
# (DEVICE=cuda, with VLA_SERVE_BIN naming a CUDA build) a GPU:
#   tests/reference/bench_batching.sh
# Settings by environment: MODELS (default "demo small"), SESSIONS ("1 2 4 8 16"),
# DURATION (15), MAX_BATCH (8: the "on" setting's --max-batch), BATCH_WAIT_MS (0),
# DEVICE (cpu), OUT (bench-batching/). Each run's vla-load report lands in
# $OUT/MODEL-SETTING-N.json (and .md); $OUT/summary.md is the table of them all, written
# by tests/reference/batching_table.py, which also draws $OUT/batching.svg when
# matplotlib is importable.
set -euo pipefail
cd "$(dirname "$0")/../.."

bin=${VLA_SERVE_BIN:-target/release/vla-serve}
load=${VLA_LOAD_BIN:-target/release/vla-load}
if [ ! -x "$bin" ] || [ ! -x "$load" ]; then
    cargo build --release
fi
out=${OUT:-bench-batching}
models=${MODELS:-demo small}
sessions=${SESSIONS:-1 2 4 8 16}
duration=${DURATION:-15}
max_batch=${MAX_BATCH:-8}
wait_ms=${BATCH_WAIT_MS:-0}
device=${DEVICE:-cpu}
port=${PORT:-50161}
mkdir -p "$out"
echo "cpu: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | xargs) ($(nproc) cores)" | tee "$out/machine.txt"

server=
stop() {
    if [ -n "$server" ]; then
        kill "$server" 2>/dev/null || true
        wait "$server" 2>/dev/null || true
        server=
    fi
}
trap stop EXIT

for model in $models; do
    for setting in off on; do
        batch=1
        [ "$setting" = on ] && batch=$max_batch
        "$bin" serve --model "$model" --device "$device" --grpc-addr "127.0.0.1:$port" \
            --http-addr "127.0.0.1:$((port + 1))" --max-batch "$batch" --batch-wait-ms "$wait_ms" \
            >"$out/server-$model-$setting.log" 2>&1 &
        server=$!
        for _ in $(seq 1 600); do
            curl -sf "http://127.0.0.1:$((port + 1))/readyz" >/dev/null && break
            sleep 0.1
        done
        # A few seconds first, unrecorded: the model's first Acts and the previous
        # server's exit would otherwise land in the first row.
        "$load" --addr "http://127.0.0.1:$port" --sessions 2 --duration-secs 3 \
            --session-prefix "$model-$setting-warmup" >/dev/null
        for n in $sessions; do
            echo "== $model, batching $setting (--max-batch $batch), $n sessions"
            "$load" --addr "http://127.0.0.1:$port" --sessions "$n" --duration-secs "$duration" \
                --session-prefix "$model-$setting-$n" --json "$out/$model-$setting-$n.json" \
                >"$out/$model-$setting-$n.md"
            grep -E "total FPS|client latency|batch size" "$out/$model-$setting-$n.md"
        done
        stop
    done
done
py=${PYTHON:-python3}
"$py" tests/reference/batching_table.py "$out" | tee "$out/summary.md"
