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
not fit either, so there is no fallback).
"""

import gc
import json
import os
import re
import sys
import warnings

import grain
import jax
import ml_collections
import orbax.checkpoint as ocp

from sphere_jax import config as config_lib
from sphere_jax.train.state import TrainState

BEST_METRIC = "loss"  # lower is better: the smoothed training loss at save time

# The JSON files orbax and grain write into a step directory (checked before a restore, so a
# truncated one is named instead of surfacing as a JSON parse error deep inside orbax).
_JSON_NAMES = ("_CHECKPOINT_METADATA", "_METADATA", "_sharding")


class CheckpointError(RuntimeError):
  """A checkpoint could not be read; the message names the checkpoint and the file."""


class CheckpointMismatchError(ValueError):
  """A checkpoint read fine but its arrays do not fit the config's model."""


class CorruptCheckpointWarning(UserWarning):
  """The newest checkpoint is damaged; an older intact one is used instead."""


class Checkpointer:
  """Saves (state, data iterator) every `every` steps; keeps the last `keep` and the best."""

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
    ocp_policy = ocp.checkpoint_managers.preservation_policy
    policy = ocp_policy.AnyPreservationPolicy(
      [
        ocp_policy.LatestN(keep),
        # reverse=True sorts descending and keeps the tail: the lowest loss.
        ocp_policy.BestN(get_metric_fn=lambda m: m[BEST_METRIC], reverse=True, n=1),
      ]
    )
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

  def save(self, step: int, state: TrainState, data_iterator=None, *, metrics=None, force=False):
    args = {"state": ocp.args.StandardSave(state)}
    if self.with_data:
      args["data"] = grain.checkpoint.CheckpointSave(data_iterator)
    metrics = {BEST_METRIC: float("inf")} if metrics is None else metrics
    try:
      return self.manager.save(step, args=ocp.args.Composite(**args), metrics=metrics, force=force)
    except Exception as e:  # an earlier async write's failure surfaces here too
      raise CheckpointError(
        f"writing checkpoint {self.directory}/{step} failed: {_short(_root_cause(e))}"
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
    steps = [step] if step is not None else self.all_steps()[::-1]
    if not steps:
      raise FileNotFoundError(f"no checkpoint in {self.directory}")
    if step is not None and step not in self.all_steps():
      found = ", ".join(map(str, self.all_steps())) or "none"
      raise FileNotFoundError(f"no checkpoint {step} in {self.directory} (steps: {found})")
    damaged = []
    self.damaged_steps = []
    for candidate in steps:
      try:
        state = self._restore_step(candidate, abstract_state, data_iterator)
      except CheckpointError as e:
        if step is not None:
          raise
        damaged.append(str(e))
        self.damaged_steps.append(candidate)
        continue
      for message in damaged:
        warnings.warn(
          f"{message}; using the older checkpoint {self.directory}/{candidate} instead "
          "(the damaged one is kept)",
          CorruptCheckpointWarning,
          stacklevel=2,
        )
      self.restored_step = candidate
      return state
    raise CheckpointError("no checkpoint could be read:\n  " + "\n  ".join(damaged))

  def _restore_step(self, step: int, abstract_state, data_iterator):
    where = os.path.join(self.directory, str(step))
    _check_files(where)
    args = {"state": ocp.args.StandardRestore(abstract_state)}
    if self.with_data and data_iterator is not None:
      args["data"] = grain.checkpoint.CheckpointRestore(data_iterator)
    failure = None
    try:
      restored = self.manager.restore(step, args=ocp.args.Composite(**args))
    except (KeyError, TypeError) as e:
      failure = CheckpointMismatchError(_mismatch(where, e))
    except ValueError as e:
      root = _root_cause(e)
      if "not compatible with the stored shape" in str(e) or root is e:
        failure = CheckpointMismatchError(_mismatch(where, e))
      else:
        failure = CheckpointError(f"checkpoint {where} is damaged: {_short(root)}")
    except Exception as e:  # TensorStore raises bare Exceptions around the real (read) error
      failure = CheckpointError(f"checkpoint {where} is damaged: {_short(_root_cause(e))}")
    if failure is not None:
      # Raised outside the except blocks: the orbax error's frames (and its abandoned reads)
      # are freed here and finalised quietly, not printed at exit.
      collect_orbax_leftovers()
      raise failure
    return restored["state"]

  def wait(self) -> None:
    try:
      self.manager.wait_until_finished()
    except Exception as e:
      raise CheckpointError(
        f"writing a checkpoint into {self.directory} failed: {_short(_root_cause(e))}"
      ) from e

  def close(self) -> None:
    try:
      self.wait()
    finally:
      self.manager.close()


def is_orbax_leftover(unraisable) -> bool:
  """An unraisable error that a failed orbax restore leaves behind, and nothing else.

  When one array of a checkpoint fails to read, orbax abandons the other reads of the restore:
  their coroutines (`_read_array_index_and_device_put`) are finalised later, and TensorStore's
  completion callbacks find orbax's event loop closed ("RuntimeError: Event loop is closed"),
  each printed as "Exception ignored in ..." with a traceback, long after the real error.
  """
  error = unraisable.exc_value
  if isinstance(error, RuntimeError) and str(error) == "Event loop is closed":
    return True
  return "_read_array_index_and_device_put" in repr(unraisable.object)


def collect_orbax_leftovers() -> None:
  """Finalises a failed restore's abandoned reads now, without their noise (see above)."""
  previous = sys.unraisablehook

  def hook(unraisable):
    if not is_orbax_leftover(unraisable):
      previous(unraisable)

  sys.unraisablehook = hook
  try:
    gc.collect()
  finally:
    sys.unraisablehook = previous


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


def _check_files(where: str) -> None:
  """Raises CheckpointError naming the first empty file or unreadable JSON file of a step."""
  for folder, _, files in os.walk(where):
    for name in sorted(files):
      path = os.path.join(folder, name)
      if os.path.getsize(path) == 0 and name != "commit_success.txt":
        raise CheckpointError(f"checkpoint {where} is damaged: {path} is empty")
      is_json = name in _JSON_NAMES or name.endswith(".json")
      if is_json or os.path.basename(folder) == "array_metadatas":
        try:
          with open(path) as f:
            json.load(f)
        except (OSError, ValueError) as e:
          raise CheckpointError(
            f"checkpoint {where} is damaged: {path} does not read as JSON ({e})"
          ) from None


def _root_cause(e: BaseException) -> BaseException:
  seen = {id(e)}
  while (e.__cause__ or e.__context__) is not None and id(e.__cause__ or e.__context__) not in seen:
    e = e.__cause__ or e.__context__
    seen.add(id(e))
  return e


def _short(e: BaseException) -> str:
  """One line of an error: TensorStore's messages append a full JSON spec after the cause."""
  text = str(e).split(" See full TensorStore details")[0].split("\n")[0]
  return re.sub(r"\s+", " ", text)[:400]


def _mismatch(where: str, e: BaseException) -> str:
  return (
    f"checkpoint {where} does not match this config's model (was it written by another "
    f"config?): {_short(e)}"
  )


def abstract_like(state: TrainState, sharding) -> TrainState:
  """ShapeDtypeStructs of `state` placed with `sharding`, the target of a restore."""
  return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), state)


