"""The train state, the optimizer and the learning-rate schedule.

The NNX model is used functionally: `nnx.split` once into a static graphdef and
State pytrees, pure `jax.jit` over the pytrees, `nnx.merge` inside. The state is split by role:
trainable parameters (optimised), frozen parameters (DINOv2: never updated, paper §3.1), and
BatchNorm statistics. Dropout's RNG stream is not carried: every step reseeds it from
`fold_in(key, step)`, which keeps a resumed run bitwise identical to an uninterrupted one.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import optax
from flax import nnx, struct

from sphere_jax.models.spherepose import FROZEN, TRAINABLE, PoseModel


@struct.dataclass
class TrainState:
  step: jax.Array  # () int32: optimizer steps taken
  params: nnx.State  # trainable parameters
  frozen: nnx.State  # parameters held fixed (DINOv2)
  batch_stats: nnx.State  # BatchNorm running statistics
  opt_state: optax.OptState
  key: jax.Array  # (2,) uint32 base PRNG key; step keys are fold_in(key, step)
  # Non-finite guard: the first step whose loss or gradient was not finite (-1: none) and a
  # bit mask of the offending loss terms (bit i = LOSS_TERMS[i]). After it, updates are
  # skipped, so the parameters stay those of the last good step.
  first_bad_step: jax.Array  # () int32
  bad_terms: jax.Array  # () int32


def warmup_cosine_schedule(cfg: ml_collections.ConfigDict) -> optax.Schedule:
  """VI-Net's WarmupCosineLR: base * warm(it) * 0.5 * (1 + cos(pi * it / T)).

  The cosine runs from iteration 0 (not from the end of the warm-up) and the warm-up factor
  rises linearly from 0.001 to 1 over `warmup_steps` (VI-Net `config/base.yaml`:
  warmup_factor 0.001, warmup_iters 2000; gorilla-core's WarmupCosineLR).
  """
  total, warmup, base = cfg.num_steps, cfg.warmup_steps, cfg.learning_rate

  def schedule(step):
    step = jnp.asarray(step, jnp.float32)
    warm = jnp.where(step < warmup, 0.001 + (1.0 - 0.001) * step / max(warmup, 1), 1.0)
    return base * warm * 0.5 * (1.0 + jnp.cos(jnp.pi * jnp.minimum(step, total) / total))

  return schedule


def make_optimizer(cfg: ml_collections.ConfigDict) -> optax.GradientTransformation:
  """torch.optim.Adam with the warm-up cosine schedule (paper appendix: Adam, lr 1e-3, cosine).

  The paper leaves betas, eps and weight decay to the predecessor whose schedule it describes:
  VI-Net `config/base.yaml` has betas (0.5, 0.999), eps 1e-6, weight_decay 0 (the config
  defaults). torch adds eps to sqrt(v_hat), as optax does; torch's weight decay is the coupled
  L2 form (wd * param added to the gradient before the moments), not AdamW's. Hand-built
  configs without `eps` / `weight_decay` get optax's eps and no decay.
  """
  adam = optax.scale_by_adam(b1=cfg.b1, b2=cfg.b2, eps=cfg.get("eps", 1e-8))
  steps = [adam, optax.scale_by_learning_rate(warmup_cosine_schedule(cfg))]
  weight_decay = cfg.get("weight_decay", 0.0)
  if weight_decay:
    steps.insert(0, optax.add_decayed_weights(weight_decay))
  return optax.chain(*steps)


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

  `nnx.merge` reuses the Variable objects of the States it is given, and NNX refuses to
  mutate a Variable from a trace other than its own (BatchNorm's running statistics, the
  Dropout key that `nnx.reseed` sets). The identity `tree.map` makes fresh Variables here,
  so the ModelDef's RNG state, created outside any jit, can be merged inside one.
  """
  states = jax.tree.map(lambda x: x, (params, frozen, batch_stats, model_def.rngs))
  return nnx.merge(model_def.graphdef, *states)


def build_model(
  config: ml_collections.ConfigDict, seed: int | None = None, *, pretrained: bool = True
) -> PoseModel:
  """The config's model, freshly initialised.

  pretrained=False skips reading `model.dinov2.checkpoint` (the ViT is randomly initialised):
  for a model whose every weight, the frozen DINOv2 included, is then restored from a training
  checkpoint, so a copied workdir needs no .pth (`TrainState.frozen` is checkpointed).
  """
  seed = config.seed if seed is None else seed
  model_cfg = config.model
  if not pretrained and model_cfg.image_features == "dinov2" and model_cfg.dinov2.checkpoint:
    model_cfg = model_cfg.copy_and_resolve_references()
    model_cfg.dinov2.checkpoint = ""
  return PoseModel(model_cfg, rngs=nnx.Rngs(params=seed, dropout=seed + 1))


def create_train_state(config: ml_collections.ConfigDict, model: PoseModel):
  """Returns (ModelDef, TrainState, optimizer) for a freshly initialised model."""
  model_def, params, frozen, batch_stats = split_model(model)
  optimizer = make_optimizer(config.train)
  state = TrainState(
    step=jnp.zeros((), jnp.int32),
    params=params,
    frozen=frozen,
    batch_stats=batch_stats,
    opt_state=optimizer.init(params),
    key=jax.random.PRNGKey(config.seed),
    first_bad_step=jnp.full((), -1, jnp.int32),
    bad_terms=jnp.zeros((), jnp.int32),
  )
  return model_def, state, optimizer
