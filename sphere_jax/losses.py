"""Correspondence losses between predicted and target NOCS, by name (paper Sec. 3.3 and appendix).

Each loss maps (pred (M, 3), target (M, 3)) to the mean over the M rows of a per-row penalty of
the error e_m = |pred_m - target_m| (L1 or L2 norm). The main loss is `hyperbolic_l2`, the paper's
Eq. 9: mean_m arcosh(1 + |O_m - O_gt,m|_2).
Per example: callers `jax.vmap` over the batch.

A research fork adds a loss in one function:

  @losses.register("my_loss")
  def my_loss(pred, target):
    ...

and selects it with `config.loss.name = "my_loss"`.

Gradient safety. |d|_2 has a NaN gradient at d = 0 in plain JAX, and d/dx arcosh(1 + x) =
1 / sqrt(x (x + 2)) is infinite at x = 0: a perfect prediction would give NaN. Both are guarded
with the double-where pattern (`geometry.safe_norm`, as optax.safe_norm): at EXACTLY zero error
the value is 0 and the gradient is 0 (the loss is at its minimum; 0 is a valid subgradient of the
L1/L2 cones), while a NaN error stays NaN for the train step's non-finite guard. Just above zero
the gradients are the true, large ones, which is the point of the hyperbolic loss: near 0,
arcosh(1 + x) ~ sqrt(2 x), whose slope 1 / sqrt(2 x) exceeds the plain loss's slope of 1.
"""

from collections.abc import Callable

import jax
import jax.numpy as jnp

from sphere_jax.geometry.safe_norm import safe_norm
from sphere_jax.registry import Registry

LossFn = Callable[[jax.Array, jax.Array], jax.Array]

_REGISTRY: Registry[LossFn] = Registry("loss", field="loss.name", decorator="losses.register")


def register(name: str) -> Callable[[LossFn], LossFn]:
  """Decorator that registers `fn(pred (M, 3), target (M, 3)) -> ()` under `name`."""
  return _REGISTRY.register(name)


def get(name: str) -> LossFn:
  """The loss registered under `name`; ValueError listing the registered names otherwise."""
  return _REGISTRY.get(name)


def names() -> tuple[str, ...]:
  """Registered loss names, in registration order."""
  return _REGISTRY.names()


def _difference(pred: jax.Array, target: jax.Array) -> jax.Array:
  """pred - target after checking both are (M, D) of the same shape."""
  if pred.ndim != 2 or pred.shape != target.shape:
    raise ValueError(
      f"losses: pred and target must both be (M, 3), got {pred.shape} and {target.shape}"
    )
  return pred - target


def _l1_norm(d: jax.Array) -> jax.Array:
  """Row-wise |d|_1: (M, D) -> (M,), with gradient sign(d) (0 at d = 0).

  jnp.abs's own gradient at 0 is 1, which would push an exact prediction away from its target;
  the where selects the constant 0 there, so an exact component gets the subgradient 0.
  """
  return jnp.sum(jnp.where(d != 0, jnp.abs(d), 0.0), axis=-1)


def arcosh1p(x: jax.Array) -> jax.Array:
  """arcosh(1 + x) for x >= 0, accurate for small x and with a finite gradient at x = 0.

  arcosh(1 + x) = log1p(x + sqrt(x (x + 2))): no cancellation in 1 + x - 1 (float32's
  arccosh(1 + x) is exactly 0 for x < 6e-8). The derivative 1 / sqrt(x (x + 2)) is infinite at 0;
  the double where returns value 0 and gradient 0 at exactly x = 0, and the true (large, finite)
  derivative for any x > 0.
  """
  ok = x != 0  # not `> 0`: a NaN must propagate, or the non-finite guard never sees it
  xs = jnp.where(ok, x, 1.0)
  return jnp.where(ok, jnp.log1p(xs + jnp.sqrt(xs * (xs + 2.0))), 0.0)


@register("l1")
def l1(pred: jax.Array, target: jax.Array) -> jax.Array:
  """mean_m |pred_m - target_m|_1."""
  return jnp.mean(_l1_norm(_difference(pred, target)))


@register("smooth_l1")
def smooth_l1(pred: jax.Array, target: jax.Array) -> jax.Array:
  """mean_m of 5 e^2 if e <= 0.1 else e - 0.05, with e = |pred_m - target_m|_1 (continuous C^1)."""
  e = _l1_norm(_difference(pred, target))
  return jnp.mean(jnp.where(e <= 0.1, 5.0 * e * e, e - 0.05))


@register("hyperbolic_l1")
def hyperbolic_l1(pred: jax.Array, target: jax.Array) -> jax.Array:
  """mean_m arcosh(1 + |pred_m - target_m|_1)."""
  return jnp.mean(arcosh1p(_l1_norm(_difference(pred, target))))


@register("l2")
def l2(pred: jax.Array, target: jax.Array) -> jax.Array:
  """mean_m |pred_m - target_m|_2 (not squared)."""
  return jnp.mean(safe_norm(_difference(pred, target)))


@register("hyperbolic_l2")
def hyperbolic_l2(pred: jax.Array, target: jax.Array) -> jax.Array:
  """mean_m arcosh(1 + |pred_m - target_m|_2): the paper's correspondence loss (Eq. 9)."""
  return jnp.mean(arcosh1p(safe_norm(_difference(pred, target))))
