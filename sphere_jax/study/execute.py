"""Runs one (variant, seed) of a study: `train.py`, then `evaluate.py`, each as a subprocess.

Subprocesses keep the study safe: a crash, an out-of-memory kill or a `kill -9` of one run can
not corrupt the study process or the other runs. The state of a run lives in its workdir only:

  eval/metrics.json readable          done: never trained or evaluated again (unless the
                                      study's own evaluation attempt was cut short)
  checkpoints/<num_steps>/ present    trained: evaluate only
  config.json present                 train with --resume (train.py resumes from the latest
                                      checkpoint, or starts afresh when there is none)
  anything else                       train

`<workdir>/study_run.json` records every attempt (phase, command, start time, wall seconds,
exit code); an attempt killed with the study keeps wall_s null, so the record says that the
run was interrupted and that its wall time is a lower bound. Subprocess output goes to
`<workdir>/study_train.log` and `study_eval.log` (appended per attempt).
"""

import json
import os
import signal
import subprocess
import sys
import time
from typing import NamedTuple

from sphere_jax import logs
from sphere_jax.io import atomic_write
from sphere_jax.study.plan import Override, RunSpec

# The installed tools (sphere_jax/cli/), so a study runs from a wheel as from a checkout.
TRAIN = ("-m", "sphere_jax.cli.train")
EVALUATE = ("-m", "sphere_jax.cli.evaluate")
RUN_RECORD = "study_run.json"
# After a Ctrl-C of the study, how long its run may take to end by itself (`_stop_child`).
CTRL_C_GRACE_S = 60.0


class EvalSplit(NamedTuple):
  """A test set a study evaluates every run on: `folder` under the workdir, extra overrides."""

  name: str  # "test" for the config's own test set
  folder: str  # "eval" for the config's own test set
  overrides: tuple[Override, ...]


DEFAULT_SPLIT = EvalSplit("test", "eval", ())


class RunResult(NamedTuple):
  name: str
  status: str  # "done" (already), "ran", "failed"
  message: str


def read_json_or_none(path: str):
  """The JSON in `path`, or None when it is absent or unreadable (a write cut by a kill)."""
  try:
    with open(path) as f:
      return json.load(f)
  except (OSError, ValueError):
    return None


def metrics_path(workdir: str, split: EvalSplit = DEFAULT_SPLIT) -> str:
  return os.path.join(workdir, split.folder, "metrics.json")


def evaluated(workdir: str, split: EvalSplit = DEFAULT_SPLIT) -> bool:
  """metrics.json is readable and the study's last evaluation of the split, if any, exited 0.

  evaluate.py writes metrics.json before nocs_errors.md: a study killed in between has a
  metrics.json but an unfinished attempt (rc null), so that run is evaluated again.
  """
  if read_json_or_none(metrics_path(workdir, split)) is None:
    return False
  record = read_json_or_none(os.path.join(workdir, RUN_RECORD))
  attempts = [a for a in (record or {}).get("attempts", []) if a["phase"] == f"eval:{split.name}"]
  return not attempts or attempts[-1]["rc"] == 0  # no attempt: evaluated outside the study


def _trained(workdir: str) -> bool:
  """True when the final checkpoint (step = the run's own train.num_steps) is on disk."""
  config = read_json_or_none(os.path.join(workdir, "config.json"))
  if config is None:
    return False
  final = os.path.join(workdir, "checkpoints", str(config["train"]["num_steps"]))
  return os.path.isdir(final)  # orbax renames a finished step into place; partials are *-tmp-*


def _record(workdir: str) -> dict:
  return read_json_or_none(os.path.join(workdir, RUN_RECORD)) or {"attempts": []}


def _write_record(workdir: str, record: dict) -> None:
  atomic_write.write_json(os.path.join(workdir, RUN_RECORD), record)


