"""Rotations: sampling, Euler angles, angular errors, y-axis symmetry canonicalisation.

One rotation at a time, (3, 3) matrices acting on column vectors (x' = R @ x); callers
`jax.vmap` over a batch (keys included). Quaternions are scalar-first (w, x, y, z).
"""

import jax
import jax.numpy as jnp

_AXES = "xyz"


def _safe_norm(v: jax.Array) -> jax.Array:
  """|v| with gradient 0 (not NaN) at v = 0 (double-where pattern, as optax.safe_norm)."""
  sq = jnp.sum(v * v, axis=-1)
  ok = sq > 0
  return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def quaternion_to_matrix(quaternion: jax.Array) -> jax.Array:
  """Rotation matrix of a quaternion (w, x, y, z); it is normalised first.

  Args:
    quaternion: (4,) scalar-first quaternion, any non-zero norm (q and -q give the same R).
      The zero quaternion gives the identity.

  Returns:
    (3, 3) rotation matrix.
  """
  if quaternion.shape != (4,):
    raise ValueError(
      f"quaternion_to_matrix: quaternion must have shape (4,), got {quaternion.shape}"
    )
  norm = _safe_norm(quaternion)
  unit = jnp.array([1.0, 0.0, 0.0, 0.0], quaternion.dtype)
  q = jnp.where(norm > 0, quaternion / jnp.where(norm > 0, norm, 1.0), unit)
  w, x, y, z = q[0], q[1], q[2], q[3]
  return jnp.stack(
    [
      jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
      jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
      jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
    ]
  )


def random_rotation(key: jax.Array, dtype: jnp.dtype = jnp.float32) -> jax.Array:
  """A rotation drawn uniformly (Haar measure) from SO(3).

  A standard normal 4-vector is isotropic, so its direction is uniform on S^3, and the unit
  quaternions uniform on S^3 map to the Haar measure on SO(3) (Shoemake 1992).

  Args:
    key: PRNG key.
    dtype: float dtype of the result.

  Returns:
    (3, 3) rotation matrix.
  """
  return quaternion_to_matrix(jax.random.normal(key, (4,), dtype))


def axis_rotation(axis: str, angle: jax.Array) -> jax.Array:
  """Right-handed rotation by `angle` (radians) about axis 'x', 'y' or 'z': (3, 3)."""
  if axis not in _AXES or len(axis) != 1:
    raise ValueError(f"axis_rotation: axis must be one of 'x', 'y', 'z', got {axis!r}")
  angle = jnp.asarray(angle)
  if not jnp.issubdtype(angle.dtype, jnp.floating):
    angle = angle.astype(jnp.float32)
  c, s = jnp.cos(angle), jnp.sin(angle)
  one, zero = jnp.ones_like(c), jnp.zeros_like(c)
  rows = {
    "x": [[one, zero, zero], [zero, c, -s], [zero, s, c]],
    "y": [[c, zero, s], [zero, one, zero], [-s, zero, c]],
    "z": [[c, -s, zero], [s, c, zero], [zero, zero, one]],
  }[axis]
  return jnp.stack([jnp.stack(row) for row in rows])


def euler_to_matrix(angles: jax.Array, order: str = "xyz") -> jax.Array:
  """R = R_{order[0]}(angles[0]) @ R_{order[1]}(angles[1]) @ R_{order[2]}(angles[2]).

  Intrinsic rotations about the moving axes in `order` (scipy's uppercase 'XYZ' convention for
  order='xyz'); 'xyz' is VI-Net / AG-Pose's Rx @ Ry @ Rz.

  Args:
    angles: (3,) angles in radians.
    order: three axis letters from 'xyz', no axis twice in a row (e.g. 'xyz', 'zyx', 'zxz').

  Returns:
    (3, 3) rotation matrix.
  """
  if (
    len(order) != 3
    or any(a not in _AXES for a in order)
    or order[0] == order[1]
    or order[1] == order[2]
  ):
    raise ValueError(f"euler_to_matrix: order must be 3 letters of 'xyz', got {order!r}")
  if angles.shape != (3,):
    raise ValueError(f"euler_to_matrix: angles must have shape (3,), got {angles.shape}")
  r0, r1, r2 = (axis_rotation(a, angles[i]) for i, a in enumerate(order))
  return r0 @ r1 @ r2