def write_config(config: ml_collections.ConfigDict, workdir: str) -> str:
  """Writes the resolved config as JSON beside the checkpoints; returns its path."""
  os.makedirs(workdir, exist_ok=True)
  path = os.path.join(workdir, "config.json")
  tmp = path + ".tmp"
  with open(tmp, "w") as f:
    f.write(config.to_json_best_effort(indent=2, sort_keys=True))
  os.replace(tmp, path)
  return path


def read_config(workdir: str) -> ml_collections.ConfigDict:
  """The config a workdir was trained with (tuples come back as lists; models accept both).

  Fields added to the schema after the run was written take their defaults, so older workdirs
  still load: those of layers default to what older code built (`model.tsnet.head_mlp`,
  `model.nocs_head`, `model.class_embedding`), and `model.pos_embed_init` only sets a starting
  value that the restored parameters replace.
  """
  path = os.path.join(workdir, "config.json")
  if not os.path.exists(path):
    raise FileNotFoundError(f"{path} not found: is {workdir} a sphere-jax training workdir?")
  try:
    with open(path) as f:
      saved = json.load(f)
  except ValueError as e:
    raise ValueError(f"{path} does not read as JSON: {e}") from None
  if not isinstance(saved, dict):
    raise ValueError(f"{path}: expected a JSON object, found {type(saved).__name__}")
  return ml_collections.ConfigDict(_laid_over(config_lib.default_config().to_dict(), saved))


def _laid_over(base: dict, saved: dict) -> dict:
  """`saved` laid over `base`, recursively: every saved value wins, missing ones come from base."""
  out = dict(base)
  for key, value in saved.items():
    nested = isinstance(value, dict) and isinstance(base.get(key), dict)
    out[key] = _laid_over(base[key], value) if nested else value
  return out
