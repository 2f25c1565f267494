"""The canonical training loop: mesh, data, model, checkpoints, then the steps.

`train(config, workdir)` is all `train.py` calls. Sections, in order:
  1. Set up: multi-host join, the ('data',) mesh, the workdir and its resolved config.
  2. Input pipeline: this process's shard of the (mixed, augmented) training stream.
  3. Model, optimizer and train state, replicated over the mesh.
  4. Checkpoints: resume (state + data iterator) if asked and present.
  5. The loop: jitted steps, logging (tqdm, metrics.jsonl, curves.png), periodic async saves,
     and the non-finite guard (the run stops at the first bad step, naming it and the loss
     term; checkpoints on disk all predate it).
"""

import logging
import os
import time

import jax
import ml_collections
import numpy as np
from tqdm import tqdm

from sphere_jax.data import datasets
from sphere_jax.train import checkpoint as ckpt_lib
from sphere_jax.train import parallel
from sphere_jax.train import state as state_lib
from sphere_jax.train import step as step_lib
from sphere_jax.train.metrics_log import MetricsLog


class NonFiniteLossError(RuntimeError):
  """Raised when a step produced a non-finite loss or gradient."""

  def __init__(self, step: int, terms: list[str], checkpoint_step: int | None):
    self.step, self.terms, self.checkpoint_step = step, terms, checkpoint_step
    kept = (
      f"the last good checkpoint is step {checkpoint_step}"
      if checkpoint_step is not None
      else "no checkpoint had been written yet"
    )
    super().__init__(
      f"non-finite {' and '.join(terms)} loss at step {step}; training stopped, {kept}"
    )


def train(
  config: ml_collections.ConfigDict,
  workdir: str,
  *,
  resume: bool = False,
  stop_after: int | None = None,
  progress: bool = True,
) -> state_lib.TrainState:
  """Trains `config` in `workdir`; returns the final (replicated) train state.

  Args:
    config: the resolved config (`sphere_jax.config.default_config()` and overrides).
    workdir: checkpoints, metrics.jsonl, curves.png and config.json go here.
    resume: continue from the latest checkpoint in `workdir` (state and data iterator).
    stop_after: stop after this many steps of this invocation (tests: simulated crashes).
    progress: show the tqdm bar.
  """
  ######## 1. Set up ########
  parallel.maybe_initialize_distributed()
  mesh = parallel.make_mesh()
  is_lead = jax.process_index() == 0
  local_batch = parallel.check_batch_size(config.train.batch_size, mesh)
  if is_lead:
    ckpt_lib.write_config(config, workdir)
  tc = config.train

  ######## 2. Input pipeline ########
  data_iter = iter(
    datasets.train_dataset(
      config,
      batch_size=local_batch,
      shard_index=jax.process_index(),
      shard_count=jax.process_count(),
    )
  )

  ######## 3. Model, optimizer, state ########
  model = state_lib.build_model(config)
  model_def, state, optimizer = state_lib.create_train_state(config, model)
  del model
  state = parallel.replicate(state, mesh)
  train_step = step_lib.make_train_step(model_def, optimizer, config)

  ######## 4. Checkpoints ########
  checkpointer = ckpt_lib.Checkpointer(
    os.path.join(workdir, "checkpoints"), every=tc.checkpoint_every, keep=tc.keep_checkpoints
  )
  start = 0
  if resume and checkpointer.latest_step() is not None:
    abstract = ckpt_lib.abstract_like(state, parallel.replicated(mesh))
    state = checkpointer.restore(abstract, data_iter)
    start = int(state.step)
    logging.info("resumed from step %d", start)
  log = MetricsLog(workdir, resume_step=start if resume else None, enabled=is_lead)
  schedule = state_lib.warmup_cosine_schedule(tc)

  ######## 5. Loop ########
  end = tc.num_steps if stop_after is None else min(tc.num_steps, start + stop_after)
  bar = tqdm(total=end, initial=start, disable=not (progress and is_lead), dynamic_ncols=True)
  window, window_start, t0 = [], start, time.perf_counter()
  try:
    for step in range(start, end):
      batch = parallel.shard_batch(next(data_iter), mesh)
      state, metrics = train_step(state, batch)
      window.append(metrics)
      done = step + 1
      if done % tc.log_every == 0 or done == end:
        _check_finite(state, checkpointer)
        means = {k: float(np.mean([m[k] for m in jax.device_get(window)])) for k in window[0]}
        rate = (done - window_start) / (time.perf_counter() - t0)
        means.update(learning_rate=float(schedule(step)), steps_per_sec=rate)
        log.write(done, means)
        bar.set_postfix(
          loss=f"{means['loss']:.4f}", lr=f"{means['learning_rate']:.2e}", steps_s=f"{rate:.2f}"
        )
        window, window_start, t0 = [], done, time.perf_counter()
        if done % tc.checkpoint_every == 0 or done == end:
          # The final step is saved even off the save interval (orbax would skip it).
          final = done == tc.num_steps
          checkpointer.save(done, state, data_iter, metrics={"loss": means["loss"]}, force=final)
      elif done % tc.checkpoint_every == 0:
        _check_finite(state, checkpointer)
        checkpointer.save(done, state, data_iter)
      bar.update(1)
  finally:
    bar.close()
    checkpointer.close()
    log.plot()
  return state


def _check_finite(state: state_lib.TrainState, checkpointer: ckpt_lib.Checkpointer) -> None:
  bad_step = int(state.first_bad_step)
  if bad_step >= 0:
    checkpointer.wait()
    raise NonFiniteLossError(
      bad_step, step_lib.bad_terms_names(int(state.bad_terms)), checkpointer.latest_step()
    )