def random_euler_perturbation(
  key: jax.Array, max_deg: float, dtype: jnp.dtype = jnp.float32
) -> jax.Array:
  """Rx(a) @ Ry(b) @ Rz(c) with a, b, c ~ U(-max_deg, max_deg) degrees (VI-Net's random_rotate).

  Args:
    key: PRNG key.
    max_deg: half-width of the uniform range per axis, in degrees.
    dtype: float dtype of the result.

  Returns:
    (3, 3) rotation matrix.
  """
  max_rad = jnp.deg2rad(jnp.asarray(max_deg, dtype))
  angles = jax.random.uniform(key, (3,), dtype, minval=-max_rad, maxval=max_rad)
  return euler_to_matrix(angles, "xyz")


def geodesic_angle(r1: jax.Array, r2: jax.Array) -> jax.Array:
  """Angle in radians, in [0, pi], of the relative rotation r1^T r2.

  Mathematically arccos((tr(r1^T r2) - 1) / 2), but computed as atan2(sin, cos) with
  sin = |vee(Q - Q^T)| / 2, cos = (tr Q - 1) / 2 and Q = r1^T r2. This needs no clipping (arccos
  would need its argument clipped to [-1, 1] against rounding, and its derivative is infinite at
  angle 0 and pi) and keeps full precision near 0, where arccos of 1 - theta^2 / 2 loses it
  (float32: angles below ~3e-4 rad collapse to 0). The gradient is finite everywhere; exactly at
  angle 0 or pi (where the angle is not differentiable) it is the subgradient given by the safe
  norm's zero gradient.

  Args:
    r1: (3, 3) rotation.
    r2: (3, 3) rotation.

  Returns:
    () angle in radians.
  """
  q = r1.T @ r2
  skew = jnp.stack([q[2, 1] - q[1, 2], q[0, 2] - q[2, 0], q[1, 0] - q[0, 1]])
  return jnp.arctan2(0.5 * _safe_norm(skew), 0.5 * (jnp.trace(q) - 1.0))


def y_axis_angle(r1: jax.Array, r2: jax.Array) -> jax.Array:
  """Angle in radians between r1 @ e_y and r2 @ e_y (the NOCS error for y-symmetric objects).

  atan2(|a x b|, a . b): scale invariant (no normalisation needed), no arccos clipping, finite
  gradient (the safe norm's 0 when the axes are parallel).

  Args:
    r1: (3, 3) rotation.
    r2: (3, 3) rotation.

  Returns:
    () angle in radians, in [0, pi].
  """
  a, b = r1[:, 1], r2[:, 1]
  return jnp.arctan2(_safe_norm(jnp.cross(a, b)), jnp.dot(a, b))


def canonicalize_y_symmetric(rotation: jax.Array) -> jax.Array:
  """The rotation R @ R_y(beta*) nearest to identity among R's y-axis-symmetric equivalents.

  For an object symmetric about its own y axis, R and R @ R_y(beta) are the same pose. Since
  tr(R R_y(beta)) = R11 + cos(beta) (R00 + R22) + sin(beta) (R20 - R02), the trace is maximal
  (the angle to identity minimal) at (cos beta*, sin beta*) ∝ (R00 + R22, -(R02 - R20)), as
  VI-Net's provider/dataset.py. If R00 + R22 = R02 - R20 = 0 (a half turn about an axis in the
  xz plane) every beta is equally near and R is returned unchanged (beta* = 0), without NaN;
  so is R when |(R00 + R22, R02 - R20)| is at rounding level (the pose is then that half turn).

  Args:
    rotation: (3, 3) rotation R.

  Returns:
    (3, 3) rotation R @ R_y(beta*).
  """
  c = rotation[0, 0] + rotation[2, 2]
  s = rotation[2, 0] - rotation[0, 2]
  n = _safe_norm(jnp.stack([c, s]))
  # Below rounding level (64 ulps) the direction of (c, s) is noise: treat as degenerate. This
  # costs at most 2 n in trace versus the exact optimum.
  ok = n > 64 * jnp.finfo(n.dtype).eps
  safe_n = jnp.where(ok, n, 1.0)
  cos_b = jnp.where(ok, c / safe_n, 1.0)
  sin_b = jnp.where(ok, s / safe_n, 0.0)
  one, zero = jnp.ones_like(c), jnp.zeros_like(c)
  r_y = jnp.stack(
    [
      jnp.stack([cos_b, zero, sin_b]),
      jnp.stack([zero, one, zero]),
      jnp.stack([-sin_b, zero, cos_b]),
    ]
  )
  return rotation @ r_y
