"""One training step, global view: losses of both networks, gradients, the Adam update.

Inputs per instance (a `Batch`): camera-frame points in metres, colours, crop pixels and the
ground-truth pose. Inside the step (paper §3, VI-Net mode 'r' and 'ts'):
- rotation branch: p' = (p - t - dt) / ||s|| * ds with dt ~ U(+-0.02)^3 m and ds ~ U(0.8, 1.2),
  mimicking the t/s network's errors; target O_gt = R^T A for every anchor (paper eq. 7);
  loss = the configured correspondence loss (default hyperbolic L2, the paper's Eq. 9);
- t/s branch, VI-Net mode 'ts' (JiehongLin/VI-Net `provider/dataset.py` with
  `utils/data_utils.py` `random_scale`): the points and the size label are scaled per object
  axis by k ~ U(0.8, 1.2)^3 about t, p' = t + R diag(k) R^T (p - t), s' = s * k; then the
  points are centred on their (scaled) centroid c, and both they and the label t - c are shifted
  by one draw ~ U(+-0.02)^3 m; L1 on that translation label and on s' (`ts_inputs`). VI-Net draws
  these in its data loader after the point jitter and the +-20 deg pose perturbation, which
  happen here in the data workers first, so the order is VI-Net's. Because both networks share
  one sample here, the per-axis scaling, which distorts the shape, reaches the t/s net only.
The crops' colour jitter and image noise run here too by default (`augment.image_ops`,
data/device_augment.py), before both branches, as the data workers would have run them.
Symmetric categories arrive with R already canonicalised by the data pipeline, so for them the
t/s scaling axes are those of the canonical frame: an equally valid object frame of a
y-symmetric object, in which the scaled size label stays the box of the scaled points (VI-Net
scales along the frame of the annotation).
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import optax
from flax import nnx

from sphere_jax import losses
from sphere_jax.data import device_augment
from sphere_jax.data.types import Batch
from sphere_jax.models.functional import ModelDef, merge_model
from sphere_jax.models.nocs_frame import nocs_targets, normalize_for_rotation
from sphere_jax.train import shared_ts
from sphere_jax.train.state import TrainState

LOSS_TERMS = ("corr", "t", "s")


class TSInputs(NamedTuple):
  """What the translation/size network trains on: its input points and its two labels."""

  points: jax.Array  # (B, N, 3) metres, centred at the centroid, then shifted
  translation: jax.Array  # (B, 3) object centre relative to the points' frame
  size: jax.Array  # (B, 3) metric box dimensions


def ts_inputs(points, rotation, translation, size, scale=None, shift=None) -> TSInputs:
  """VI-Net mode 'ts' for given draws: per-axis object-frame scale, re-centring, shift.

  Args:
    points: (B, N, 3) camera-frame points, metres.
    rotation: (B, 3, 3) object -> camera.
    translation: (B, 3) object centre, metres.
    size: (B, 3) metric box dimensions.
    scale: (B, 3) per-object-axis factors k (None: 1).
    shift: (B, 3) metres added to the centred points and to the label (None: 0).

  Returns:
    TSInputs(t + R diag(k) R^T (p - t) - c + shift, t - c + shift, size * k), c the mean of
    the scaled points. Without scale and shift: the points centred at their centroid and the
    centre relative to it (the test-time input, VI-Net `utils/solver.py` `test_func`).
  """
  hi = jax.lax.Precision.HIGHEST  # metres: TF32 matmuls would cost ~1 mm
  if scale is not None:
    local = jnp.einsum("bni,bij->bnj", points - translation[:, None], rotation, precision=hi)
    points = (
      jnp.einsum("bnj,bij->bni", local * scale[:, None], rotation, precision=hi)
      + translation[:, None]
    )
    size = size * scale
  centre = jnp.mean(points, axis=1)
  points, translation = points - centre[:, None], translation - centre
  if shift is not None:
    points, translation = points + shift[:, None], translation + shift
  return TSInputs(points, translation, size)


def draw_ts_augmentation(key: jax.Array, batch_size: int, augment: ml_collections.ConfigDict):
  """(scale (B, 3) ~ U(augment.ts_scale), shift (B, 3) ~ U(+-augment.ts_shift)); None if off.

  Configs without the fields (older workdirs) get VI-Net's (0.8, 1.2) and 0.02 m.
  """
  low, high = (float(x) for x in augment.get("ts_scale", (0.8, 1.2)))
  amount = float(augment.get("ts_shift", 0.02))
  k_scale, k_shift = jax.random.split(key)
  scale = None
  if (low, high) != (1.0, 1.0):
    scale = jax.random.uniform(k_scale, (batch_size, 3), minval=low, maxval=high)
  shift = None
  if amount > 0:
    shift = jax.random.uniform(k_shift, (batch_size, 3), minval=-amount, maxval=amount)
  return scale, shift


def compute_losses(model, batch: Batch, key: jax.Array, config: ml_collections.ConfigDict):
  """Returns (total loss, per-term dict, auxiliary metrics) for a model in train mode.

  The terms are corr, t and s; with `train.ts_from` (rotation-only training) corr alone; with
  `train.stage = 'ts'` (the t/s network alone, no rotation network built) t and s alone.
  """
  aug = config.augment
  b = batch.points.shape[0]
  terms, total, aux = {}, jnp.zeros((), jnp.float32), {}
  if model.rotation is not None:
    k_t, k_s = jax.random.split(key)
    dt = jax.random.uniform(k_t, (b, 3), minval=-aug.translation, maxval=aug.translation)
    ds = jax.random.uniform(k_s, (b,), minval=aug.scale[0], maxval=aug.scale[1])
    points = normalize_for_rotation(batch.points, batch.translation, batch.size, dt, ds)

    rot = model.rotation
    nocs = rot(points, batch.rgb, batch.pixel_index, batch.image, batch.category)
    target = nocs_targets(rot.anchors, batch.rotation)
    loss_fn = losses.get(config.loss.name)
    corr = jnp.mean(jax.vmap(loss_fn)(nocs, target))
    terms["corr"], total = corr, config.loss.corr_weight * corr
    cos = jnp.clip(jnp.sum(nocs * target, axis=-1), -1.0, 1.0)
    aux["nocs_angle_deg"] = jnp.degrees(jnp.mean(jnp.arccos(cos)))

  # Rotation-only training (`train.ts_from`, train/shared_ts.py): the t/s network is frozen,
  # so neither its forward nor its loss runs; the rotation branch above is the same either way.
  if not shared_ts.source_of(config):
    # The t/s network's own augmentation (VI-Net mode 'ts'), from its own key: the rotation
    # branch's draws above stay those of a config without it, and a t/s-only run draws what a
    # run of both networks draws for its t/s network.
    scale, shift = draw_ts_augmentation(jax.random.fold_in(key, 2), b, aug)
    ts = ts_inputs(batch.points, batch.rotation, batch.translation, batch.size, scale, shift)
    t_pred, s_pred = model.ts(ts.points, batch.rgb, batch.category)
    t_loss = jnp.mean(jnp.abs(t_pred - ts.translation))
    s_loss = jnp.mean(jnp.abs(s_pred - ts.size))
    terms.update(t=t_loss, s=s_loss)
    total = total + config.loss.t_weight * t_loss + config.loss.s_weight * s_loss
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
  # Colour jitter and image noise of the crops (`augment.image_ops='device'`), from their own
  # fold of the step key; with no image step configured this adds nothing to the program.
  if device_augment.device_active(config.augment):
    key = device_augment.augment_key(state.key, state.step)
    batch = device_augment.augment_batch(key, batch, config.augment)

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
  # A term the step did not compute (t, s in rotation-only training) is never the bad one.
  term_bad = jnp.stack([~jnp.isfinite(terms.get(name, 0.0)) for name in LOSS_TERMS])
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
