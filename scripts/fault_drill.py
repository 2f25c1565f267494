"""Replays, on a tiny generated synthetic set, the faults a new user met, and tabulates the outcome.

  python scripts/fault_drill.py [--keep DIR]       # CPU, a few minutes; exit 0 iff all handled
  DRILL_ONLY=12,16 python scripts/fault_drill.py   # those rows alone (after the tiny run)

Every fault is driven through a public entry point (train.py, evaluate.py,
`python -m sphere_jax.cli.build_records`, Predictor, the readers, RANSAC) on a copy of a tiny
trained workdir, and judged on three things: the outcome, whether it was handled clearly (a
short message naming the file, key or argument at fault, or a documented finite answer), and
whether anything was lost (a workdir file changed by a failed command, a damaged checkpoint
deleted, code run from a data file). The table is printed at the end:

  fault | outcome | handled clearly? | anything lost?
"""

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
import traceback

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from fault_cases import FaultCases, message_lines  # noqa: E402  (scripts/, beside this file)
from fault_cases_inputs import InputFaultCases  # noqa: E402

# The tests' tiny setup (the `size=tiny` variant: seconds to compile on a 2-core CPU) on the
# drill's own generated data.
TINY_CONFIG = '''
from sphere_jax.config import default_config, variants


def get_config():
  c = default_config()
  variants.tiny(c)
  c.workdir = ""
  c.data.root = {root!r}
  return c
'''

# Runs train.py's main with a fault of scripts/fault_injection.py injected: `fail_writes` (every
# checkpoint save fails as on a full disk, curves.png as on a read-only one) or `poison` (the 4th
# batch's class ids leave the class range, so the size loss of step 4 is NaN).
RUNNER = '''
import os, sys

if __name__ == "__main__":  # grain's spawned workers import this file too: nothing runs there
  sys.path[:0] = [{repo!r}, os.path.join({repo!r}, "scripts")]
  import fault_injection
  from sphere_jax.cli import train

  fault_injection.inject(sys.argv.pop(1))
  sys.argv[0] = os.path.join({repo!r}, "train.py")
  train.main()
'''


class Drill(FaultCases, InputFaultCases):
  """The harness: a tiny trained workdir, subprocess helpers, the outcome table."""

  def __init__(self, tmp: str):
    self.tmp = tmp
    self.rows: list[tuple[str, str, bool, str]] = []
    self.env = dict(os.environ, PYTHONPATH=REPO, PYTHONUNBUFFERED="1")
    self.env.setdefault("JAX_PLATFORMS", "cpu")
    self.env["JAX_COMPILATION_CACHE_DIR"] = os.path.join(tmp, "compile_cache")
    self.env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    self.marker = os.path.join(tmp, "PAYLOAD_RAN")

  # -- helpers ---------------------------------------------------------------------------------
  def run(self, *args, timeout=400):
    return subprocess.run([sys.executable, *args], env=self.env, cwd=self.tmp, text=True,
                          capture_output=True, timeout=timeout)  # fmt: skip

  def train(self, *args, runner=None, timeout=400):
    if runner:
      return self.run(self.runner, runner, *args, timeout=timeout)
    return self.run(os.path.join(REPO, "train.py"), *args, timeout=timeout)

  def record(self, fault, outcome, clear, lost="no"):
    self.rows.append((fault, outcome, bool(clear), lost))
    print(f"[{'ok' if clear and lost == 'no' else 'NOT HANDLED'}] {fault}: {outcome}", flush=True)

  def case(self, fault, fn):
    start = time.time()
    try:
      fn(fault)
    except Exception as e:  # a drill case that crashed is a fault not handled
      self.record(fault, f"drill crashed: {type(e).__name__}: {str(e)[:200]}", False, "?")
      traceback.print_exc()
    print(f"    ({time.time() - start:.0f} s)", flush=True)

  @staticmethod
  def last(done, n=1) -> str:
    lines = [line for line in done.stderr.strip().splitlines() if not line.startswith("(the full")]
    return " / ".join(lines[-n:])[:300]

  @staticmethod
  def short(done, limit=8) -> bool:
    """A few lines, no traceback, none of the old noise."""
    text = done.stdout + done.stderr
    noise = ("Traceback", "Event loop is closed", "leaked shared_memory", "Unable to initialize")
    lines = message_lines(done.stderr)
    absl_lines = [x for x in lines if x[:1] in "IW" and x[1:5].isdigit()]  # I1216 ... orbax
    return len(lines) <= limit and not absl_lines and not any(n in text for n in noise)

  def copy(self, name) -> str:
    path = os.path.join(self.tmp, name)
    shutil.copytree(self.workdir, path)
    return path

  def payload_ran(self) -> bool:
    ran = os.path.exists(self.marker)
    if ran:
      os.remove(self.marker)
    return ran

  # -- setup -----------------------------------------------------------------------------------
  def setup(self):
    self.root = os.path.join(self.tmp, "synthetic")
    subprocess.run(
      [sys.executable, "-m", "sphere_jax.cli.synthetic", "--out", self.root, "--train", "8",
       "--test", "4", "--seed", "0", "--workers", "1", "--train_models", "2", "--val_models",
       "2"], check=True, capture_output=True, env=self.env, cwd=REPO,
    )  # fmt: skip
    self.config = os.path.join(self.tmp, "tiny.py")
    with open(self.config, "w") as f:
      f.write(TINY_CONFIG.format(root=self.root))
    self.runner = os.path.join(self.tmp, "runner.py")
    with open(self.runner, "w") as f:
      f.write(RUNNER.format(repo=REPO))
    self.workdir = os.path.join(self.tmp, "trained")
    done = self.train("--config", self.config, "--workdir", self.workdir)
    if done.returncode:
      raise SystemExit(f"the drill's tiny training run failed:\n{done.stderr[-3000:]}")
    self.train_output = done

  def table(self) -> bool:
    widths = [max(len(r[0]) for r in self.rows), 90]
    print(f"\n{'fault':<{widths[0]}} | {'outcome':<{widths[1]}} | handled clearly? | lost?")
    print("-" * (widths[0] + widths[1] + 30))
    for fault, outcome, clear, lost in self.rows:
      short = outcome if len(outcome) <= widths[1] else outcome[: widths[1] - 3] + "..."
      print(f"{fault:<{widths[0]}} | {short:<{widths[1]}} | {'yes' if clear else 'NO':<16} | "
            f"{lost}")  # fmt: skip
    return all(clear and lost == "no" for _, _, clear, lost in self.rows)


