"""Rotation-only training: a frozen translation/size network taken from another workdir.

`train.ts_from = WORKDIR` makes a run train the rotation network alone. The t/s network
(parameters and BatchNorm statistics under the `ts` path of `PoseModel`) starts as WORKDIR's
final checkpoint has it and stays frozen: the train step runs no t/s forward and has no t/s
loss (`step.compute_losses`), and the optimizer holds no state for it (`freeze_ts`: optax's
`multi_transform` with `set_to_zero` on the `ts` subtree). Checkpoints still carry the t/s
weights in `TrainState.params` / `batch_stats`, so evaluation and `Predictor` read such a
workdir as any other.

The source may be a t/s-only run (`train.stage = 'ts'`, `configs/real275.py:stage=ts`): step 1
of the paper configs' two-step recipe, VI-Net's (JiehongLin/VI-Net `train.py --mode ts`, then
`--mode r`); this mode is step 2. The rotation branch trains on ground-truth t and s in either
mode (paper §3.3, footnote: the predicted t, s normalise the points at inference, the ground
truth ones in training), so for one batch and key its loss and gradients are the same with and
without this mode; what changes is only the cost of a step. The paper's rotation ablations
(grid, loss, backbone, point features, L) all share one t/s network, which is why a study may
train it once.

A source is refused (`SharedTSError`, naming it) unless its config builds the same t/s network
on the same inputs (`TS_FIELDS`) and its final checkpoint (step = its `train.num_steps`) is on
disk: every run pointing at it then gets the same t/s weights, never those of a base still in
training. `ts_from.json` in the run's workdir records the source, its step and a digest of
the weights taken.
"""

import hashlib
import os

import jax
import ml_collections
import numpy as np
import optax

from sphere_jax import config as config_lib
from sphere_jax.io import atomic_write, checkpoint_reading
from sphere_jax.models import functional
from sphere_jax.train import resume

TS_PATH = "ts"  # PoseModel.ts: the t/s network's subtree in params and batch_stats
# What the t/s network is and sees: its layer tables, its size heads (one per class) and the
# number of points it is trained on. `model.tsnet.grouping` compares by neighbourhood only:
# the two layouts of one neighbourhood (ball query: dense | segment; kNN: knn | knn_dense)
# give the same numbers (models/pointnet2.py), only time and memory differ.
TS_FIELDS = ("model.tsnet", "model.num_classes", "data.num_points")
_NEIGHBOURHOOD = {"dense": "ball", "segment": "ball", "knn": "knn", "knn_dense": "knn"}
_SAME_NUMBERS = {"model.tsnet.grouping": lambda v: _NEIGHBOURHOOD.get(v, v)}
RECORD = "ts_from.json"


class SharedTSError(ValueError):
  """A `train.ts_from` workdir that cannot give this run its t/s network."""


def source_of(config: ml_collections.ConfigDict) -> str:
  """The `train.ts_from` workdir, '' when the run trains both networks."""
  return config.train.get("ts_from", "")


def ts_labels(params):
  """'frozen' for every leaf under `ts`, 'train' for the others (optax.multi_transform labels)."""

  def label(path, _):
    return "frozen" if getattr(path[0], "key", None) == TS_PATH else "train"

  return jax.tree_util.tree_map_with_path(label, params)


def freeze_ts(optimizer: optax.GradientTransformation) -> optax.GradientTransformation:
  """`optimizer` on the rotation network only; zero updates and no state for the t/s network.

  (optax's documented way to freeze a subtree: `multi_transform` with `set_to_zero`.) Weight
  decay inside `optimizer` therefore never touches the frozen weights either.
  """
  return optax.multi_transform({"train": optimizer, "frozen": optax.set_to_zero()}, ts_labels)


def ts_differences(config, source_config) -> list[str]:
  """Lines 'field: this run's value, the source's' for every `TS_FIELDS` value that differs."""
  ours, theirs = resume.flatten(config), resume.flatten(source_config)
  inside = lambda key: any(key == f or key.startswith(f + ".") for f in TS_FIELDS)
  lines = []
  for key in sorted(k for k in ours.keys() | theirs.keys() if inside(k)):
    a, b = ours.get(key, "(unset)"), theirs.get(key, "(unset)")
    same = _SAME_NUMBERS.get(key, lambda v: v)
    if same(a) != same(b):
      lines.append(f"  {key}: {a!r} here, {b!r} in the source")
  return lines


