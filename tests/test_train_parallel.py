"""Tests of sphere_jax/train/parallel.py: 1 vs 4 devices, and a 2-process run on 127.0.0.1."""

import os
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest
import train_worker

from sphere_jax.data.types import Batch
from sphere_jax.train import parallel

STEPS = 3  # steps of the 2-process run

# Parameters whose exact gradient is zero: the attention key bias (softmax ignores a shift
# common to a query's logits) and the biases of the t/s heads' Dense layers that feed a
# BatchNorm (which subtracts them again). Their float gradients are rounding noise, which
# Adam scales up to steps of ~lr, so they agree between topologies only to ~lr, not 1e-5.
GRADIENT_FREE = ("['key']['bias']", "_head']['dense1']['bias']", "_head']['dense2']['bias']")


def _gradient_free(path: str) -> bool:
  return any(name in path for name in GRADIENT_FREE)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
  return train_worker.synthetic_root(str(tmp_path_factory.getbasetemp()))


def _run(root, num_devices, batches):
  """Trains the tiny model on `batches` (global, NumPy) over the first `num_devices` devices."""
  _, _, state, _ = train_worker.tiny_setup(root)
  mesh, step = train_worker.tiny_step(root, num_devices)
  state = parallel.replicate(state, mesh)
  for batch in batches:
    state, _ = step(state, parallel.shard_batch(batch, mesh))
  return jax.device_get(state)


def _assert_trees_close(got, want, atol, what):
  flat_got = jax.tree_util.tree_leaves_with_path(got)
  flat_want = jax.tree.leaves(want)
  assert len(flat_got) == len(flat_want)
  for (path, g), w in zip(flat_got, flat_want):
    np.testing.assert_allclose(
      np.asarray(g),
      np.asarray(w),
      rtol=1e-5,
      atol=atol,
      err_msg=f"{what}{jax.tree_util.keystr(path)}",
    )


def test_mesh_and_batch_size_checks():
  mesh = parallel.make_mesh()
  assert mesh.axis_names == ("data",) and mesh.size == jax.device_count() == 4
  assert parallel.check_batch_size(8, mesh) == 8  # one process: the whole global batch
  with pytest.raises(ValueError, match="batch_size=6 must be divisible by the number of devices"):
    parallel.check_batch_size(6, mesh)
  batch = {"x": np.arange(8 * 3, dtype=np.float32).reshape(8, 3)}
  sharded = parallel.shard_batch(batch, mesh)["x"]
  assert sharded.shape == (8, 3)
  # Each device holds 2 consecutive rows: the batch is split along its leading axis.
  for shard in sharded.addressable_shards:
    assert shard.data.shape == (2, 3)
    np.testing.assert_array_equal(np.asarray(shard.data), batch["x"][shard.index])


def test_one_step_on_4_devices_equals_1_device(root):
  (batch,) = train_worker.pipeline_batches(root, 1)
  one = _run(root, 1, [batch])
  four = _run(root, 4, [batch])
  _, _, init, _ = train_worker.tiny_setup(root)
  # BatchNorm statistics moved (so their equality below says something) ...
  moved = jax.tree.map(
    lambda a, b: float(np.max(np.abs(np.asarray(a) - np.asarray(b)))),
    one.batch_stats,
    init.batch_stats,
  )
  assert min(jax.tree.leaves(moved)) > 1e-4
  # ... and they are the global batch's on 4 devices too: per-device statistics of 2
  # examples each would give other variances, hence other activations and gradients.
  _assert_trees_close(four.batch_stats, one.batch_stats, 1e-5, "batch_stats")
  # (The GRADIENT_FREE parameters agree too: Adam's first step is at most lr(0) = 1e-6.)
  _assert_trees_close(four.params, one.params, 1e-5, "params")
  _assert_trees_close(four.opt_state, one.opt_state, 1e-5, "opt_state")


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def test_two_processes_agree_with_one(root, tmp_path):
  """2 processes x 2 CPU devices (gloo) run loop.train 3 of 8 steps; each feeds its shard."""
  config_file = train_worker.write_config_file(
    str(tmp_path / "config.py"), root, log_every=1, checkpoint_every=2
  )
  workdir, port = str(tmp_path / "workdir"), str(_free_port())
  env = train_worker.subprocess_env(str(tmp_path / "compile_cache"), num_devices=2)
  worker = os.path.join(train_worker.TESTS_DIR, "train_worker.py")
  procs = [
    subprocess.Popen(
      [
        sys.executable,
        worker,
        "distributed",
        config_file,
        workdir,
        port,
        str(i),
        str(tmp_path / f"params{i}.npz"),
        str(STEPS),
      ],
      env=env,
      stdout=subprocess.PIPE,
      stderr=subprocess.STDOUT,
      text=True,
    )
    for i in range(2)
  ]
  outputs = []
  try:
    for p in procs:
      outputs.append(p.communicate(timeout=400)[0])
  finally:
    for p in procs:
      if p.poll() is None:
        p.kill()
        p.wait()
  for p, out in zip(procs, outputs):
    assert p.returncode == 0, out[-4000:]
  got = [dict(np.load(tmp_path / f"params{i}.npz")) for i in range(2)]
  for g in got:
    assert int(g.pop("process_count")) == 2 and int(g.pop("device_count")) == 4
  # Both processes hold the same parameters ...
  assert got[0].keys() == got[1].keys()
  for key in got[0]:
    np.testing.assert_array_equal(got[0][key], got[1][key], err_msg=key)
  # ... those of one process on 4 devices fed the same global batches (process 0's shard
  # first) ...
  shards = [train_worker.pipeline_batches(root, STEPS, i, 2) for i in range(2)]
  batches = [Batch(*map(np.concatenate, zip(*pair))) for pair in zip(*shards)]
  want = _run(root, 4, batches)
  flat = {
    jax.tree_util.keystr(k): np.asarray(v)
    for k, v in jax.tree_util.tree_leaves_with_path(want.params)
  }
  assert flat.keys() == got[0].keys()
  skipped = [key for key in flat if _gradient_free(key)]
  assert len(skipped) == 5, skipped  # 1 key bias + 2 heads x 2 layers
  for key, value in flat.items():
    if not _gradient_free(key):
      np.testing.assert_allclose(got[0][key], value, rtol=1e-5, atol=1e-5, err_msg=key)
  # ... and the two processes wrote one checkpoint together (step 2).
  assert sorted(os.listdir(os.path.join(workdir, "checkpoints"))) == ["2"]
