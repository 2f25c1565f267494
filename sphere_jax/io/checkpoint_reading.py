"""Reading orbax checkpoints: damage checks, the errors, the fallback to an older step, and the
model's weights alone.

Training (`train/checkpoint.py`, which saves and resumes the whole train state) and
inference (`sphere_jax/inference/predictor.py`, which needs only the weights) share this module, so
inference builds no optimizer and reads no Adam moments: `restore_weights` restores the
`params`, `frozen` and `batch_stats` entries of the saved `TrainState` with orbax's partial
restore (`PyTreeRestore(partial_restore=True)`: the saved tree's other entries are never read).

Damage after the fact (a truncated or corrupt file): without an explicit step the newest
checkpoint that reads is used, with a warning naming each damaged one and the file that failed
(nothing is deleted); with an explicit step, `CheckpointError` names that file. A checkpoint
that reads but holds other shapes than the config's model raises `CheckpointMismatchError` (an
older checkpoint of the same run would not fit either, so there is no fallback).
"""

import gc
import json
import os
import re
import sys
import warnings
from collections.abc import Callable
from typing import Any

import jax
import orbax.checkpoint as ocp
from etils import epath

# The JSON files orbax and grain write into a step directory (checked before a restore, so a
# truncated one is named instead of surfacing as a JSON parse error deep inside orbax).
_JSON_NAMES = ("_CHECKPOINT_METADATA", "_METADATA", "_sharding")

# The entries of the saved TrainState that rebuild the model (train/state.py).
WEIGHT_ENTRIES = ("params", "frozen", "batch_stats")


class CheckpointError(RuntimeError):
  """A checkpoint could not be read; the message names the checkpoint and the file."""


class CheckpointMismatchError(ValueError):
  """A checkpoint read fine but its arrays do not fit the config's model."""


class CorruptCheckpointWarning(UserWarning):
  """The newest checkpoint is damaged; an older intact one is used instead."""


def step_folders(directory: str) -> list[int]:
  """The finished steps under `directory`, ascending (orbax renames a step's temporary folder
  to the bare number only once it is complete, so a number is a finished save)."""
  if not os.path.isdir(directory):
    return []
  return sorted(int(name) for name in os.listdir(directory) if name.isdigit())


def newest_readable(
  directory: str, all_steps: list[int], step: int | None, read: Callable[[int], Any]
) -> tuple[Any, int, list[int]]:
  """`read(step)` of the given step, or of the newest that reads.

  Args:
    directory: the checkpoints folder (for messages).
    all_steps: its finished steps, ascending.
    step: this step only (CheckpointError if it does not read); None: newest first, warning
      (CorruptCheckpointWarning) about each newer damaged one.
    read: restores one step; raises CheckpointError when the step is damaged.

  Returns:
    (what `read` returned, the step it came from, the newer damaged steps skipped).
  """
  if step is not None and step not in all_steps:
    found = ", ".join(map(str, all_steps)) or "none"
    raise FileNotFoundError(f"no checkpoint {step} in {directory} (steps: {found})")
  steps = [step] if step is not None else all_steps[::-1]
  if not steps:
    raise FileNotFoundError(f"no checkpoint in {directory}")
  damaged, damaged_steps = [], []
  for candidate in steps:
    try:
      value = read(candidate)
    except CheckpointError as e:
      if step is not None:
        raise
      damaged.append(str(e))
      damaged_steps.append(candidate)
      continue
    for message in damaged:
      warnings.warn(
        f"{message}; using the older checkpoint {directory}/{candidate} instead "
        "(the damaged one is kept)",
        CorruptCheckpointWarning,
        stacklevel=3,
      )
    return value, candidate, damaged_steps
  raise CheckpointError("no checkpoint could be read:\n  " + "\n  ".join(damaged))


def guarded_restore(where: str, restore: Callable[[], Any]) -> Any:
  """`restore()` of the checkpoint folder `where`, its failures sorted into our two errors.

  A tree or shape that does not fit is CheckpointMismatchError; anything else that fails to
  read (truncated files, TensorStore errors) is CheckpointError naming the file.
  """
  check_files(where)
  failure = None
  try:
    return restore()
  except (KeyError, TypeError) as e:
    failure = CheckpointMismatchError(_mismatch(where, e))
  except ValueError as e:
    root = root_cause(e)
    if "not compatible with the stored shape" in str(e) or root is e:
      failure = CheckpointMismatchError(_mismatch(where, e))
    else:
      failure = CheckpointError(f"checkpoint {where} is damaged: {short(root)}")
  except Exception as e:  # TensorStore raises bare Exceptions around the real (read) error
    failure = CheckpointError(f"checkpoint {where} is damaged: {short(root_cause(e))}")
  # Raised outside the except blocks: the orbax error's frames (and its abandoned reads) are
  # freed here and finalised quietly, not printed at exit.
  collect_orbax_leftovers()
  raise failure


