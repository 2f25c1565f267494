"""Tests of sphere_jax/train/checkpoint.py, resume.py and loop.py: SIGKILL + resume, failed and
changed resumes, damaged checkpoints, full disks, the non-finite stop.

The resume test runs train.py's main() in subprocesses (tests/train_worker.py), kills one run
with SIGKILL once its step-4 checkpoint is on disk, resumes it with --resume and compares it
with an uninterrupted run of the same 8 steps. The compilation cache the runs share makes them
execute the same executable, so the comparison is bitwise. The fault tests work on copies of
the uninterrupted run's workdir and compare every file before and after.
"""

import gc
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import warnings

import jax
import numpy as np
import pytest
import train_worker

from sphere_jax import config as config_lib
from sphere_jax.train import checkpoint as ckpt_lib
from sphere_jax.train import loop, parallel


@pytest.fixture(scope="module")
def base(tmp_path_factory):
  base = str(tmp_path_factory.getbasetemp())
  train_worker.synthetic_root(base)
  return base


def _restore(root: str, workdir: str, step: int):
  """The TrainState of `workdir`'s checkpoint `step`, replicated on the 4 devices."""
  _, _, state, _ = train_worker.tiny_setup(root)
  abstract = ckpt_lib.abstract_like(state, parallel.replicated(parallel.make_mesh()))
  checkpointer = ckpt_lib.Checkpointer(
    os.path.join(workdir, "checkpoints"), every=1, keep=3, with_data=False
  )
  try:
    return jax.device_get(checkpointer.restore(abstract, step=step))
  finally:
    checkpointer.close()


def _assert_bitwise(got, want, what: str) -> None:
  paths_got = jax.tree_util.tree_leaves_with_path(got)
  leaves_want = jax.tree.leaves(want)
  assert len(paths_got) == len(leaves_want)
  for (path, a), b in zip(paths_got, leaves_want):
    assert a.dtype == b.dtype and a.shape == b.shape
    assert np.array_equal(a, b), f"{what}: resumed != uninterrupted at {jax.tree_util.keystr(path)}"


def _losses(workdir: str) -> dict[int, dict[str, float]]:
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    records = [json.loads(line) for line in f]
  keys = ("loss", "corr", "t", "s", "grad_norm", "learning_rate")
  return {r["step"]: {k: r[k] for k in keys} for r in records}


def test_sigkill_and_resume_is_bitwise_identical(base, tmp_path):
  root = train_worker.synthetic_root(base)
  full = train_worker.trained_workdir(base)
  killed = str(tmp_path / "killed")
  config_file = os.path.join(base, "tiny_config.py")
  # Steps after the 4th sleep 2 s each, so the kill lands mid-run, after checkpoint 4.
  proc = subprocess.Popen(
    [sys.executable, train_worker.__file__, "train", "--config", config_file,
     "--workdir", killed, "--slow_after", "4"],
    env=train_worker.subprocess_env(os.path.join(base, "compile_cache")),
    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=base,
  )  # fmt: skip
  ckpt_dir = os.path.join(killed, "checkpoints")
  deadline = time.monotonic() + 400
  try:
    # Orbax renames a finished checkpoint's temporary directory to "4": once "4" exists,
    # the checkpoint is complete.
    while not os.path.isdir(os.path.join(ckpt_dir, "4")):
      assert proc.poll() is None, proc.communicate()[0][-4000:]
      assert time.monotonic() < deadline, "no checkpoint 4 within 400 s"
      time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
  finally:
    if proc.poll() is None:
      proc.kill()
    proc.communicate()
  assert proc.returncode == -signal.SIGKILL
  assert sorted(d for d in os.listdir(ckpt_dir) if d.isdigit()) == ["4"]

  # The uninterrupted run went on stepping (donating its state) while checkpoint 4 was
  # written in the background; the killed run slept. Both wrote the same checkpoint.
  _assert_bitwise(_restore(root, killed, 4), _restore(root, full, 4), "checkpoint 4")
  # The data iterator's position is saved with the state.
  data_state = os.path.join(ckpt_dir, "4", "data", "process_0-of-1.json")
  assert os.path.getsize(data_state) > 0

  # The resume leaves --config out: the workdir's config.json is the base (the default config
  # file, configs/synthetic.py, builds another model), and a flag given is printed as a diff.
  done = train_worker.run_train(base, killed, "--resume", "--config.train.keep_checkpoints=4",
                                config=False)  # fmt: skip
  assert f"resuming {killed} with its config.json" in done.stdout
  assert "train.keep_checkpoints: 3 -> 4" in done.stdout
  assert config_lib.read_config(killed).train.keep_checkpoints == 4

  resumed, uninterrupted = _restore(root, killed, 8), _restore(root, full, 8)
  assert int(resumed.step) == 8
  _assert_bitwise(resumed, uninterrupted, "step 8")
  # The log of the resumed run is the uninterrupted one (minus the timing).
  assert _losses(killed) == _losses(full)
  assert sorted(_losses(full)) == [2, 4, 6, 8]


