#!/usr/bin/env bash
# Creates (or refreshes) the project's virtual environment in .venv.
#   bash scripts/setup_env.sh        runtime dependencies
#   bash scripts/setup_env.sh test   plus the test extras (pytest, hypothesis, healpy, ruff)
# Python 3.12 comes from pyenv through .python-version in the repo root.
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-}"
if [ ! -x .venv/bin/python ]; then
  python -m venv .venv
  .venv/bin/python -m pip install -q --upgrade pip
fi
if [ "$extras" = "test" ]; then
  .venv/bin/python -m pip install -q -e ".[test]"
else
  .venv/bin/python -m pip install -q -e .
fi
.venv/bin/python -c "import sys, jax; print('python', sys.version.split()[0], '| jax', jax.__version__)"
