"""Tests of sphere_jax/logs.py: quiet library logs, and an error as the short last message."""

import os
import subprocess
import sys
import textwrap

import train_worker

# A tiny absl program: initialises JAX's backends (which logs "Unable to initialize backend
# 'tpu'" at INFO on a machine without one), writes orbax-style INFO and WARNING lines (absl
# logging), warns (Python warnings), then fails with an error naming a file. QUIET=1 runs it
# through logs.run_main, as train.py does.
PROGRAM = textwrap.dedent(
  """
  import os, warnings
  from absl import app, logging
  from sphere_jax import logs

  def work():
    import jax
    jax.devices()
    logging.info("CheckpointManager created (an INFO line)")
    logging.warning("read_only=True, setting save_interval_steps=0 (an orbax WARNING line)")
    warnings.warn("checkpoint 8 is damaged; using 4")
    raise FileNotFoundError("/data/x_label.pkl not found")

  def main(argv):
    if os.environ.get("QUIET") == "1":
      logs.run_main(work)
    else:
      work()

  app.run(main)
  """
)


def _run(tmp_path, *args, **env):
  script = tmp_path / "program.py"
  script.write_text(PROGRAM)
  environ = {k: v for k, v in os.environ.items() if k != "JAX_PLATFORMS"}
  environ.update(PYTHONPATH=train_worker.REPO_ROOT, **env)
  return subprocess.run([sys.executable, str(script), *args], env=environ, cwd=tmp_path,
                        capture_output=True, text=True, timeout=120)  # fmt: skip


def test_run_main_prints_the_error_last_and_hides_library_info(tmp_path):
  loud = _run(tmp_path, QUIET="0")  # the oracle: what the same program prints without it
  assert "CheckpointManager created" in loud.stderr and "Traceback" in loud.stderr
  assert "an orbax WARNING line" in loud.stderr
  quiet = _run(tmp_path, QUIET="1")
  assert quiet.returncode == 1
  assert quiet.stderr.strip().splitlines() == [
    "warning: checkpoint 8 is damaged; using 4",
    "error: /data/x_label.pkl not found",
    "(the full traceback: --traceback or SPHERE_JAX_TRACEBACK=1)",
  ]
  if "Unable to initialize backend" in loud.stderr:  # only where JAX tries another platform
    assert "Unable to initialize backend" not in quiet.stderr


def test_traceback_flag_env_and_verbosity_bring_the_details_back(tmp_path):
  for args, env in (((("--traceback",)), {}), ((), {"SPHERE_JAX_TRACEBACK": "1"})):
    done = _run(tmp_path, *args, QUIET="1", **env)
    assert done.returncode == 1
    assert "Traceback" in done.stderr and "FileNotFoundError" in done.stderr
  verbose = _run(tmp_path, "--verbosity=0", QUIET="1")
  assert "CheckpointManager created" in verbose.stderr


def test_error_message_names_the_type_only_for_bare_errors():
  from sphere_jax import logs

  assert logs.error_message(ValueError("x.json: bad")) == "error: x.json: bad"
  assert logs.error_message(AssertionError()) == "error: AssertionError: AssertionError()"
  long = logs.error_message(RuntimeError("a" * 10_000))
  assert len(long) < 3200 and "characters cut" in long


# grain's multiprocess prefetch hands batches over in shared memory; one is in flight (held by
# the failing frame) when the error ends the program.
GRAIN_PROGRAM = textwrap.dedent(
  """
  import os
  import numpy as np

  def work():
    import grain

    ds = grain.MapDataset.source([np.zeros((256, 256), np.float32)] * 64).to_iter_dataset()
    it = iter(ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=2)))
    try:
      batch = next(it)
      raise OSError(f"a save failed with a {batch.shape} batch in flight")
    finally:
      it.close()

  def main(argv):
    from sphere_jax import logs

    if os.environ.get("QUIET") == "1":
      logs.run_main(work)
    else:
      work()

  if __name__ == "__main__":  # grain's spawned workers import this file
    from absl import app

    app.run(main)
  """
)


