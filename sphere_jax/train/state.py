"""The train state, the optimizer and the learning-rate schedule.

The NNX model is used functionally: `nnx.split` once into a static graphdef and
State pytrees, pure `jax.jit` over the pytrees, `nnx.merge` inside. The state is split by role:
trainable parameters (optimised), frozen parameters (DINOv2: never updated, paper §3.1), and
BatchNorm statistics. Dropout's RNG stream is not carried: every step reseeds it from
`fold_in(key, step)`, which keeps a resumed run bitwise identical to an uninterrupted one.
"""

import jax
import jax.numpy as jnp
import ml_collections
import optax
from flax import nnx, struct

# The functional split / merge live with the model (inference uses them too); re-exported here.
from sphere_jax.models import build
from sphere_jax.models.functional import ModelDef as ModelDef
from sphere_jax.models.functional import merge_model as merge_model
from sphere_jax.models.functional import split_model
from sphere_jax.models.spherepose import PoseModel
from sphere_jax.train import shared_ts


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


def build_model(
  config: ml_collections.ConfigDict, seed: int | None = None, *, pretrained: bool = True
) -> PoseModel:
  """The config's model, freshly initialised.

  pretrained=False skips reading `model.dinov2.checkpoint` (the ViT is randomly initialised):
  for a model whose every weight, the frozen DINOv2 included, is then restored from a training
  checkpoint, so a copied workdir needs no .pth (`TrainState.frozen` is checkpointed).
  """
  seed = config.seed if seed is None else seed
  rngs = nnx.Rngs(params=seed, dropout=seed + 1)
  rotation = builds_rotation(config)
  return build.pose_model(config.model, rngs=rngs, pretrained=pretrained, rotation=rotation)


STAGES = ("both", "ts")  # config train.stage


def builds_rotation(config: ml_collections.ConfigDict) -> bool:
  """False for a t/s-only run (`train.stage = 'ts'`, VI-Net `train.py --mode ts`)."""
  return config.train.get("stage", "both") != "ts"  # older workdirs lack the field


def create_train_state(config: ml_collections.ConfigDict, model: PoseModel):
  """Returns (ModelDef, TrainState, optimizer) for a freshly initialised model.

  With `train.ts_from` the optimizer leaves the t/s network alone (`shared_ts.freeze_ts`: no
  Adam moments for it); its weights here are the fresh ones until the loop replaces them with
  the source's (`shared_ts.load_ts`).
  """
  model_def, params, frozen, batch_stats = split_model(model)
  optimizer = make_optimizer(config.train)
  if shared_ts.source_of(config):
    optimizer = shared_ts.freeze_ts(optimizer)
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
