"""The canonical training loop: mesh, data, model, checkpoints, then the steps.

`train(config, workdir)` is all `train.py` calls. Sections, in order:
  1. Set up: multi-host join, the ('data',) mesh.
  2. Input pipeline: this process's shard of the (mixed, augmented) training stream.
  3. Model, optimizer and train state, replicated over the mesh.
  4. Checkpoints: resume (state + data iterator) if asked and present. Only then is anything
     written into the workdir (config.json, metrics.jsonl): a resume that fails (another
     config's model, every checkpoint damaged) leaves the workdir as it found it. A fresh
     rotation-only run (`train.ts_from`) takes its frozen t/s network from that workdir here.
  5. The loop: jitted steps, logging (one progress bar with the latest scalars, metrics.jsonl,
     TensorBoard events unless train.tensorboard is off, curves.png), periodic async saves,
     and the non-finite guard (the run stops at the first bad step, naming it and the loss
     term; checkpoints on disk all predate it).

Steps are counted as metrics.jsonl counts them: "step N" is the state after N updates, so the
N-th batch is step N everywhere (the log, the checkpoints' names, the non-finite message).
The first error is the one raised: a failure while closing (a final checkpoint, curves.png)
after an error never replaces it.
"""

import os
import time

import jax
import ml_collections
import numpy as np

from sphere_jax import config as config_lib
from sphere_jax import logs
from sphere_jax import progress as progress_lib
from sphere_jax.data import datasets
from sphere_jax.data.formats import labels
from sphere_jax.io import atomic_write, checkpoint_reading
from sphere_jax.models import image_features
from sphere_jax.train import checkpoint as ckpt_lib
from sphere_jax.train import parallel, shared_ts
from sphere_jax.train import state as state_lib
from sphere_jax.train import step as step_lib
from sphere_jax.train.metrics_log import MetricsLog

# The scalars beside the progress bar (metrics.jsonl name -> shown name); every metric goes to
# metrics.jsonl (and TensorBoard), these are the ones worth watching live.
BAR_SCALARS = {"loss": "loss", "corr": "corr", "t": "t", "s": "s", "learning_rate": "lr"}


class NonFiniteLossError(RuntimeError):
  """Raised when a step produced a non-finite loss or gradient.

  `step` counts as metrics.jsonl does: the update of the step-th batch (1-based) was the bad one.
  """

  def __init__(self, step: int, terms: list[str], checkpoint_step: int | None):
    self.step, self.terms, self.checkpoint_step = step, terms, checkpoint_step
    kept = (
      f"the last good checkpoint is step {checkpoint_step}"
      if checkpoint_step is not None
      else "no checkpoint had been written yet"
    )
    what = "gradient" if terms == ["gradient"] else f"{' and '.join(terms)} loss"
    super().__init__(
      f"non-finite {what} at step {step} (the update of batch {step}, counted as in "
      f"metrics.jsonl); training stopped, the parameters are those of step {step - 1} and "
      f"{kept}"
    )


