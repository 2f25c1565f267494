"""The feed test of train.loop: the real training loop, its data workers and prefetch, with the
model's step replaced by a trivial consumer.

What is deterministic is asserted: every batch reaches the step complete (fixed shapes, no
placeholder), in the stream's order (the batches a direct, worker-less iteration of the same
dataset yields), and the loop counts, logs and checkpoints as usual. The rate the loader
sustained is printed (pytest -s), never asserted: rates are benchmark output
(benchmarks/bench_pipeline.py).
"""

import json
import os
import time

import jax.numpy as jnp
import numpy as np
import train_worker

from sphere_jax.data import datasets
from sphere_jax.train import loop
from sphere_jax.train import step as step_lib


def test_the_loop_feeds_every_batch_complete_and_in_order(tmp_path, monkeypatch):
  root = train_worker.synthetic_root(str(tmp_path))
  config = train_worker.tiny_config(root, str(tmp_path / "run"), num_steps=12, log_every=4)
  config.train.checkpoint_every = 6
  config.data.num_workers = 1  # a spawned grain worker with its prefetch buffer
  seen, stamps = [], []

  def trivial_step_factory(model_def, optimizer, config, **_):
    def consume(state, batch):
      seen.append([np.asarray(x) for x in batch])
      stamps.append(time.perf_counter())
      return state.replace(step=state.step + 1), {"loss": jnp.float32(len(seen))}

    return consume

  monkeypatch.setattr(step_lib, "make_train_step", trivial_step_factory)
  loop.train(config, config.workdir, progress=False)

  direct = config.copy_and_resolve_references()
  direct.data.num_workers = 0
  it = iter(datasets.train_dataset(direct, batch_size=config.train.batch_size))
  want = [next(it) for _ in range(config.train.num_steps)]
  it.close()
  b, n, s = config.train.batch_size, config.data.num_points, config.model.crop_size
  assert len(seen) == config.train.num_steps
  for k, (got, expected) in enumerate(zip(seen, want)):
    assert got[0].shape == (b, n, 3) and got[3].shape == (b, s, s, 3), k  # points, image
    for x, y in zip(got, expected):
      np.testing.assert_array_equal(x, y, err_msg=f"batch {k}")
  with open(os.path.join(config.workdir, "metrics.jsonl")) as f:
    steps = [json.loads(line)["step"] for line in f]
  assert steps == [4, 8, 12]
  assert sorted(os.listdir(os.path.join(config.workdir, "checkpoints"))) == ["12", "6"]
  rate = (len(stamps) - 2) * b / (stamps[-1] - stamps[1])
  print(f"\nloader, 1 worker, trivial consumer: {rate:.0f} samples/s (batches 3..{len(stamps)})")
