"""Checkpoints with orbax: the train state and the data iterator, saved together, async.

Layout: `<workdir>/checkpoints/<step>/{state,data}`; the resolved config is `config.json` beside
it (written by the loop once a resume has succeeded), so a checkpoint directory is
self-describing. Orbax writes each step to a temporary directory and renames it when complete,
so a crash mid-save never leaves a half-written checkpoint that `latest_step` would pick.

Damage after the fact (a truncated or corrupt file) is another matter: `restore()` without a
step falls back from the newest checkpoint to the newest one that reads, with a warning naming
the damaged one and the file that failed (nothing is ever deleted); with an explicit step it
raises `CheckpointError` naming that file. A checkpoint that reads but holds other shapes than
the config's model raises `CheckpointMismatchError` (an older checkpoint of the same run would
not fit either, so there is no fallback). The reading side (those checks, errors and the
fallback) is `sphere_jax/io/checkpoint_reading.py`, shared with inference's weights-only restore.
"""

import os

import grain
import jax
import orbax.checkpoint as ocp

# Reading (damage checks, errors, the fallback to an older step) is shared with inference,
# which restores the weights alone; the names stay importable from here.
from sphere_jax.io.checkpoint_reading import (
  CheckpointError,
  guarded_restore,
  newest_readable,
  root_cause,
  short,
)
from sphere_jax.io.checkpoint_reading import CheckpointMismatchError as CheckpointMismatchError
from sphere_jax.io.checkpoint_reading import CorruptCheckpointWarning as CorruptCheckpointWarning
from sphere_jax.io.checkpoint_reading import is_orbax_leftover as is_orbax_leftover
from sphere_jax.train.state import TrainState


class Checkpointer:
  """Saves (state, data iterator) every `every` steps; keeps the last `keep`, no "best".

  There is no best checkpoint: the only number at save time is the smoothed training loss,
  which is not a held-out metric, and a save off the log interval has none at all. Pick a
  checkpoint by evaluating it (`python evaluate.py --workdir W --step S`).
  """

  def __init__(
    self,
    directory: str,
    *,
    every: int,
    keep: int,
    with_data: bool = True,
    read_only: bool = False,
  ):
    self.directory = os.path.abspath(directory)
    self.with_data = with_data
    self.restored_step: int | None = None
    self.damaged_steps: list[int] = []  # newer checkpoints the last restore() skipped
    policy = ocp.checkpoint_managers.preservation_policy.LatestN(keep)
    names = ("state", "data") if with_data else ("state",)
    self.manager = ocp.CheckpointManager(
      self.directory,
      item_names=names,
      options=ocp.CheckpointManagerOptions(
        save_interval_steps=every,
        preservation_policy=policy,
        enable_async_checkpointing=True,
        read_only=read_only,
        create=not read_only,
      ),
    )

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def all_steps(self) -> list[int]:
    return sorted(self.manager.all_steps())

  def save(self, step: int, state: TrainState, data_iterator=None, *, force=False):
    """Saves at a multiple of `every` (or any step with `force`); returns whether it did."""
    args = {"state": ocp.args.StandardSave(state)}
    if self.with_data:
      args["data"] = grain.checkpoint.CheckpointSave(data_iterator)
    try:
      return self.manager.save(step, args=ocp.args.Composite(**args), force=force)
    except Exception as e:  # an earlier async write's failure surfaces here too
      raise CheckpointError(
        f"writing checkpoint {self.directory}/{step} failed: {short(root_cause(e))}"
      ) from e

  def restore(self, abstract_state: TrainState, data_iterator=None, step: int | None = None):
    """Restores onto the shardings of `abstract_state` (ShapeDtypeStructs with shardings).

    Args:
      abstract_state: the target tree (`abstract_like`).
      data_iterator: a fresh iterator of the same dataset, set to the saved position.
      step: this checkpoint only (CheckpointError if it does not read); None: the newest that
        reads, warning about each newer damaged one.

    Returns:
      The restored state; `self.restored_step` is the step it came from.
    """
    read = lambda candidate: self._restore_step(candidate, abstract_state, data_iterator)
    state, self.restored_step, self.damaged_steps = newest_readable(
      self.directory, self.all_steps(), step, read
    )
    return state

  def _restore_step(self, step: int, abstract_state, data_iterator):
    where = os.path.join(self.directory, str(step))
    args = {"state": ocp.args.StandardRestore(abstract_state)}
    if self.with_data and data_iterator is not None:
      args["data"] = grain.checkpoint.CheckpointRestore(data_iterator)
    restored = guarded_restore(
      where, lambda: self.manager.restore(step, args=ocp.args.Composite(**args))
    )
    return restored["state"]

  def wait(self) -> None:
    try:
      self.manager.wait_until_finished()
    except Exception as e:
      raise CheckpointError(
        f"writing a checkpoint into {self.directory} failed: {short(root_cause(e))}"
      ) from e

  def close(self) -> None:
    try:
      self.wait()
    finally:
      self.manager.close()


def set_aside(checkpoints: str, steps: list[int]) -> list[str]:
  """Moves damaged step folders to `<workdir>/damaged_checkpoints/` (kept, never deleted).

  A resumed run writes those steps again; orbax would otherwise skip a step whose folder
  exists, keeping the damaged one in the run's place. Returns the new paths.
  """
  aside = os.path.join(os.path.dirname(os.path.abspath(checkpoints)), "damaged_checkpoints")
  moved = []
  for step in steps:
    target, k = os.path.join(aside, str(step)), 1
    while os.path.exists(target):
      target, k = os.path.join(aside, f"{step}.{k}"), k + 1
    os.makedirs(aside, exist_ok=True)
    os.replace(os.path.join(checkpoints, str(step)), target)
    moved.append(target)
  return moved


def abstract_like(state: TrainState, sharding) -> TrainState:
  """ShapeDtypeStructs of `state` placed with `sharding`, the target of a restore."""
  return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), state)