def restore_weights(checkpoints: str, abstract: dict, step: int | None = None):
  """The weights of a training checkpoint, and nothing else of it.

  Args:
    checkpoints: `<workdir>/checkpoints`.
    abstract: {'params': ..., 'frozen': ..., 'batch_stats': ...} of ShapeDtypeStructs with
      shardings (the target shapes, e.g. of `nnx.eval_shape` of the config's model).
    step: this checkpoint (default: the newest that reads).

  Returns:
    (the dict of restored arrays, the step it came from).
  """
  if set(abstract) != set(WEIGHT_ENTRIES):
    raise ValueError(f"restore_weights: expected entries {WEIGHT_ENTRIES}, got {sorted(abstract)}")
  directory = os.path.abspath(checkpoints)
  args = ocp.args.PyTreeRestore(
    item=abstract,
    restore_args=ocp.checkpoint_utils.construct_restore_args(abstract),
    partial_restore=True,
  )

  def read(candidate: int):
    where = os.path.join(directory, str(candidate))
    state = os.path.join(where, "state")

    def restore():
      # A partial restore leaves an entry missing on disk as its ShapeDtypeStruct, silently:
      # compare the two trees' paths first and name the difference.
      saved = ocp.PyTreeCheckpointHandler().metadata(epath.Path(state)).tree
      _check_same_paths(abstract, {name: saved.get(name, {}) for name in WEIGHT_ENTRIES})
      with ocp.Checkpointer(ocp.PyTreeCheckpointHandler()) as reader:
        return reader.restore(state, args)

    return guarded_restore(where, restore)

  weights, found, _ = newest_readable(directory, step_folders(directory), step, read)
  return weights, found


def _paths(tree) -> set[str]:
  """Leaf paths as 'a/0/b/value': NNX's int keys and `.value` attributes spelt as orbax saves
  them (string keys, a 'value' entry)."""

  def name(key) -> str:
    for attr in ("key", "name", "idx"):
      if hasattr(key, attr):
        return str(getattr(key, attr))
    return str(key)

  leaves = jax.tree_util.tree_leaves_with_path(tree, is_leaf=lambda x: x is None)
  return {"/".join(name(k) for k in path) for path, _ in leaves}


def _check_same_paths(abstract, saved) -> None:
  missing, unexpected = (
    sorted(_paths(abstract) - _paths(saved)),
    sorted(_paths(saved) - _paths(abstract)),
  )
  if missing or unexpected:
    raise CheckpointMismatchError(
      f"{len(missing)} weights of the model are not in it (e.g. {missing[:3]}), "
      f"{len(unexpected)} of its weights are not in the model (e.g. {unexpected[:3]})"
    )


def abstract_like(tree, sharding):
  """ShapeDtypeStructs of `tree` placed with `sharding`, the target of a restore."""
  return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), tree)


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


_UNAWAITED_READ = r"coroutine '(.*\.)?_read_array_index_and_device_put' was never awaited"


def collect_orbax_leftovers() -> None:
  """Finalises a failed restore's abandoned reads now, without their noise (see above)."""
  previous = sys.unraisablehook

  def hook(unraisable):
    if not is_orbax_leftover(unraisable):
      previous(unraisable)

  sys.unraisablehook = hook
  try:
    # A read abandoned before it started is finalised unawaited: Python warns about it
    # ("coroutine ... was never awaited"), the same leftover in another form.
    with warnings.catch_warnings():
      warnings.filterwarnings("ignore", _UNAWAITED_READ, RuntimeWarning)
      gc.collect()
  finally:
    sys.unraisablehook = previous


def check_files(where: str) -> None:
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


def root_cause(e: BaseException) -> BaseException:
  seen = {id(e)}
  while (e.__cause__ or e.__context__) is not None and id(e.__cause__ or e.__context__) not in seen:
    e = e.__cause__ or e.__context__
    seen.add(id(e))
  return e


def short(e: BaseException) -> str:
  """One line of an error: TensorStore's messages append a full JSON spec after the cause."""
  text = str(e).split(" See full TensorStore details")[0].split("\n")[0]
  return re.sub(r"\s+", " ", text)[:400]


def _mismatch(where: str, e: BaseException) -> str:
  return (
    f"checkpoint {where} does not match this config's model (was it written by another "
    f"config?): {short(e)}"
  )