def check_source(config: ml_collections.ConfigDict, workdir: str = ""):
  """(source config, its final step) of `train.ts_from`; SharedTSError naming what is wrong."""
  source = source_of(config)
  what = f"train.ts_from={source!r}"
  if workdir and os.path.abspath(source) == os.path.abspath(workdir):
    raise SharedTSError(f"{what} is this run's own workdir: name a finished run's workdir")
  try:
    source_config = config_lib.read_config(source)
  except (FileNotFoundError, config_lib.ConfigError) as e:
    raise SharedTSError(f"{what}: {e}") from None
  differences = ts_differences(config, source_config)
  if differences:
    raise SharedTSError(
      f"{what}: its t/s network is not this run's (a frozen t/s network must be the one this "
      "run would train, on the same inputs):\n" + "\n".join(differences)
    )
  final = int(source_config.train.num_steps)
  checkpoints = os.path.join(source, "checkpoints")
  if final not in checkpoint_reading.step_folders(checkpoints):
    found = checkpoint_reading.step_folders(checkpoints)
    raise SharedTSError(
      f"{what}: no final checkpoint {checkpoints}/{final} (found steps {found or 'none'}): "
      "train the source to its train.num_steps first, so every run sharing it gets the same "
      "t/s weights"
    )
  return source_config, final


def load_ts(config: ml_collections.ConfigDict, workdir: str = ""):
  """(t/s params, t/s batch_stats, record dict) from `train.ts_from`'s final checkpoint."""
  source_config, final = check_source(config, workdir)
  # A t/s-only source (train.stage='ts', step 1 of the two-step recipe) saved no rotation net.
  rotation = source_config.train.get("stage", "both") != "ts"
  _, abstract = functional.abstract_model(source_config.model, rotation=rotation)
  # Each process reads the weights onto a device of its own; the loop then replicates them.
  sharding = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
  target = dict(zip(checkpoint_reading.WEIGHT_ENTRIES, abstract))
  target = checkpoint_reading.abstract_like(target, sharding)
  source = source_of(config)
  weights, step = checkpoint_reading.restore_weights(
    os.path.join(source, "checkpoints"), target, step=final
  )
  params, stats = weights["params"][TS_PATH], weights["batch_stats"][TS_PATH]
  record = {
    "ts_from": os.path.abspath(source),
    "step": int(step),
    "sha256": weights_digest(params, stats),
  }
  return params, stats, record


def weights_digest(*trees) -> str:
  """sha256 over the leaves' bytes in tree order: equal digests, equal t/s networks."""
  digest = hashlib.sha256()
  for leaf in jax.tree.leaves(trees):
    digest.update(np.ascontiguousarray(jax.device_get(leaf)).tobytes())
  return digest.hexdigest()


def with_ts(state, params, batch_stats):
  """`state` (a TrainState) with its `ts` subtrees of params and batch_stats replaced."""
  new_params = jax.tree.map(lambda x: x, state.params)  # a copy of the State's dict nodes
  new_stats = jax.tree.map(lambda x: x, state.batch_stats)
  new_params[TS_PATH], new_stats[TS_PATH] = params, batch_stats
  shapes = lambda tree: (
    jax.tree.structure(tree),
    [(x.shape, x.dtype) for x in jax.tree.leaves(tree)],
  )
  for name, old, new in (("params", state.params, new_params),
                         ("batch_stats", state.batch_stats, new_stats)):  # fmt: skip
    if shapes(old) != shapes(new):
      raise SharedTSError(f"the source's t/s {name} do not fit this run's t/s network")
  return state.replace(params=new_params, batch_stats=new_stats)


def write_record(workdir: str, record: dict) -> str:
  """Writes `ts_from.json` (atomically) into `workdir`; returns its path."""
  return atomic_write.write_json(os.path.join(workdir, RECORD), record)
