#!/usr/bin/env bash
# Runs the test suite against the LOWEST versions pyproject.toml declares (jax 0.11.2, ...),
# in a fresh venv beside the default one, so each lower bound is a tested one. Not part of CI
# (it doubles the time: ~2 min to install, then the suite).
#   bash scripts/test_lower_bounds.sh                  README's test command: pytest -n 2 tests
#   bash scripts/test_lower_bounds.sh -q tests/test_healpix.py   other pytest arguments
# The venv lands in $LOWER_VENV (default .venv-lower, gitignored) and is rebuilt every run.
# uv's `--resolution lowest-direct` picks, for every dependency the project names (runtime
# and test), the lowest release its range allows; their own dependencies resolve as usual.
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${LOWER_VENV:-.venv-lower}"
if [ "$#" -eq 0 ]; then set -- -n 2 tests; fi
rm -rf "$venv"
python -m venv "$venv"
"$venv/bin/python" -m pip install -q --upgrade pip uv
"$venv/bin/uv" pip install -q --python "$venv/bin/python" --resolution lowest-direct -e ".[test]"
echo "== lowest declared versions installed in $venv:"
"$venv/bin/python" - <<'EOF'
import re
import tomllib
from importlib import metadata

project = tomllib.load(open("pyproject.toml", "rb"))["project"]
for req in project["dependencies"] + project["optional-dependencies"]["test"]:
  name, low = re.match(r"([A-Za-z0-9_.\-]+)(?:\[[^\]]*\])?\s*>=\s*([^,;\s]+)", req).groups()
  print(f"  {name}=={metadata.version(name)}  (declared >= {low})")
EOF
"$venv/bin/python" -m pip check
"$venv/bin/python" -m pytest "$@"
if [ "$*" = "-n 2 tests" ]; then "$venv/bin/ruff" check .; fi
