#!/usr/bin/env bash
# Prepares, on a machine WITH PyPI access, the wheels that benchmarks/gpu_bench.sh installs on a
# GPU machine WITHOUT network. The GPU image is assumed to hold Python 3.12, jax + jaxlib with
# the CUDA plugin, flax, optax, orbax-checkpoint and chex (a common CUDA 13 image: jax 0.11.2);
# this folder adds the rest the benchmark imports (grain, ml-collections and their own new
# dependencies; tqdm, safetensors and flatbuffers (jax.export), which are small) and the
# sphere-jax wheel itself.
# OpenCV (57 MB) and matplotlib (~25 MB with pillow and fonttools) are left out to keep the folder
# small: the benchmark imports neither (the data pipeline and the training plots do).
#
#   bash benchmarks/gpu_wheels.sh                  # -> gpu_wheels/ (gitignored)
#   WHEEL_DIR=/tmp/w IMAGE="jax==0.11.2 jaxlib==0.11.2 flax optax orbax-checkpoint chex" \
#     bash benchmarks/gpu_wheels.sh
#
# IMAGE: what the GPU image already has, as pip requirements; it is resolved (newest releases
# allowed) and those packages are not downloaded. Versions come from requirements.lock. Wheels
# are for CPython 3.12 on manylinux x86_64 (glibc >= 2.28, grain's floor; ARCH=aarch64 for
# ARM hosts). Then copy the repository with the folder to the GPU machine and run
#   WHEELS=gpu_wheels bash benchmarks/gpu_bench.sh
set -euo pipefail
cd "$(dirname "$0")/.."
out=${WHEEL_DIR:-gpu_wheels}
PYTHON=${PYTHON:-python}  # any Python with pip >= 23; it only resolves and downloads
IMAGE=${IMAGE:-jax==0.11.2 jaxlib==0.11.2 flax optax orbax-checkpoint chex}
NEED=${NEED:-grain ml-collections tqdm safetensors flatbuffers dm-pix}
arch=${ARCH:-x86_64}
target=(--python-version 3.12 --implementation cp --only-binary=:all: --platform "manylinux2014_$arch")
for glibc in $(seq 17 35); do target+=(--platform "manylinux_2_${glibc}_$arch"); done
scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT

resolve() {  # resolve REPORT REQUIREMENTS...: what pip would install for that target
  local report=$1
  shift
  # --target: older pips refuse platform options without it; --dry-run installs nothing there.
  "$PYTHON" -m pip install -q --dry-run --ignore-installed --report "$report" "${target[@]}" \
    --target "$scratch/target" "$@"
}
echo "== resolving the image ($IMAGE) and the benchmark's needs ($NEED)"
# shellcheck disable=SC2086  # IMAGE and NEED are word lists
resolve "$scratch/image.json" $IMAGE
# shellcheck disable=SC2086
resolve "$scratch/need.json" -c requirements.lock $NEED

"$PYTHON" - "$scratch" <<'EOF' >"$scratch/missing.txt"
import json
import re
import sys

norm = lambda name: re.sub(r"[-_.]+", "-", name).lower()
load = lambda path: {
  norm(i["metadata"]["name"]): i["metadata"]["version"]
  for i in json.load(open(path))["install"]
}
image, need = load(f"{sys.argv[1]}/image.json"), load(f"{sys.argv[1]}/need.json")
for name, version in sorted(need.items()):
  if name not in image:
    print(f"{name}=={version}")
EOF
rm -rf "$out"
mkdir -p "$out"
echo "== downloading: $(tr '\n' ' ' <"$scratch/missing.txt")"
"$PYTHON" -m pip download -q --no-deps -d "$out" "${target[@]}" -r "$scratch/missing.txt"
# The package wheel, built from a copy so that setuptools' build/ stays out of the checkout.
mkdir "$scratch/src"
cp -r pyproject.toml README.md sphere_jax "$scratch/src/"
if [ -f LICENSE ]; then cp LICENSE "$scratch/src/"; fi
find "$scratch/src" -name __pycache__ -prune -exec rm -rf {} +
"$PYTHON" -m pip wheel -q --no-deps -w "$out" "$scratch/src"
{
  echo "# Installed by benchmarks/gpu_bench.sh (pip --no-index --no-deps --target)."
  cat "$scratch/missing.txt"
  echo "sphere-jax"
} >"$out/requirements.txt"
ls -l "$out"
size=$(du -sm "$out" | cut -f1)
echo "== $out: ${size} MiB"
if [ "$size" -ge 64 ]; then echo "!! $out is over 64 MiB" >&2; exit 1; fi