def main():
  parser = argparse.ArgumentParser(description=__doc__)
  parser.add_argument("--keep", help="work in this folder and keep it (default: a temp dir)")
  args = parser.parse_args()
  tmp = args.keep or tempfile.mkdtemp(prefix="sphere_jax_drill_")
  os.makedirs(tmp, exist_ok=True)
  os.environ.setdefault("JAX_PLATFORMS", "cpu")
  start = time.time()
  drill = Drill(tmp)
  try:
    drill.setup()
    print(f"tiny run trained in {time.time() - start:.0f} s; replaying the faults", flush=True)
    cases = [
      ("1. pickle payloads (results, label)", drill.pickles),
      ("2. failed --resume (another width)", drill.failed_resume),
      ("3. --resume: config.json is the base", drill.resume_base),
      ("4a. truncated array files (latest)", drill.damaged_arrays),
      ("4b. truncated checkpoint metadata", drill.damaged_metadata),
      ("5a. default logs of a run", drill.quiet_logs),
      ("5b. full disk / read-only mid-run", drill.full_disk),
      ("6. stale record shards, recipe", drill.records),
      ("7. Predictor inputs", drill.predictor),
      ("8. RANSAC with a NaN pair", drill.ransac),
      ("9. readers: lengths, boxes, K, ids", drill.readers),
      ("10. non-finite loss step number", drill.non_finite),
      ("11. bad enum in the config", drill.bad_config),
      # The second safety pass: every fault it names (scripts/fault_cases_inputs.py).
      ("12. memory-unsafe pickles (child process)", drill.memory_pickles),
      ("13. second train.py + SIGTERM", drill.second_run_and_sigterm),
      ("14. Ctrl-C of train.py", drill.ctrl_c),
      ("15. --resume: no / odd config.json", drill.resume_config),
      ("16. depth in the wrong unit", drill.depth_units),
      ("17. result folders cut short / mixed", drill.result_folders),
      ("18. damaged .jaxexport, full disk", drill.damaged_export),
      ("19. SIGTERM of a study", drill.study_interrupt),
      ("20. real-camera inputs", drill.camera_inputs),
      ("21. prepare: no object model", drill.prepare_names_files),
      ("22. HouseCat6D labels, nested scenes", drill.housecat_labels),
    ]
    only = os.environ.get("DRILL_ONLY")  # e.g. DRILL_ONLY=12,13: replay those rows alone
    if only:
      cases = [c for c in cases if c[0].split(".")[0] in only.split(",")]
    for fault, fn in cases:
      drill.case(fault, fn)
  finally:
    ok = drill.table()
    print(f"\n{time.time() - start:.0f} s; {'all handled' if ok else 'NOT all handled'}; "
          f"work folder {tmp}{' (kept)' if args.keep else ' (removed)'}")  # fmt: skip
    if not args.keep:
      shutil.rmtree(tmp, ignore_errors=True)
  sys.exit(0 if ok else 1)


if __name__ == "__main__":
  main()