def train(
  config: ml_collections.ConfigDict,
  workdir: str,
  *,
  resume: bool = False,
  step: int | None = None,
  stop_after: int | None = None,
  progress: bool = True,
) -> state_lib.TrainState:
  """Trains `config` in `workdir`; returns the final (replicated) train state.

  Args:
    config: the resolved config (`sphere_jax.config.default_config()` and overrides).
    workdir: checkpoints, metrics.jsonl, curves.png and config.json go here.
    resume: continue from the latest intact checkpoint in `workdir` (state and data iterator).
    step: resume from this checkpoint step instead (CheckpointError if it does not read).
    stop_after: stop after this many steps of this invocation (tests: simulated crashes).
    progress: show the progress bar (plain lines where stderr is not a terminal).
  """
  ######## 1. Set up ########
  if state_lib.builds_rotation(config):  # a t/s-only run (train.stage='ts') builds no DINOv2
    image_features.require_pretrained(config)  # before any work: never silently random DINOv2
  parallel.maybe_initialize_distributed()
  mesh = parallel.make_mesh()
  is_lead = jax.process_index() == 0
  local_batch = parallel.check_batch_size(config.train.batch_size, mesh)
  tc = config.train

  ######## 2. Input pipeline ########
  sources = datasets.train_sources(config)  # every label read and checked here
  bad_labels, repaired = datasets.label_report(sources[0])
  data_iter = iter(
    datasets.train_dataset(
      config,
      batch_size=local_batch,
      shard_index=jax.process_index(),
      shard_count=jax.process_count(),
      sources=sources,
    )
  )

  checkpointer = None
  try:
    ######## 3. Model, optimizer, state ########
    model = state_lib.build_model(config)
    model_def, state, optimizer = state_lib.create_train_state(config, model)
    del model
    state = parallel.replicate(state, mesh)
    train_step = step_lib.make_train_step(model_def, optimizer, config)

    ######## 4. Checkpoints ########
    checkpoints = os.path.join(workdir, "checkpoints")
    resuming = resume and os.path.isdir(checkpoints)
    # A resume opens the manager read-only (no directory created) until the restore succeeded.
    checkpointer = _checkpointer(checkpoints, tc, read_only=resuming)
    start = 0
    if resuming and (step is not None or checkpointer.latest_step() is not None):
      abstract = ckpt_lib.abstract_like(state, parallel.replicated(mesh))
      state = checkpointer.restore(abstract, data_iter, step=step)
      start = int(state.step)
      if is_lead:
        print(f"resumed from {checkpoints}/{checkpointer.restored_step} (step {start})")
    elif step is not None:
      raise FileNotFoundError(f"--step {step}: no checkpoints in {checkpoints}")
    elif shared_ts.source_of(config):  # a fresh rotation-only run: ts_from's frozen t/s net
      ts_params, ts_stats, ts_record = shared_ts.load_ts(config, workdir)
      state = parallel.replicate(shared_ts.with_ts(state, ts_params, ts_stats), mesh)
      if is_lead:
        shared_ts.write_record(workdir, ts_record)
        print(f"t/s network from {ts_record['ts_from']} step {ts_record['step']} (frozen)")
    if resuming:
      checkpointer.close()
      if is_lead and checkpointer.damaged_steps:
        for path in ckpt_lib.set_aside(checkpoints, checkpointer.damaged_steps):
          print(f"moved the damaged checkpoint to {path} (this run writes its step again)")
      checkpointer = _checkpointer(checkpoints, tc, read_only=False)
    if is_lead:
      config_lib.write_config(config, workdir)
      _report_labels(workdir, bad_labels, repaired)
    log = MetricsLog(
      workdir,
      resume_step=start if resume else None,
      enabled=is_lead,
      tensorboard=bool(tc.get("tensorboard", True)),
      hyperparameters=config,
    )
  except BaseException:
    _close_quietly(*(x for x in (checkpointer, data_iter) if x is not None))
    raise
  schedule = state_lib.warmup_cosine_schedule(tc)

  ######## 5. Loop ########
  end = tc.num_steps if stop_after is None else min(tc.num_steps, start + stop_after)
  bar = progress_lib.Progress(
    end, initial=start, desc="train", unit="step", enabled=progress and is_lead
  )
  window, window_start, t0 = [], start, time.perf_counter()
  failed, completed = False, start

  def where_it_stopped() -> str:  # an interrupt's note, once the checkpoint in flight is on disk
    saved = checkpoint_reading.step_folders(checkpoints)
    last = f"the last checkpoint is step {saved[-1]}" if saved else "no checkpoint was written"
    return f"at step {completed}; {last}"

  with logs.interrupt_note(where_it_stopped):
    try:
      for index in range(start, end):
        batch = parallel.shard_batch(next(data_iter), mesh)
        state, metrics = train_step(state, batch)
        window.append(metrics)
        done = completed = index + 1
        if done % tc.log_every == 0 or done == end:
          _check_finite(state, checkpointer)
          means = {k: float(np.mean([m[k] for m in jax.device_get(window)])) for k in window[0]}
          rate = (done - window_start) / (time.perf_counter() - t0)
          means.update(learning_rate=float(schedule(index)), steps_per_sec=rate)
          log.write(done, means)
          bar.set_scalars(done, {v: means[k] for k, v in BAR_SCALARS.items() if k in means})
          window, window_start, t0 = [], done, time.perf_counter()
          if done % tc.checkpoint_every == 0 or done == end:
            # The final step is saved even off the save interval (orbax would skip it).
            final = done == tc.num_steps
            checkpointer.save(done, state, data_iter, force=final)
        elif done % tc.checkpoint_every == 0:
          _check_finite(state, checkpointer)
          checkpointer.save(done, state, data_iter)
        bar.update(1)
    except BaseException:
      failed = True
      raise
    finally:
      bar.close()
      _finish(checkpointer, data_iter, log, failed)
  return state


def _report_labels(workdir: str, bad: list[str], repaired: list[str]) -> None:
  """The label summary line, and the skipped files (--skip_bad_labels) in the workdir."""
  path = os.path.join(workdir, datasets.SKIPPED_LABELS)
  if bad:
    atomic_write.write_text(path, "".join(line.replace("\n", " ") + "\n" for line in bad))
  elif os.path.exists(path):
    os.remove(path)  # a resume whose labels were fixed
  if bad or repaired:
    print(
      f"labels: {len(repaired)} rotations within {labels.REPAIR_ATOL:g} of orthonormal "
      f"re-orthonormalised; {len(bad)} bad label files skipped"
      + (f" (listed in {path})" if bad else "")
    )


def _checkpointer(directory: str, tc, *, read_only: bool) -> ckpt_lib.Checkpointer:
  return ckpt_lib.Checkpointer(
    directory, every=tc.checkpoint_every, keep=tc.keep_checkpoints, read_only=read_only
  )


def _close_quietly(*things) -> None:
  """Closes after an error: that error is the one to report, not a second one from here."""
  for thing in things:
    try:
      thing.close()
    except Exception:  # noqa: BLE001 (an earlier error is already propagating)
      pass


def _finish(checkpointer, data_iter, log: MetricsLog, failed: bool) -> None:
  """Waits for the last checkpoint, closes the data workers, plots the curves (curves.png and
  their TensorBoard image), then closes the event file.

  After a failure every step is best-effort and silent (the original error propagates). After
  success the checkpoint's error is raised (a lost final checkpoint must be seen); curves.png is
  a convenience, so its failure is a one-line warning.
  """
  if failed:
    _close_quietly(checkpointer, data_iter)
    try:
      log.plot()
    except Exception:  # noqa: BLE001
      pass
    _close_quietly(log)
    return
  try:
    checkpointer.close()
  except BaseException:
    _close_quietly(data_iter, log)
    raise
  _close_quietly(data_iter)
  try:
    log.plot()
  except OSError as e:
    print(f"warning: could not write {log.plot_path}: {e}")
  finally:
    _close_quietly(log)  # the TensorBoard file: its last events flushed here


def _check_finite(state: state_lib.TrainState, checkpointer: ckpt_lib.Checkpointer) -> None:
  bad_step = int(state.first_bad_step)  # state.step before the bad update: 0-based
  if bad_step >= 0:
    checkpointer.wait()
    raise NonFiniteLossError(
      bad_step + 1, step_lib.bad_terms_names(int(state.bad_terms)), checkpointer.latest_step()
    )