def test_an_error_with_a_grain_batch_in_flight_leaks_no_shared_memory(tmp_path):
  script = tmp_path / "grain_program.py"
  script.write_text(GRAIN_PROGRAM)
  env = dict(os.environ, PYTHONPATH=train_worker.REPO_ROOT)
  runs = {}
  for quiet in ("0", "1"):
    runs[quiet] = subprocess.run(
      [sys.executable, str(script)], env=dict(env, QUIET=quiet), cwd=tmp_path,
      capture_output=True, text=True, timeout=120,
    )  # fmt: skip
  assert "leaked shared_memory" in runs["0"].stderr  # the oracle: a plain exit leaks it
  assert runs["1"].stderr.strip().split("\n") == [
    "error: a save failed with a (256, 256) batch in flight",
    "(the full traceback: --traceback or SPHERE_JAX_TRACEBACK=1)",
  ]


def test_orbax_abandoned_read_logs_are_dropped_and_other_asyncio_errors_kept():
  import logging

  from sphere_jax import logs

  def record(message):
    return logging.LogRecord("asyncio", logging.ERROR, "base_events.py", 1, message, (), None)

  task = (
    "Task exception was never retrieved\nfuture: <Task coro=<_read_array_index_and_device_put()>"
  )
  gathering = "_GatheringFuture exception was never retrieved\nfuture: <_GatheringFuture finished "
  gathering += (
    'exception=Exception("Encountered error while reading array index: (slice(0, 4, 1),)")>'
  )
  assert not logs._drop_orbax_leftover_logs(record(task))
  assert not logs._drop_orbax_leftover_logs(record(gathering))
  assert logs._drop_orbax_leftover_logs(
    record("Task exception was never retrieved\nfuture: <Task x>")
  )
  assert logs._drop_orbax_leftover_logs(record("Unclosed client session"))


# Registers two notes (outer, inner), then signals itself: SIG=INT | TERM. ONE_LINE=1 fails
# with an error whose class asks for its message alone instead.
INTERRUPT_PROGRAM = textwrap.dedent(
  """
  import os, signal, time
  from absl import app
  from sphere_jax import logs

  # Ctrl-C raises KeyboardInterrupt, as in a terminal's foreground job: a shell's background
  # job (`pytest ... &`) starts with SIGINT ignored, which this child would inherit.
  signal.signal(signal.SIGINT, signal.default_int_handler)

  class Busy(RuntimeError):
    one_line = True

  def work():
    if os.environ.get("ONE_LINE") == "1":
      raise Busy("w is in use by another training run: pid 1")
    with logs.interrupt_note(lambda: "resume with: x --resume"):
      with logs.interrupt_note(lambda: "at step 5; the last checkpoint is step 4"):
        try:
          os.kill(os.getpid(), getattr(signal, "SIG" + os.environ["SIG"]))
          time.sleep(30)
        finally:
          print("cleaned up", flush=True)  # the clean-up of the interrupted block runs

  app.run(lambda argv: logs.run_main(work))
  """
)


def test_ctrl_c_and_sigterm_end_in_one_line_with_the_notes_and_the_shell_status(tmp_path):
  script = tmp_path / "interrupted.py"
  script.write_text(INTERRUPT_PROGRAM)
  env = dict(os.environ, PYTHONPATH=train_worker.REPO_ROOT)
  for sig, status, how in (("INT", 130, "Ctrl-C"), ("TERM", 143, "SIGTERM")):
    done = subprocess.run([sys.executable, str(script)], env=dict(env, SIG=sig), cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == status, done.stderr
    assert done.stdout == "cleaned up\n"
    assert done.stderr.splitlines() == [
      f"interrupted by {how} at step 5; the last checkpoint is step 4; resume with: x --resume"
    ]
  done = subprocess.run([sys.executable, str(script)], env=dict(env, ONE_LINE="1"), cwd=tmp_path,
                        capture_output=True, text=True, timeout=60)  # fmt: skip
  assert done.returncode == 1
  assert done.stderr.splitlines() == ["error: w is in use by another training run: pid 1"]
