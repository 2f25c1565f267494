"""Checkpoints with orbax: the train state and the data iterator, saved together, async.

Layout: `<workdir>/checkpoints/<step>/{state,data}`; the resolved config is `config.json` beside
it (written by the loop), so a checkpoint directory is self-describing. Orbax writes each step
to a temporary directory and renames it when complete, so a crash mid-save never leaves a
half-written checkpoint that `latest_step` would pick.
"""

import json
import os

import grain
import jax
import ml_collections
import orbax.checkpoint as ocp

from sphere_jax import config as config_lib
from sphere_jax.train.state import TrainState

BEST_METRIC = "loss"  # lower is better: the smoothed training loss at save time


class Checkpointer:
  """Saves (state, data iterator) every `every` steps; keeps the last `keep` and the best."""

  def __init__(self, directory: str, *, every: int, keep: int, with_data: bool = True):
    self.directory = os.path.abspath(directory)
    self.with_data = with_data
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
      ),
    )

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def save(self, step: int, state: TrainState, data_iterator=None, *, metrics=None, force=False):
    args = {"state": ocp.args.StandardSave(state)}
    if self.with_data:
      args["data"] = grain.checkpoint.CheckpointSave(data_iterator)
    metrics = {BEST_METRIC: float("inf")} if metrics is None else metrics
    return self.manager.save(step, args=ocp.args.Composite(**args), metrics=metrics, force=force)

  def restore(self, abstract_state: TrainState, data_iterator=None, step: int | None = None):
    """Restores onto the shardings of `abstract_state` (ShapeDtypeStructs with shardings)."""
    step = self.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"no checkpoint in {self.directory}")
    args = {"state": ocp.args.StandardRestore(abstract_state)}
    if self.with_data and data_iterator is not None:
      args["data"] = grain.checkpoint.CheckpointRestore(data_iterator)
    try:
      restored = self.manager.restore(step, args=ocp.args.Composite(**args))
    except (ValueError, KeyError, TypeError) as e:
      raise ValueError(
        f"checkpoint {self.directory}/{step} does not match this config's model "
        f"(was it written by another config?): {e}"
      ) from e
    return restored["state"]

  def wait(self) -> None:
    self.manager.wait_until_finished()

  def close(self) -> None:
    self.manager.wait_until_finished()
    self.manager.close()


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
  with open(path) as f:
    saved = json.load(f)
  return ml_collections.ConfigDict(_laid_over(config_lib.default_config().to_dict(), saved))


def _laid_over(base: dict, saved: dict) -> dict:
  """`saved` laid over `base`, recursively: every saved value wins, missing ones come from base."""
  out = dict(base)
  for key, value in saved.items():
    nested = isinstance(value, dict) and isinstance(base.get(key), dict)
    out[key] = _laid_over(base[key], value) if nested else value
  return out
