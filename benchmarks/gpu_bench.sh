#!/usr/bin/env bash
# One command, about 5 minutes on one NVIDIA GPU, against the JAX (CUDA) the machine already
# has. Runs benchmarks/bench.py on the paper config (N = 2048, nside 8, C = 128, L = 6,
# DINOv2 ViT-S/14 at 224, batch 64) and prints the tables; JSON and markdown land in $OUT_DIR.
#
#   bash benchmarks/gpu_bench.sh                      # OUT_DIR defaults to ./bench_gpu
#   WHEELS=gpu_wheels bash benchmarks/gpu_bench.sh    # offline image: install the wheel folder
#   PYTHON=.venv/bin/python OUT_DIR=/tmp/b bash benchmarks/gpu_bench.sh
#   BENCH_REHEARSAL=1 WHEELS=gpu_wheels PYTHON=... bash benchmarks/gpu_bench.sh   # CPU dry run
#
# WHEELS: a folder made by benchmarks/gpu_wheels.sh on a machine with PyPI. Its wheels (grain,
# ml-collections, ..., sphere-jax) are installed with no index and no dependencies into
# $WHEELS/site, which goes on PYTHONPATH: the image's own jax, jaxlib, CUDA plugin, flax, optax
# and orbax stay the ones used (the folder holds none of them). BENCH_REHEARSAL=1 runs every
# stage 1 only, with bench.py --quick (tiny shapes, 2 steps), on any backend: it checks the
# install path on a CPU machine first (~5 min on 2 cores, mostly compiling).
#
# Stages (each under its own time limit, so one slow stage cannot eat the others):
#   1. matmul peak, train step (compile s, steps/s, FLOPs, memory), inference instances/s,
#      per-component breakdown, at batch 64                                      (<= 200 s)
#   2. the bf16 compute switch: train step and inference at batch 64             (<= 100 s)
#   3. encoder memory per attention kind at nside 8/16/32, and chunked train steps
#      at nside 16 and 32, batch 16                                              (<= 120 s)
#   4. the device image augmentation, ms per batch of 64 crops                   (<= 60 s)
set -uo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python}
OUT_DIR=${OUT_DIR:-bench_gpu}
WHEELS=${WHEELS:-}
REHEARSAL=${BENCH_REHEARSAL:-0}
mkdir -p "$OUT_DIR"

if [ -n "$WHEELS" ]; then
  site="$(cd "$WHEELS" && pwd)/site"
  rm -rf "$site"
  echo "== installing $WHEELS into $site (no index, no dependencies)"
  "$PYTHON" -m pip install -q --no-index --no-deps --find-links "$WHEELS" --target "$site" \
    -r "$WHEELS/requirements.txt" || exit 1
  export PYTHONPATH="$site${PYTHONPATH:+:$PYTHONPATH}"
  # Anything still missing or outside sphere-jax's ranges; OpenCV and matplotlib are left out
  # on purpose (benchmarks/gpu_wheels.sh: the benchmark imports neither).
  "$PYTHON" -m pip check 2>&1 | grep -v "opencv-python-headless\|matplotlib" || true
fi
"$PYTHON" - "$REHEARSAL" <<'EOF' || exit 1
import sys

import flax
import jax
import optax

import sphere_jax

d = jax.devices()[0]
print("device:", d.device_kind, d.platform, "| devices:", jax.device_count())
print("jax", jax.__version__, "| flax", flax.__version__, "| optax", optax.__version__)
print("sphere_jax from", sphere_jax.__path__[0])
assert d.platform == "gpu" or sys.argv[1] == "1", "no GPU visible to JAX (CPU: BENCH_REHEARSAL=1)"
EOF
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv 2>/dev/null || true
# The paper config (DINOv2 keeps random weights for timing); CONFIG=FILE[:ARG] picks another.
CONFIG=${CONFIG:-configs/real275.py}
quick=() scale=1
if [ "$REHEARSAL" = 1 ]; then quick=(--quick) scale=3; fi  # a CPU compiles slower

run() {  # run LIMIT_S NAME ARGS...
  local limit=$(($1 * scale)) name=$2
  shift 2
  echo "== $name"
  timeout "$limit" "$PYTHON" benchmarks/bench.py --config="$CONFIG" "${quick[@]}" "$@" \
    --out="$OUT_DIR/$name" 2>&1 | grep -v '^\[' \
    || echo "!! $name: failed or ran past ${limit}s"
}

# Dense beside segment-op grouping on the GPU too (the CPU keeps dense: docs/performance.md).
run 240 paper_b64 --batch=64 --steps=20 --what=matmul,train,infer,components --variants=old,segment
if [ "$REHEARSAL" != 1 ]; then  # stage 1 already went through every import and install step
  run 100 paper_b64_bf16 --batch=64 --steps=20 --what=matmul,train,infer --variants=old \
    --config.model.dtype=bfloat16
  run 120 attention_b16 --batch=16 --steps=5 --what=attention --attention_nsides=8,16,32 \
    --variants=old
fi

# The image augmentation inside the step (`augment.image_ops = device`): the jitted colour jitter + rgb_add_noise of
# a batch of 64 crops at the config's size (224 for the paper), ms per batch. Untested on a GPU.
echo "== device augmentation"
timeout $((60 * scale)) "$PYTHON" benchmarks/bench_pipeline.py --config="$CONFIG" --what=augment \
  --fake_batch --augment_batch=64 --repeats=20 2>&1 | grep -v '^\[' \
  | tee "$OUT_DIR/device_augmentation.txt" || echo "!! device augmentation: failed"

echo "== tables"
for f in "$OUT_DIR"/*/bench.md; do echo "-- $f"; cat "$f"; done
