"""Spherical projection: per-point features -> per-cell features, the largest radius wins.

SpherePose (paper Sec. 3.2, following VI-Net) gives each grid cell the feature of the point
with the largest radius ||p|| among the points that fall in it, and zeros to empty cells.
VI-Net's CUDA kernel (docs/conventions.md#spherical-projection) fixes the details we follow:

  * only points with radius <= max_radius (0.6 in normalised units) take part;
  * every cell starts at radius 0 with zero features, and a point replaces the cell's entry
    only if its radius is strictly greater, so a point at radius exactly 0 never wins and a
    cell holding only such points stays empty (occupied = False);
  * all C feature channels of the winner are copied.

The kernel races on ties; here ties go to the lowest point index, so the result is
deterministic. Winners are found without a gradient path: `segment_max` of the radii per
cell, then `segment_min` of the indices of the points that reach their cell's maximum.
The features are then gathered at the winners, so the gradient reaches exactly the winning
points' features (a one-hot scatter), and neither the radii nor the points get one; that
also keeps the norm's undefined derivative at p = 0 out of the backward pass.
"""

import operator

import jax
import jax.numpy as jnp


def _static_count(num_cells) -> int:
  if not isinstance(num_cells, bool):
    try:
      m = operator.index(num_cells)
    except TypeError:
      m = 0
    if m >= 1:
      return m
  raise ValueError(f"project_to_cells: num_cells must be a positive Python int, got {num_cells!r}.")


def project_to_cells(points, feats, cell_ids, num_cells: int, max_radius: float = 0.6):
  """Max-radius projection of one example's points onto `num_cells` cells.

  Args:
    points: (N, 3) point coordinates; radius = ||p||.
    feats: (N, C) per-point features.
    cell_ids: (N,) integer cell of each point. Ids outside [0, num_cells), e.g. the -1 that
      the grids give non-finite directions, are ignored, as are non-finite radii.
    num_cells: M, static.
    max_radius: points with radius > max_radius are ignored (VI-Net's outlier cut).

  Returns:
    cell_feats: (M, C) features of each cell's winning point, zero for empty cells; same
      dtype as feats.
    occupied: (M,) bool, True where some point with 0 < radius <= max_radius fell.
  """
  num_cells = _static_count(num_cells)
  points, feats, cell_ids = jnp.asarray(points), jnp.asarray(feats), jnp.asarray(cell_ids)
  if points.ndim != 2 or points.shape[1] != 3:
    raise ValueError(f"project_to_cells: points must be (N, 3), got {points.shape}.")
  n = points.shape[0]
  if feats.ndim != 2 or feats.shape[0] != n:
    raise ValueError(f"project_to_cells: feats must be (N={n}, C), got {feats.shape}.")
  if cell_ids.shape != (n,) or not jnp.issubdtype(cell_ids.dtype, jnp.integer):
    raise ValueError(
      f"project_to_cells: cell_ids must be integer (N={n},), got {cell_ids.dtype} {cell_ids.shape}."
    )

  if n == 0:
    return jnp.zeros((num_cells, feats.shape[1]), feats.dtype), jnp.zeros((num_cells,), bool)

  p = jax.lax.stop_gradient(points)
  p = p.astype(jnp.promote_types(p.dtype, jnp.float32))
  radius = jnp.sqrt(p[:, 0] * p[:, 0] + p[:, 1] * p[:, 1] + p[:, 2] * p[:, 2])
  in_range = (cell_ids >= 0) & (cell_ids < num_cells)
  # radius > 0 is VI-Net's "strictly greater than the initial 0"; NaN fails both tests.
  eligible = in_range & (radius > 0) & (radius <= max_radius)
  ids = jnp.where(in_range, cell_ids, 0).astype(jnp.int32)

  # Pass 1: the largest eligible radius per cell (-inf where none, so occupied = best > 0).
  key = jnp.where(eligible, radius, -jnp.inf)
  best = jax.ops.segment_max(key, ids, num_segments=num_cells)
  occupied = best > 0
  # Pass 2: the lowest index among the points that reach it (ties -> lowest index).
  reaches = eligible & (radius == best[ids])
  winner = jax.ops.segment_min(jnp.where(reaches, jnp.arange(n), n), ids, num_segments=num_cells)
  winner = jnp.where(occupied, winner, 0)

  gathered = feats[winner]  # backward: scatter-add of the cell cotangents onto the winners
  cell_feats = jnp.where(occupied[:, None], gathered, jnp.zeros((), feats.dtype))
  return cell_feats, occupied