def test_a_second_run_into_the_workdir_and_sigterm_each_stop_in_one_line(base, tmp_path):
  """One run per workdir: a second train (a --resume, the dangerous retry) stops naming the
  first's pid before writing anything; SIGTERM then ends the first in one line, exit 143,
  after its checkpoint 4, which stays intact, and the lock is gone."""
  config_file = os.path.join(base, "tiny_config.py")
  if not os.path.exists(config_file):
    train_worker.write_config_file(config_file, train_worker.synthetic_root(base))
  workdir = str(tmp_path / "busy")
  proc = subprocess.Popen(
    [sys.executable, train_worker.__file__, "train", "--config", config_file,
     "--workdir", workdir, "--slow_after", "4:60"],
    env=train_worker.subprocess_env(os.path.join(base, "compile_cache")),
    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=base,
  )  # fmt: skip
  try:
    deadline = time.monotonic() + 400
    while not os.path.isdir(os.path.join(workdir, "checkpoints", "4")):
      assert proc.poll() is None, proc.communicate()
      assert time.monotonic() < deadline, "no checkpoint 4 within 400 s"
      time.sleep(0.05)
    before = {name: os.path.getmtime(os.path.join(workdir, name)) for name in os.listdir(workdir)}
    second = train_worker.run_train(base, workdir, "--resume", config=False, check=False)
    assert second.returncode == 1
    assert second.stderr.strip().splitlines() == [
      f"error: {workdir} is in use by another training run: pid {proc.pid} since "
      + second.stderr.split(" since ", 1)[1].strip()
    ]
    assert "(the lock: " in second.stderr and "Traceback" not in second.stderr
    after = {name: os.path.getmtime(os.path.join(workdir, name)) for name in os.listdir(workdir)}
    assert sorted(after) == sorted(before)  # no file made by the second run
    # and none changed, but the first run's own TensorBoard file (its writer thread flushes it
    # on a timer while the run sleeps).
    own_events = [name for name in before if name.startswith("events.out.tfevents.")]
    assert {k: v for k, v in after.items() if k not in own_events} == {
      k: v for k, v in before.items() if k not in own_events
    }
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
  finally:
    if proc.poll() is None:
      proc.kill()
  assert proc.returncode == 143, err
  assert err.strip().splitlines()[-1] == (
    f"interrupted by SIGTERM at step 4; the last checkpoint is step 4; resume with: python "
    f"{os.path.join(train_worker.REPO_ROOT, 'train.py')} --workdir {workdir} --resume"
  )
  assert len([line for line in err.splitlines() if line.strip()]) == 1
  assert sorted(d for d in os.listdir(os.path.join(workdir, "checkpoints")) if d.isdigit()) == [
    "4"
  ]
  assert int(_restore(train_worker.synthetic_root(base), workdir, 4).step) == 4  # intact
  assert "train.lock" not in os.listdir(workdir)


def test_run_writes_config_metrics_and_curves(base):
  workdir = train_worker.trained_workdir(base)
  config = config_lib.read_config(workdir)
  want = train_worker.tiny_config(train_worker.synthetic_root(base))
  assert config.model.width == want.model.width and config.train.num_steps == 8
  assert list(config.model.pointnet2.npoints) == list(want.model.pointnet2.npoints)
  assert [list(m) for m in config.model.tsnet.fp_mlps] == [[16]]
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    records = [json.loads(line) for line in f]
  assert [r["step"] for r in records] == [2, 4, 6, 8]
  for key in ("loss", "corr", "t", "s", "nocs_angle_deg", "grad_norm", "learning_rate"):
    assert all(np.isfinite(r[key]) for r in records), key
  # The logged rate is the schedule at the window's last step (VI-Net: 0.001 -> 1 warm-up
  # over 4 steps, times the cosine over 8).
  lr = lambda it: (
    1e-3 * (0.001 + 0.999 * it / 4 if it < 4 else 1.0) * 0.5 * (1 + np.cos(np.pi * it / 8))
  )
  for r in records:
    np.testing.assert_allclose(r["learning_rate"], lr(r["step"] - 1), rtol=1e-5)
  with open(os.path.join(workdir, "curves.png"), "rb") as f:
    assert f.read(8) == b"\x89PNG\r\n\x1a\n"
  assert sorted(d for d in os.listdir(os.path.join(workdir, "checkpoints")) if d.isdigit()) == [
    "4",
    "8",
  ]