def _attempt(workdir: str, spec: RunSpec, phase: str, command: list[str], lock_fd, log_name):
  """Runs `command`, recording the attempt before (wall_s null) and after; returns the rc."""
  record = _record(workdir)
  record.update(spec.to_json())
  entry = {"phase": phase, "command": command, "started": time.time(), "wall_s": None, "rc": None}
  record["attempts"].append(entry)
  _write_record(workdir, record)
  start = time.perf_counter()
  with open(os.path.join(workdir, log_name), "a") as log:
    log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(command)}\n")
    log.flush()
    # Same process group as the study (a Ctrl-C or a kill of the group stops both); the lock
    # is inherited, so a run orphaned by a kill of the study alone still holds it.
    # The study's own working directory: relative paths (data.root, --out) mean what they
    # would mean to train.py run by hand from there.
    proc = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, pass_fds=(lock_fd,))
    try:
      rc = proc.wait()
    except KeyboardInterrupt as e:
      entry["rc"] = _stop_child(proc, e)  # wall_s stays null: an interrupted attempt
      _write_record(workdir, record)
      raise
  entry.update(wall_s=time.perf_counter() - start, rc=rc)
  _write_record(workdir, record)
  return rc


def _stop_child(proc: subprocess.Popen, interrupt: KeyboardInterrupt) -> int:
  """Lets the run end cleanly after the study was interrupted; returns its exit status.

  A terminal's Ctrl-C reaches the whole process group, the run included (it exits 130 once its
  checkpoint in flight is on disk), so the run is given a minute to end by itself before the
  Ctrl-C is passed on (a `kill -INT` of the study alone); a SIGTERM of the study (a
  scheduler's) is passed on at once. A second Ctrl-C while waiting reaches both again.
  """
  forwarded = signal.SIGTERM if isinstance(interrupt, logs.Terminated) else signal.SIGINT
  try:
    return proc.wait(timeout=0 if forwarded == signal.SIGTERM else CTRL_C_GRACE_S)
  except subprocess.TimeoutExpired:
    pass
  if proc.poll() is None:
    proc.send_signal(forwarded)
  return proc.wait()


def _tail(path: str, lines: int = 15) -> str:
  try:
    with open(path) as f:
      return "".join(f.readlines()[-lines:])
  except OSError:
    return ""


def run_one(
  out: str,
  base: str,
  sets: tuple[Override, ...],
  spec: RunSpec,
  splits: tuple[EvalSplit, ...],
  lock_fd: int,
  python: str = sys.executable,
) -> RunResult:
  """Trains (or resumes) and evaluates one run unless its metrics.json files are there."""
  workdir = os.path.join(out, spec.name)
  os.makedirs(workdir, exist_ok=True)
  todo = [s for s in splits if not evaluated(workdir, s)]
  if not todo:
    return RunResult(spec.name, "done", "metrics.json present")
  flags = [o.flag() for o in (*sets, *spec.overrides)] + [f"--config.seed={spec.seed}"]
  if not _trained(workdir):
    command = [python, *TRAIN, "--config", base, "--workdir", workdir, *flags]
    if os.path.isfile(os.path.join(workdir, "config.json")):  # a run to continue
      command.append("--resume")
    rc = _attempt(workdir, spec, "train", command, lock_fd, "study_train.log")
    if rc != 0 or not _trained(workdir):
      tail = _tail(os.path.join(workdir, "study_train.log"))
      return RunResult(spec.name, "failed", f"train.py exited with {rc}:\n{tail}")
  for split in todo:
    command = [python, *EVALUATE, "--workdir", workdir, "--overlays", "0"]
    if split.overrides:  # another test set: the run's config.json with the split's overrides
      extra = [o.flag() for o in split.overrides]
      command += [*extra, "--out", os.path.join(workdir, split.folder)]
    rc = _attempt(workdir, spec, f"eval:{split.name}", command, lock_fd, "study_eval.log")
    if rc != 0 or read_json_or_none(metrics_path(workdir, split)) is None:
      tail = _tail(os.path.join(workdir, "study_eval.log"))
      return RunResult(spec.name, "failed", f"evaluate.py ({split.name}) exited with {rc}:\n{tail}")
  return RunResult(spec.name, "ran", "trained and evaluated")


def wall_seconds(workdir: str) -> tuple[float | None, int]:
  """(sum of the finished attempts' wall seconds or None, number of interrupted attempts)."""
  record = read_json_or_none(os.path.join(workdir, RUN_RECORD))
  if record is None:
    return None, 0
  finished = [a["wall_s"] for a in record["attempts"] if a["wall_s"] is not None]
  interrupted = sum(a["wall_s"] is None for a in record["attempts"])
  return (float(sum(finished)) if finished else None), interrupted
