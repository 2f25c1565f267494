#!/usr/bin/env bash
# One command, about 5 minutes on one NVIDIA GPU with JAX (CUDA) already installed; installs
# nothing. Runs benchmarks/bench.py on the paper config (N = 2048, nside 8, C = 128, L = 6,
# DINOv2 ViT-S/14 at 224, batch 64) and prints the tables; JSON and markdown land in $OUT_DIR.
#
#   bash benchmarks/gpu_bench.sh                 # OUT_DIR defaults to ./bench_gpu
#   PYTHON=.venv/bin/python OUT_DIR=/tmp/b bash benchmarks/gpu_bench.sh
#
# Stages (each under its own time limit, so one slow stage cannot eat the others):
#   1. matmul peak, train step (compile s, steps/s, FLOPs, memory), inference instances/s,
#      per-component breakdown, at batch 64                                      (<= 200 s)
#   2. the bf16 compute switch: train step and inference at batch 64             (<= 100 s)
#   3. encoder memory per attention kind at nside 8/16/32, and chunked train steps
#      at nside 16 and 32, batch 16                                              (<= 120 s)
set -uo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python}
OUT_DIR=${OUT_DIR:-bench_gpu}
mkdir -p "$OUT_DIR"
"$PYTHON" -c "import jax; d = jax.devices()[0]; print('device:', d.device_kind, d.platform); \
assert d.platform == 'gpu', 'no GPU visible to JAX'" || exit 1
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv 2>/dev/null || true

run() {  # run LIMIT_S NAME ARGS...
  local limit=$1 name=$2
  shift 2
  echo "== $name"
  timeout "$limit" "$PYTHON" benchmarks/bench.py --config paper "$@" \
    --json "$OUT_DIR/$name.json" --markdown "$OUT_DIR/$name.md" 2>&1 | grep -v '^\[' \
    || echo "!! $name: failed or ran past ${limit}s"
}

run 200 paper_b64 --batch 64 --steps 20 --what matmul,train,infer,components
run 100 paper_b64_bf16 --batch 64 --steps 20 --what matmul,train,infer --dtype bfloat16
run 120 attention_b16 --batch 16 --steps 5 --what attention --attention-nsides 8,16,32

echo "== tables"
for f in "$OUT_DIR"/*.md; do echo "-- $f"; cat "$f"; done
