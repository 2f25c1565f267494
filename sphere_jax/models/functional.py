"""The NNX model used functionally: split once into a static graph and state pytrees, merge
inside each jitted function (flax `examples/nnx_toy_examples/03_train_state.py`).

The state is split by role: trainable parameters, frozen parameters (DINOv2, never updated,
paper §3.1), BatchNorm statistics, and the RNG streams (Dropout's). Training
(`train/state.py`) and inference (`sphere_jax/inference/`) share these, so
inference needs nothing of the training code.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from sphere_jax.models import build
from sphere_jax.models.spherepose import FROZEN, TRAINABLE, PoseModel


class ModelDef(NamedTuple):
  """What rebuilds the model around its state: the static graph and the RNG streams.

  The RNG streams (Dropout's) are carried only so `nnx.merge` finds every variable it
  expects; the train step reseeds them each step, so they are never checkpointed.
  """

  graphdef: nnx.GraphDef
  rngs: nnx.State


def split_model(model: PoseModel):
  """(ModelDef, trainable, frozen, batch_stats)."""
  graphdef, params, frozen, batch_stats, rngs = nnx.split(
    model, TRAINABLE, FROZEN, nnx.BatchStat, ...
  )
  return ModelDef(graphdef, rngs), params, frozen, batch_stats


def merge_model(model_def: ModelDef, params, frozen, batch_stats) -> PoseModel:
  """Rebuilds the NNX model from its state pytrees, with Variables of the current trace.

  `copy=True` makes fresh Variables instead of reusing those of the States given: NNX refuses
  to mutate a Variable from a trace other than its own (BatchNorm's running statistics, the
  Dropout key that `nnx.reseed` sets), and the ModelDef's RNG state is created outside any jit.
  """
  return nnx.merge(model_def.graphdef, params, frozen, batch_stats, model_def.rngs, copy=True)


def abstract_model(model_cfg, *, rotation: bool = True) -> tuple[ModelDef, tuple]:
  """(ModelDef, (params, frozen, batch_stats) of ShapeDtypeStructs) of `config.model`'s model.

  rotation=False: the t/s network alone, as a `train.stage = 'ts'` run builds and saves it.

  Traced with `nnx.eval_shape`: no weight is computed (a restore fills them), and the DINOv2
  .pth is never read (`pretrained=False`: the frozen weights are in every training
  checkpoint). The RNG streams, which `merge_model` needs as values, are filled in concretely:
  inference never draws from them (Dropout is off in eval mode).
  """
  shapes = nnx.eval_shape(
    lambda: build.pose_model(
      model_cfg, rngs=nnx.Rngs(params=0, dropout=1), pretrained=False, rotation=rotation
    )
  )
  model_def, params, frozen, batch_stats = split_model(shapes)
  rngs = jax.tree.map(_concrete, model_def.rngs)
  return ModelDef(model_def.graphdef, rngs), (params, frozen, batch_stats)


def _concrete(shape: jax.ShapeDtypeStruct) -> jax.Array:
  if jax.dtypes.issubdtype(shape.dtype, jax.dtypes.prng_key):
    return jax.random.split(jax.random.key(0), shape.shape) if shape.shape else jax.random.key(0)
  return jnp.zeros(shape.shape, shape.dtype)
