"""Tests of sphere_jax/io/workdir_lock.py: one holder at a time, named; stale locks taken over.

The holders are small child processes (no JAX), so a real `kill -9` and a real inherited
descriptor are what the lock sees.
"""

import json
import os
import signal
import subprocess
import sys
import textwrap

import pytest

from sphere_jax.io import workdir_lock

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Takes the lock, spawns `sleep 60` holding the descriptor when INHERIT=1, says "held", waits.
HOLDER = textwrap.dedent(
  """
  import os, subprocess, sys, time
  sys.path.insert(0, {repo!r})
  from sphere_jax.io import workdir_lock
  lock = workdir_lock.acquire(sys.argv[1], "x.lock", what="training run", remove=True)
  if os.environ.get("INHERIT") == "1":
    child = subprocess.Popen(["sleep", "60"], pass_fds=(lock.fileno(),))
    print(child.pid, flush=True)
    sys.exit(0)
  print("held", flush=True)
  time.sleep(60)
  """
)


def _holder(folder, **env):
  return subprocess.Popen(
    [sys.executable, "-c", HOLDER.format(repo=REPO), str(folder)],
    stdout=subprocess.PIPE, text=True, env=dict(os.environ, **env),
  )  # fmt: skip


def test_a_second_holder_is_refused_naming_the_first_and_release_cleans_up(tmp_path):
  lock = workdir_lock.acquire(str(tmp_path / "w"), "x.lock", what="training run", remove=True)
  with pytest.raises(workdir_lock.WorkdirInUse) as e:
    workdir_lock.acquire(str(tmp_path / "w"), "x.lock", what="training run")
  assert f"in use by another training run: pid {os.getpid()} since " in str(e.value)
  assert str(e.value).endswith(f"(the lock: {tmp_path / 'w' / 'x.lock'})")
  assert e.value.holder["pid"] == os.getpid() and e.value.one_line
  lock.release()
  assert os.listdir(tmp_path / "w") == []  # remove=True: the folder as it was
  with workdir_lock.acquire(str(tmp_path / "w"), "x.lock", what="study") as kept:
    assert kept.previous is None
  assert (tmp_path / "w" / "x.lock").read_text() == ""  # kept, emptied: nothing to take over


def test_a_holder_killed_with_sigkill_leaves_a_stale_lock_that_is_taken_over(tmp_path):
  proc = _holder(tmp_path)
  try:
    assert proc.stdout.readline().strip() == "held"
    with pytest.raises(workdir_lock.WorkdirInUse, match=rf"pid {proc.pid} since "):
      workdir_lock.acquire(str(tmp_path), "x.lock", what="training run")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
  finally:
    proc.kill()
  assert json.loads((tmp_path / "x.lock").read_text())["pid"] == proc.pid  # left behind
  lock = workdir_lock.acquire(str(tmp_path), "x.lock", what="training run", remove=True)
  assert lock.previous["pid"] == proc.pid  # detected as stale, taken over
  assert json.loads((tmp_path / "x.lock").read_text())["pid"] == os.getpid()
  lock.release()


def test_a_child_holding_the_inherited_descriptor_keeps_the_lock_and_is_described(tmp_path):
  proc = _holder(tmp_path, INHERIT="1")
  child = int(proc.stdout.readline())
  proc.wait()  # the recorded holder has exited; its child holds the lock
  try:
    with pytest.raises(workdir_lock.WorkdirInUse, match=rf"a process started by pid {proc.pid}.*"
                       r"which has exited \(a run it left behind\?\)"):  # fmt: skip
      workdir_lock.acquire(str(tmp_path), "x.lock", what="study")
  finally:
    os.kill(child, signal.SIGKILL)