def test_non_finite_loss_stops_the_run_and_keeps_the_last_good_checkpoint(
  base, tmp_path, monkeypatch
):
  root = train_worker.synthetic_root(base)
  config = train_worker.tiny_config(root, log_every=1, checkpoint_every=2)
  shard_batch = parallel.shard_batch
  calls = []

  def poisoned_shard_batch(batch, mesh):
    # The 4th batch (step 3) gets a class id outside [0, 6): the t/s network's size gather
    # returns NaN for it, so only the size loss is non-finite.
    if len(calls) == 3:
      category = batch.category.copy()
      category[5] = 99
      batch = batch._replace(category=category)
    calls.append(1)
    return shard_batch(batch, mesh)

  monkeypatch.setattr(loop.parallel, "shard_batch", poisoned_shard_batch)
  workdir = str(tmp_path / "nan")
  # The 4th batch's update is step 4, as metrics.jsonl counts (its line 'step': 4 would be the
  # one after 4 updates); the log holds steps 1-3, all finite.
  with pytest.raises(loop.NonFiniteLossError, match=r"non-finite s loss at step 4 ") as info:
    loop.train(config, workdir, progress=False)
  assert (info.value.step, info.value.terms, info.value.checkpoint_step) == (4, ["s"], 2)
  assert "the last good checkpoint is step 2" in str(info.value)
  assert len(calls) == 4  # the run stopped at the first check after the bad step
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    logged = [json.loads(line) for line in f]
  assert [r["step"] for r in logged] == [1, 2, 3]
  assert all(np.isfinite(r["s"]) for r in logged)
  steps = sorted(d for d in os.listdir(os.path.join(workdir, "checkpoints")) if d.isdigit())
  assert steps == ["2"]
  state = _restore(root, workdir, 2)
  assert int(state.step) == 2 and int(state.first_bad_step) == -1
  for leaf in jax.tree.leaves((state.params, state.batch_stats, state.opt_state)):
    assert np.all(np.isfinite(leaf))
  _, _, init, _ = train_worker.tiny_setup(root)
  assert not np.array_equal(
    jax.tree.leaves(state.params)[0], np.asarray(jax.tree.leaves(init.params)[0])
  )


def test_config_of_an_older_workdir_gains_new_fields_with_their_defaults(tmp_path):
  """A config.json written before a field existed still loads; saved values all win."""
  from sphere_jax.config import default_config

  saved = default_config().to_dict()
  for key in ("pos_embed_init", "nocs_head", "class_embedding", "scan_layers"):
    del saved["model"][key]
  del saved["model"]["tsnet"]["head_mlp"]
  saved["model"]["width"] = 48
  saved["model"]["tsnet"]["npoints"] = [32, 16, 8, 4]
  saved["model"]["tsnet"]["radii"] = [[0.01, 0.02]] * 4
  saved["extra"] = {"note": "from a fork"}
  with open(tmp_path / "config.json", "w") as f:
    json.dump(saved, f)
  config = config_lib.read_config(str(tmp_path))
  # What older code built: among them an unrolled encoder.
  assert tuple(config.model.tsnet.head_mlp) == (256, 128)
  assert config.model.nocs_head == "shared" and config.model.class_embedding is False
  assert config.model.scan_layers is False
  # JSON lists come back as the schema's tuples, nested ones too.
  assert config.model.width == 48 and config.model.tsnet.npoints == (32, 16, 8, 4)
  assert config.model.tsnet.radii == ((0.01, 0.02),) * 4
  assert config.extra.note == "from a fork"


def test_a_workdir_config_with_a_bad_value_is_refused_naming_the_file(tmp_path):
  saved = config_lib.default_config().to_dict()
  saved["model"]["nside"] = 0
  with open(tmp_path / "config.json", "w") as f:
    json.dump(saved, f)
  with pytest.raises(config_lib.ConfigError, match=r"config\.json.*model\.nside=0"):
    config_lib.read_config(str(tmp_path))


