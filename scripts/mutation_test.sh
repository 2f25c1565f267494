#!/usr/bin/env bash
# Mutation testing by hand (not in CI): does each module's own test file catch single-point
# changes of its code? Uses mutmut (a dev tool: `pip install mutmut==3.8.1`, kept out of the
# locks CI installs), one module at a time, with that module's tests only, at low priority.
#
#   bash scripts/mutation_test.sh                      # every module below, SAMPLE mutants each
#   bash scripts/mutation_test.sh geometry/camera.py   # one module (its tests from the table)
#   SAMPLE=0 BUDGET_S=3600 bash scripts/mutation_test.sh losses.py   # all its mutants
#
# Each module runs in its own copy of the committed tree (git archive HEAD) under $WORK, with a
# [tool.mutmut] section naming the module and its tests; SAMPLE mutants are drawn at random
# (seed 0) from all mutmut generates for it, each run under `timeout $BUDGET_S`. Results:
# $WORK/<module>.results (mutmut's "name: status" lines) and $WORK/summary.tsv
# (module, sampled, killed, survived, timeout, other). `mutmut show NAME` in $WORK/<module>/
# prints a mutant's diff. docs/testing.md ("Mutation testing") records a run and its survivors.
set -uo pipefail

REPO=$(cd "$(dirname "$0")/.." && pwd)
WORK=${WORK:-/tmp/sphere_jax_mutation}
SAMPLE=${SAMPLE:-25}
BUDGET_S=${BUDGET_S:-400}
PY=${PY:-$REPO/.venv/bin/python}
# mutmut's per-mutant timeout: this times a clean run of the covering tests (15: mutmut's
# default). JAX recompiles a mutated function from scratch, so jitted modules need more.
TIMEOUT_MULTIPLIER=${TIMEOUT_MULTIPLIER:-15}

# module (under sphere_jax/) -> its own tests
declare -A TESTS=(
  [geometry/camera.py]="tests/test_camera.py"
  [geometry/healpix.py]="tests/test_healpix.py"
  [geometry/procrustes.py]="tests/test_procrustes.py tests/test_procrustes_ransac.py tests/test_procrustes_vjp.py"
  [geometry/projection.py]="tests/test_projection.py"
  [geometry/rotations.py]="tests/test_rotations.py"
  [geometry/safe_norm.py]="tests/test_safe_norm.py"
  [geometry/grids.py]="tests/test_grids.py"
  [geometry/pointops.py]="tests/test_pointops.py"
  [losses.py]="tests/test_losses.py"
  [eval/iou.py]="tests/test_iou.py"
  [eval/matching.py]="tests/test_matching.py"
  [eval/average_precision.py]="tests/test_average_precision.py"
  [eval/result_dicts.py]="tests/test_result_dicts.py tests/test_reader_checks.py"
  [eval/nocs_metrics.py]="tests/test_nocs_metrics.py"
  [eval/manifest.py]="tests/test_manifest.py"
  [io/safe_pickle.py]="tests/test_safe_pickle.py"
)
MODULES=("$@")
if [ ${#MODULES[@]} -eq 0 ]; then
  MODULES=(geometry/camera.py geometry/safe_norm.py geometry/rotations.py geometry/procrustes.py
           geometry/projection.py geometry/healpix.py geometry/grids.py geometry/pointops.py
           losses.py eval/iou.py eval/matching.py eval/average_precision.py eval/result_dicts.py
           eval/nocs_metrics.py eval/manifest.py io/safe_pickle.py)
fi

mkdir -p "$WORK"
[ -f "$WORK/summary.tsv" ] || printf "module\tsampled\tkilled\tsurvived\ttimeout\tother\n" > "$WORK/summary.tsv"
for module in "${MODULES[@]}"; do
  tests=${TESTS[$module]:-}
  if [ -z "$tests" ]; then echo "no tests listed for $module" >&2; exit 2; fi
  name=${module//\//_}
  ws="$WORK/${name%.py}"
  rm -rf "$ws" && mkdir -p "$ws"
  git -C "$REPO" archive HEAD | tar -x -C "$ws"
  ln -s "$REPO/.venv" "$ws/.venv"
  {
    echo
    echo "[tool.mutmut]"
    echo 'source_paths = ["sphere_jax"]'
    echo "only_mutate = [\"sphere_jax/$module\"]"
    echo 'pytest_add_cli_args = ["-q", "-x", "-n", "0", "-p", "no:cacheprovider", "-p", "no:randomly"]'
    printf 'pytest_add_cli_args_test_selection = [%s]\n' "$(printf '"%s", ' $tests | sed 's/, $//')"
    echo 'process_isolation = "forkserver"'
    echo 'forkserver_warmup = "none"'
    echo 'use_git_change_detection = false'
    echo "timeout_multiplier = $TIMEOUT_MULTIPLIER"
  } >> "$ws/pyproject.toml"
  echo "== $module (tests: $tests)"
  (
    cd "$ws" || exit 1
    export JAX_PLATFORMS=cpu SPHERE_JAX_CACHE="$WORK/jax_cache"
    # 1. generate the mutants and collect which tests reach which function (the filter matches
    #    no mutant, so nothing else runs), 2. draw the sample, 3. run it.
    nice -n 10 "$PY" -m mutmut run --max-children 1 "__no_such_mutant__" > generate.log 2>&1
    "$PY" - "$SAMPLE" > sample.txt <<'EOF'
import glob, json, random, sys
keys = sorted(k for p in glob.glob("mutants/**/*.meta", recursive=True)
              for k in json.load(open(p)).get("exit_code_by_key", {}))
n = int(sys.argv[1])
print("\n".join(keys if n <= 0 or n >= len(keys) else sorted(random.Random(0).sample(keys, n))))
print(len(keys), file=sys.stderr)
EOF
    total=$(wc -l < sample.txt)
    echo "   $total mutants sampled"
    # shellcheck disable=SC2046
    nice -n 10 timeout "$BUDGET_S" "$PY" -m mutmut run --max-children 1 $(cat sample.txt) > run.log 2>&1
    "$PY" -m mutmut results --all true 2>/dev/null | grep -wF -f sample.txt > "$WORK/${name%.py}.results" || true
  )
  results="$WORK/${name%.py}.results"
  count() { grep -c ": $1\$" "$results" 2>/dev/null || true; }
  sampled=$(wc -l < "$ws/sample.txt")
  killed=$(count killed); survived=$(count survived); timeout=$(count timeout)
  other=$(( sampled - killed - survived - timeout ))
  printf "%s\t%s\t%s\t%s\t%s\t%s\n" "$module" "$sampled" "$killed" "$survived" "$timeout" "$other" | tee -a "$WORK/summary.tsv"
done
