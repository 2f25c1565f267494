"""One training step, global view: losses of both networks, gradients, the Adam update.

Inputs per instance (a `Batch`): camera-frame points in metres, colours, crop pixels and the
ground-truth pose. Inside the step (paper §3, VI-Net mode 'r' and 'ts'):
- rotation branch: p' = (p - t - dt) / ||s|| * ds with dt ~ U(+-0.02)^3 m and ds ~ U(0.8, 1.2),
  mimicking the t/s network's errors; target O_gt = R^T A for every anchor (paper eq. 7);
  loss = the configured correspondence loss (default hyperbolic L2, eq. 8);
- t/s branch: points centred at their centroid; L1 on (t - centroid) and on the metric size.
Symmetric categories arrive with R already canonicalised by the data pipeline.
"""

import functools

import jax
import jax.numpy as jnp
import ml_collections
import optax
from flax import nnx

from sphere_jax import losses
from sphere_jax.data.types import Batch
from sphere_jax.train.state import ModelDef, TrainState, merge_model

LOSS_TERMS = ("corr", "t", "s")


def normalize_for_rotation(points, translation, size, dt=None, ds=None):
  """(p - t - dt) / ||s|| * ds for (B, N, 3) points, (B, 3) t and s, optional noise."""
  if dt is None:
    dt = jnp.zeros_like(translation)
  if ds is None:
    ds = jnp.ones(translation.shape[:1], points.dtype)
  scale = jnp.linalg.norm(size, axis=-1)
  return (points - (translation + dt)[:, None]) / scale[:, None, None] * ds[:, None, None]


def nocs_targets(anchors: jax.Array, rotation: jax.Array) -> jax.Array:
  """O_gt = R^T A per example: anchors (M, 3), rotation (B, 3, 3) -> (B, M, 3)."""
  return jnp.einsum("mi,bij->bmj", anchors, rotation)


def compute_losses(model, batch: Batch, key: jax.Array, config: ml_collections.ConfigDict):
  """Returns (total loss, per-term dict, auxiliary metrics) for a model in train mode."""
  aug = config.augment
  k_t, k_s = jax.random.split(key)
  b = batch.points.shape[0]
  dt = jax.random.uniform(k_t, (b, 3), minval=-aug.translation, maxval=aug.translation)
  ds = jax.random.uniform(k_s, (b,), minval=aug.scale[0], maxval=aug.scale[1])
  points = normalize_for_rotation(batch.points, batch.translation, batch.size, dt, ds)

  rot = model.rotation
  nocs = rot(points, batch.rgb, batch.pixel_index, batch.image, batch.category)
  target = nocs_targets(rot.anchors, batch.rotation)
  loss_fn = losses.get(config.loss.name)
  corr = jnp.mean(jax.vmap(loss_fn)(nocs, target))

  centroid = jnp.mean(batch.points, axis=1)
  t_pred, s_pred = model.ts(batch.points - centroid[:, None], batch.rgb, batch.category)
  t_loss = jnp.mean(jnp.abs(t_pred - (batch.translation - centroid)))
  s_loss = jnp.mean(jnp.abs(s_pred - batch.size))

  terms = {"corr": corr, "t": t_loss, "s": s_loss}
  total = (
    config.loss.corr_weight * corr + config.loss.t_weight * t_loss + config.loss.s_weight * s_loss
  )
  cos = jnp.clip(jnp.sum(nocs * target, axis=-1), -1.0, 1.0)
  aux = {"nocs_angle_deg": jnp.degrees(jnp.mean(jnp.arccos(cos)))}
  return total, terms, aux


def train_step(
  state: TrainState,
  batch: Batch,
  *,
  model_def: ModelDef,
  optimizer: optax.GradientTransformation,
  config: ml_collections.ConfigDict,
):
  """One optimizer step. Returns (new state, metrics dict of scalars)."""
  step_key = jax.random.fold_in(state.key, state.step)
  k_loss, k_dropout = jax.random.split(step_key)

  def loss_and_aux(params):
    model = merge_model(model_def, params, state.frozen, state.batch_stats)
    nnx.reseed(model, dropout=k_dropout)
    total, terms, aux = compute_losses(model, batch, k_loss, config)
    return total, (terms, aux, nnx.state(model, nnx.BatchStat))

  (total, (terms, aux, batch_stats)), grads = jax.value_and_grad(loss_and_aux, has_aux=True)(
    state.params
  )
  updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
  params = optax.apply_updates(state.params, updates)
  grad_norm = optax.global_norm(grads)

  # Non-finite guard: never let a NaN/Inf into the parameters; remember where it happened.
  term_bad = jnp.stack([~jnp.isfinite(terms[name]) for name in LOSS_TERMS])
  bad = jnp.any(term_bad) | ~jnp.isfinite(grad_norm) | ~jnp.isfinite(total)
  skip = bad | (state.first_bad_step >= 0)
  keep = lambda new, old: jax.tree.map(lambda n, o: jnp.where(skip, o, n), new, old)
  first_new = bad & (state.first_bad_step < 0)
  bits = jnp.sum(term_bad.astype(jnp.int32) * (2 ** jnp.arange(len(LOSS_TERMS))))
  new_state = state.replace(
    step=state.step + 1,
    params=keep(params, state.params),
    batch_stats=keep(batch_stats, state.batch_stats),
    opt_state=keep(opt_state, state.opt_state),
    first_bad_step=jnp.where(first_new, state.step, state.first_bad_step),
    bad_terms=jnp.where(first_new, bits, state.bad_terms),
  )
  metrics = {"loss": total, **terms, **aux, "grad_norm": grad_norm}
  return new_state, metrics


def make_train_step(model_def, optimizer, config, *, donate: bool = True):
  """The jitted step; shardings come from its arguments (replicated state, sharded batch)."""
  fn = functools.partial(train_step, model_def=model_def, optimizer=optimizer, config=config)
  return jax.jit(fn, donate_argnums=(0,) if donate else ())


def bad_terms_names(bits: int) -> list[str]:
  """Decodes `TrainState.bad_terms` (a gradient-only failure has no loss term set)."""
  return [name for i, name in enumerate(LOSS_TERMS) if bits >> i & 1] or ["gradient"]