def test_checkpointer_keeps_the_last_n_and_no_best(tmp_path):
  # The old policy also kept a "best" step by training loss; saves off the log interval had
  # none (inf), so which one survived depended on log_every. Now: the last `keep`, always.
  state = {"w": np.zeros(3, np.float32)}
  checkpointer = ckpt_lib.Checkpointer(str(tmp_path / "c"), every=1, keep=2, with_data=False)
  try:
    for step in range(1, 6):
      checkpointer.save(step, {"w": state["w"] + step})
    # No metric reaches the policy any more (the old save took one and kept its lowest).
    with pytest.raises(TypeError, match="metrics"):
      checkpointer.save(6, state, metrics={"loss": 0.0})
    checkpointer.wait()
    assert checkpointer.all_steps() == [4, 5]
  finally:
    checkpointer.close()


def _snapshot(folder: str) -> dict[str, tuple[int, int, str]]:
  """Every file under `folder`: (size, mtime in ns, sha256), and every directory."""
  out = {}
  for path, dirs, files in os.walk(folder):
    for d in dirs:
      out[os.path.relpath(os.path.join(path, d), folder) + "/"] = (0, 0, "")
    for name in files:
      full = os.path.join(path, name)
      with open(full, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()
      st = os.stat(full)
      out[os.path.relpath(full, folder)] = (st.st_size, st.st_mtime_ns, digest)
  return out


def _copy_of_trained(base, tmp_path, name="copy") -> str:
  copy = str(tmp_path / name)
  shutil.copytree(train_worker.trained_workdir(base), copy)
  return copy


def test_resume_with_another_model_width_is_refused_and_writes_nothing(base, tmp_path):
  workdir = _copy_of_trained(base, tmp_path)
  before = _snapshot(workdir)
  with open(os.path.join(workdir, "config.json"), "rb") as f:
    config_bytes = f.read()
  done = train_worker.run_train(
    base, workdir, "--resume", "--config.model.width=48", config=False, check=False
  )
  assert done.returncode == 1
  lines = done.stderr.strip().split("\n")
  assert len(lines) <= 8, done.stderr  # a few lines, not a traceback
  assert any("model.width: 32 -> 48" in line for line in lines), done.stderr
  assert "cannot resume" in done.stderr and "Traceback" not in done.stderr
  with open(os.path.join(workdir, "config.json"), "rb") as f:
    assert f.read() == config_bytes
  assert _snapshot(workdir) == before


def test_loop_resume_with_another_model_writes_nothing(base, tmp_path):
  """Past the CLI's check (a config that differs in the model): the restore fails first."""
  workdir = _copy_of_trained(base, tmp_path)
  before = _snapshot(workdir)
  config = train_worker.tiny_config(train_worker.synthetic_root(base))
  config.model.tsnet.head_mlp = (16, 8)  # another t/s head: other parameter shapes
  with pytest.raises(ckpt_lib.CheckpointMismatchError, match="does not match this config"):
    loop.train(config, workdir, resume=True, progress=False)
  assert _snapshot(workdir) == before


def _damage_arrays(workdir: str, step: int) -> None:
  data = os.path.join(workdir, "checkpoints", str(step), "state", "ocdbt.process_0", "d")
  for name in os.listdir(data):
    with open(os.path.join(data, name), "r+b") as f:
      f.truncate(100)


# A failed restore's abandoned orbax reads must not surface as "Event loop is closed" noise.
@pytest.mark.filterwarnings("error::pytest.PytestUnraisableExceptionWarning")
def test_damaged_latest_checkpoint_falls_back_for_evaluation_and_resume(base, tmp_path):
  from sphere_jax.inference import Predictor

  root = train_worker.synthetic_root(base)
  workdir = _copy_of_trained(base, tmp_path)
  _damage_arrays(workdir, 8)
  bad = os.path.join(workdir, "checkpoints", "8")
  with pytest.warns(ckpt_lib.CorruptCheckpointWarning, match=f"checkpoint {bad} is damaged"):
    predictor = Predictor.from_checkpoint(workdir)
  want = _restore(root, train_worker.trained_workdir(base), 4)
  for got, expected in zip(jax.tree.leaves(predictor._weights[0]), jax.tree.leaves(want.params)):
    np.testing.assert_array_equal(np.asarray(got), np.asarray(expected))
  # An explicit step does not fall back: the error names the checkpoint and the array file.
  with pytest.raises(ckpt_lib.CheckpointError, match=rf"{bad} is damaged: .*Error reading"):
    Predictor.from_checkpoint(workdir, step=8)
  assert os.path.isdir(bad)  # never deleted

  # Resume: the newest intact checkpoint; the damaged one is moved aside, not deleted (the
  # resumed run writes step 8 again). stop_after=0: restore, then stop.
  config = config_lib.read_config(workdir)
  with pytest.warns(ckpt_lib.CorruptCheckpointWarning, match=f"checkpoint {bad} is damaged"):
    state = loop.train(config, workdir, resume=True, stop_after=0, progress=False)
  assert int(state.step) == 4
  assert os.path.isdir(os.path.join(workdir, "damaged_checkpoints", "8", "state"))
  assert sorted(d for d in os.listdir(os.path.join(workdir, "checkpoints")) if d.isdigit()) == [
    "4"
  ]


async def _read_array_index_and_device_put():  # the name of orbax's array read
  pass


def _abandoned_read() -> None:
  """An orbax read coroutine never started, reachable only through a cycle: gc finalises it."""
  cycle = [_read_array_index_and_device_put()]
  cycle.append(cycle)


@pytest.mark.parametrize("quiet", [False, True])
def test_an_abandoned_unstarted_read_is_finalised_without_a_warning(quiet):
  from sphere_jax.io import checkpoint_reading

  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    _abandoned_read()
    if quiet:
      checkpoint_reading.collect_orbax_leftovers()
    else:
      gc.collect()
  unawaited = [w for w in caught if "was never awaited" in str(w.message)]
  assert len(unawaited) == (0 if quiet else 1)  # the control shows the warning is there


def test_truncated_metadata_is_named_and_step_picks_a_checkpoint(base, tmp_path):
  workdir = _copy_of_trained(base, tmp_path)
  metadata = os.path.join(workdir, "checkpoints", "8", "state", "_METADATA")
  with open(metadata, "r+b") as f:
    f.truncate(50)
  config = config_lib.read_config(workdir)
  with pytest.raises(ckpt_lib.CheckpointError, match=f"{metadata} does not read as JSON") as e:
    loop.train(config, workdir, resume=True, step=8, stop_after=0, progress=False)
  assert "does not match this config" not in str(e.value)
  with warnings.catch_warnings():
    warnings.simplefilter("error")  # an explicit, intact step: no fallback, no warning
    state = loop.train(config, workdir, resume=True, step=4, stop_after=0, progress=False)
  assert int(state.step) == 4
  with pytest.raises(FileNotFoundError, match=r"no checkpoint 6 .*steps: 4, 8"):
    loop.train(config, workdir, resume=True, step=6, stop_after=0, progress=False)


def test_full_disk_mid_run_ends_with_the_checkpoint_write_named(base, tmp_path):
  """Saves fail with ENOSPC and curves.png with EROFS: the save's error is the last line."""
  workdir = str(tmp_path / "full")
  done = train_worker.run_train(
    base, workdir, "--fail_writes", "--config.train.checkpoint_every=1", check=False
  )
  assert done.returncode == 1
  lines = [x for x in done.stderr.strip().split("\n") if not re.match(r"\s*\d+%\|", x)]
  assert len(lines) <= 3, done.stderr  # (the progress bar's lines left out)
  want = f"error: writing checkpoint {workdir}/checkpoints/1 failed: [Errno 28] No space left"
  assert lines[-2].startswith(want), done.stderr
  assert "curves.png" not in done.stderr and "Traceback" not in done.stderr
  assert "Event loop is closed" not in done.stdout + done.stderr


def test_step_without_resume_and_a_bad_config_fail_before_any_work(tmp_path, base):
  workdir = str(tmp_path / "new")
  done = train_worker.run_train(base, workdir, "--step", "4", check=False)
  assert done.returncode == 1 and "--step picks the checkpoint a --resume" in done.stderr
  done = train_worker.run_train(base, workdir, "--config.model.attention=flash", check=False)
  assert done.returncode == 1
  assert done.stderr.strip().split("\n")[0] == (
    "error: bad config: model.attention='flash': expected one of softmax|chunked|linear"
  )
  assert not os.path.exists(workdir)
  # --resume of a folder holding no run: one line, before any data is generated (the default
  # config's 1,300 images) or anything is written.
  done = train_worker.run_train(base, workdir, "--resume", config=False, check=False)
  assert done.returncode == 1
  assert done.stderr.strip().splitlines() == [
    f"error: --resume: {workdir}/config.json not found, so {workdir} holds no run to continue "
    "(is --workdir right?); leave --resume out to start a new run there"
  ]
  assert not os.path.exists(workdir) and not os.path.exists(os.path.join(base, "data"))
