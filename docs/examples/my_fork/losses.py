"""A new correspondence loss in one file: the mean squared L2 error over the anchors."""

import jax.numpy as jnp

from sphere_jax import losses


@losses.register("squared_l2")
def squared_l2(pred, target):
  """mean_m |pred_m - target_m|_2^2 for pred, target (M, 3); smooth, so no guard at 0."""
  return jnp.mean(jnp.sum((pred - target) ** 2, axis=-1))
