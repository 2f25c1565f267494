#!/usr/bin/env bash
# Creates (or refreshes) the project's virtual environment in .venv from the lock files, so
# every run installs one exact, tested set of versions (pyproject.toml declares the ranges).
#   bash scripts/setup_env.sh        runtime dependencies (requirements.lock)
#   bash scripts/setup_env.sh test   plus the test tools (requirements-test.lock)
#   bash scripts/setup_env.sh lock   re-resolves both lock files from pyproject.toml, keeping
#                                    each locked version that still fits (delete a lock file
#                                    to take the newest versions instead); review the diff
# Python 3.12 comes from pyenv through .python-version in the repo root.
set -euo pipefail
cd "$(dirname "$0")/.."
mode="${1:-}"
case "$mode" in
  "" | test | lock) ;;
  *) echo "usage: bash scripts/setup_env.sh [test|lock]" >&2; exit 2 ;;
esac
if [ ! -x .venv/bin/python ]; then
  python -m venv .venv
  .venv/bin/python -m pip install -q --upgrade pip
fi

write_lock() {  # write_lock FILE SPEC: resolve SPEC (e.g. '.[test]') and pin the result in FILE
  local file=$1 spec=$2 report
  report=$(mktemp)
  local constraint=()
  if [ -f "$file" ]; then constraint=(-c "$file"); fi
  .venv/bin/python -m pip install -q --dry-run --ignore-installed --report "$report" \
    "${constraint[@]}" "$spec"
  .venv/bin/python - "$report" "$file" "$spec" <<'EOF'
import json
import sys

report, path, spec = sys.argv[1:]
pins = sorted(
  (item["metadata"]["name"], item["metadata"]["version"])
  for item in json.load(open(report))["install"]
  if item["metadata"]["name"] != "sphere-jax"
)
header = (
  "# The exact, resolved set that scripts/setup_env.sh installs (Python 3.12, Linux x86_64)\n"
  f"# for pip install '{spec}'. pyproject.toml declares the compatible ranges; this file pins\n"
  "# one tested point in them. Regenerate with: bash scripts/setup_env.sh lock\n"
)
with open(path, "w") as f:
  f.write(header + "".join(f"{name}=={version}\n" for name, version in pins))
print(f"{path}: {len(pins)} packages")
EOF
  rm -f "$report"
}

if [ "$mode" = "lock" ]; then
  write_lock requirements.lock .
  write_lock requirements-test.lock ".[test]"
  exit 0
fi
lock=requirements.lock
if [ "$mode" = "test" ]; then lock=requirements-test.lock; fi
.venv/bin/python -m pip install -q -r "$lock"
# The package itself: its dependencies are all in the lock, so pip resolves nothing here.
.venv/bin/python -m pip install -q --no-deps -e .
.venv/bin/python -m pip check
.venv/bin/python -c "import sys, jax; print('python', sys.version.split()[0], '| jax', jax.__version__)"
