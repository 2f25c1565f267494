"""Invariance and equivariance checks with dtype-aware tolerances and readable failure reports.

Three laws, each as a figure (`*_error`, never raises) and as an assertion (`assert_*`, raises
AssertionError with the worst rotation, the worst entry and the error):

  invariance        fn(g P) = fn(P)                         point features, any rotation g
  cell equivariance fn(g P)[perm_g] = fn(P)                 per-cell outputs, the grid's
                    fn(g . x) = g . fn(x)                   symmetries g (symmetries.py)
  rotation equiv.   pose_fn(g P) = g pose_fn(P)             rotation estimates, any g

`fn` is any function of the points (..., N, 3) (jitted or not; a model wrapped in a lambda),
returning an array or a pytree of arrays (a dict of feature groups: each leaf is compared and
the report names the worst). Rotations are applied in float64 on the host, then cast to the
points' dtype. The tolerance is relative to the largest |fn(P)| (`scale`), from the output's
dtype (`default_rtol`): 1e-9 for float64, 1e-4 for float32, 3e-2 for 16-bit floats; loose
enough for sums over thousands of points, tight enough that a broken law (errors of the order
of the features themselves) fails at once. `rtol=0, atol=0` asks for bit-exact equality.
"""

from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import numpy as np

from sphere_jax.geometry.grids import SphericalGrid
from sphere_jax.testing import so3
from sphere_jax.testing import symmetries as symmetry_lib

_RTOL = {"float64": 1e-9, "float32": 1e-4, "float16": 3e-2, "bfloat16": 3e-2}


def default_rtol(dtype) -> float:
  """The relative tolerance of an output of `dtype` (module docstring); 0 for integers/bools."""
  dtype = np.dtype(dtype)
  if dtype.kind in "biu":
    return 0.0
  return _RTOL.get(dtype.name, 1e-4)


class InvarianceError(NamedTuple):
  """How far fn(g P) is from fn(P) (invariance) or fn(g P)[perm] from fn(P) (cells)."""

  max_error: float  # max |difference| over rotations, leaves and entries
  scale: float  # max |fn(P)| over the leaves (what the tolerance is relative to)
  relative: float  # max_error / scale (inf when scale is 0 and max_error > 0)
  per_rotation: np.ndarray  # (K,) max |difference| per rotation
  rotations: np.ndarray  # (K, 3, 3) the rotations
  worst_rotation: int  # index into rotations
  worst_leaf: str  # the output leaf's path ('' for a plain array)
  worst_index: tuple  # index of the worst entry in that leaf
  expected: float  # fn(P) there (cells: the permuted fn(P))
  got: float  # fn(g P) there
  dtype: str  # the output's dtype
  dropped_points: int  # points left out as too near a cell edge (cells checks; else 0)


class EquivarianceError(NamedTuple):
  """Angles between pose_fn(g P) and g pose_fn(P)."""

  degrees: np.ndarray  # (K, ...) angle per rotation (and per instance of a batch)
  max_degrees: float
  rotations: np.ndarray  # (K, 3, 3)
  worst_rotation: int
  worst_instance: tuple  # index into the batch axes ((): one rotation per call)
  dtype: str


def _rotations(rotations, seed: int) -> np.ndarray:
  if isinstance(rotations, int | np.integer):
    return so3.haar_rotations(int(rotations), seed)
  r = np.asarray(rotations, np.float64)
  r = r[None] if r.shape == (3, 3) else r
  if r.ndim != 3 or r.shape[1:] != (3, 3) or not len(r):
    raise ValueError(f"rotations must be a count or (K, 3, 3) matrices, got shape {r.shape}")
  if not np.allclose(r @ np.swapaxes(r, 1, 2), np.eye(3), atol=1e-6) or np.any(
    np.linalg.det(r) < 0
  ):
    raise ValueError("rotations must be proper rotation matrices (R R^T = I, det R = +1)")
  return r


def _rotate(points, rotation: np.ndarray):
  """points (..., 3) @ rotation.T in float64, back in the points' dtype (NumPy or jax)."""
  p = np.asarray(points)
  out = (p.astype(np.float64) @ rotation.T).astype(p.dtype)
  return out if isinstance(points, np.ndarray) else jax.numpy.asarray(out, dtype=p.dtype)


def _leaves(tree) -> list[tuple[str, np.ndarray]]:
  flat, _ = jax.tree_util.tree_flatten_with_path(tree)
  return [(jax.tree_util.keystr(path), np.asarray(leaf)) for path, leaf in flat]


def _float(x: np.ndarray) -> np.ndarray:
  return x.astype(np.float64) if x.dtype.kind in "fc" else x.astype(np.int64).astype(np.float64)


def _compare(base: list, moved: list, k: int, state: dict) -> None:
  """Folds rotation k's leaf differences into the running worst (state)."""
  worst_k = 0.0
  for (name, want), (name_moved, got) in zip(base, moved):
    if want.shape != got.shape or name != name_moved:
      raise AssertionError(f"output {name or 'array'}: shape {got.shape} != {want.shape}")
    diff = np.abs(_float(got) - _float(want))
    diff = np.where(np.isnan(_float(got)) & np.isnan(_float(want)), 0.0, diff)  # NaN == NaN
    diff = np.where(np.isnan(diff), np.inf, diff)
    if not diff.size:
      continue
    index = np.unravel_index(int(np.argmax(diff)), diff.shape)
    worst_k = max(worst_k, float(diff[index]))
    if float(diff[index]) > state["max"] or state["leaf"] is None:
      state.update(
        max=float(diff[index]),
        leaf=name,
        index=tuple(int(i) for i in index),
        k=k,
        want=float(_float(want)[index]),
        got=float(_float(got)[index]),
      )
  state["per"].append(worst_k)


def _least_precise(dtypes) -> np.dtype:
  """The floating dtype with the largest eps among `dtypes` (int64 when none is floating)."""
  floats = [np.dtype(d) for d in dtypes if np.dtype(d).kind == "f"]
  return max(floats, key=lambda d: np.finfo(d).eps) if floats else np.dtype(np.int64)


def _finish(base, state, rotations, dropped=0) -> InvarianceError:
  finite = [np.abs(_float(v))[np.isfinite(_float(v))] for _, v in base]
  scale = max((float(v.max()) for v in finite if v.size), default=0.0)
  dtype = _least_precise([v.dtype for _, v in base])
  relative = state["max"] / scale if scale > 0 else (0.0 if state["max"] == 0 else np.inf)
  return InvarianceError(
    state["max"],
    scale,
    relative,
    np.asarray(state["per"]),
    rotations,
    state["k"],
    state["leaf"] or "",
    state["index"],
    state["want"],
    state["got"],
    np.dtype(dtype).name,
    dropped,
  )


def _new_state() -> dict:
  return dict(max=0.0, leaf=None, index=(), k=0, want=0.0, got=0.0, per=[])


def invariance_error(
  fn: Callable, points, rotations: int | Sequence = 8, *, seed: int = 0
) -> InvarianceError:
  """max |fn(g P) - fn(P)| over rotations g (a count of Haar-random ones from `seed`, or
  (K, 3, 3) matrices); points (..., N, 3), NumPy or jax."""
  rotations = _rotations(rotations, seed)
  base = _leaves(fn(points))
  state = _new_state()
  for k, g in enumerate(rotations):
    _compare(base, _leaves(fn(_rotate(points, g))), k, state)
  return _finish(base, state, rotations)


def _limit(err: InvarianceError, rtol, atol) -> tuple[float, str]:
  rtol = default_rtol(err.dtype) if rtol is None else float(rtol)
  limit = rtol * err.scale + (0.0 if atol is None else float(atol))
  if rtol == 0 and not atol:
    return 0.0, "exact"
  return limit, f"{err.dtype}: rtol {rtol:.1e} x scale {err.scale:.3e}" + (
    f" + atol {atol:.1e}" if atol else ""
  )


def _report(title: str, err: InvarianceError, limit: float, how: str, points, what="point") -> str:
  g = err.rotations[err.worst_rotation]
  where = f"output{err.worst_leaf} index {err.worst_index}"
  lines = [
    f"{title}: max |difference| = {err.max_error:.3e} > tolerance {limit:.3e} ({how})",
    f"  worst rotation: #{err.worst_rotation} of {len(err.rotations)}, {so3.describe(g)}",
    f"    {np.array2string(g, precision=6, suppress_small=True)}".replace("\n", "\n    "),
    f"  worst entry: {where}: expected {err.expected:.9g}, got {err.got:.9g}",
  ]
  p = np.asarray(points)
  leaf_index = err.worst_index
  if (
    p.ndim >= 2
    and len(leaf_index) >= p.ndim - 1
    and all(i < n for i, n in zip(leaf_index, p.shape[:-1]))
  ):
    point = p[tuple(leaf_index[: p.ndim - 1])]
    row = tuple(leaf_index[: p.ndim - 1])
    lines.append(f"  input {what} {row}: {np.round(point, 6).tolist()[:8]}")
  per = " ".join(f"{e:.1e}" for e in err.per_rotation)
  lines.append(f"  per rotation: {per}")
  if err.dropped_points:
    lines.append(f"  ({err.dropped_points} points within the margin of a cell edge left out)")
  return "\n".join(lines)


def _nontrivial(err: InvarianceError, require_nonzero: bool, what: str) -> None:
  if require_nonzero and err.scale == 0:
    raise AssertionError(
      f"{what}: fn(P) is zero everywhere, so the check would pass for any function; give "
      "inputs that make it non-zero (or require_nonzero=False)"
    )


def assert_invariant(
  fn: Callable,
  points,
  rotations: int | Sequence = 8,
  *,
  seed: int = 0,
  rtol: float | None = None,
  atol: float | None = None,
  require_nonzero: bool = True,
) -> InvarianceError:
  """Raises AssertionError unless fn(g P) = fn(P) within tolerance for every rotation g.

  Args: as `invariance_error`; rtol (default `default_rtol` of the output dtype) times the
  largest |fn(P)|, plus atol; rtol=0 and atol=0 demand equality. require_nonzero: refuse an
  all-zero fn(P), for which the law holds vacuously. Returns the figures when it passes.
  """
  err = invariance_error(fn, points, rotations, seed=seed)
  _nontrivial(err, require_nonzero, "assert_invariant")
  limit, how = _limit(err, rtol, atol)
  if not err.max_error <= limit:
    raise AssertionError(_report("fn is not rotation-invariant", err, limit, how, points))
  return err


def _symmetry_list(grid: SphericalGrid, which) -> tuple:
  group = symmetry_lib.grid_symmetries(grid)
  return group if which is None else tuple(which)


def _cell_axis(leaf: np.ndarray, m: int, axis: int | None) -> int:
  if axis is not None:
    return axis
  axes = [i for i, n in enumerate(leaf.shape) if n == m]
  if len(axes) != 1:
    raise ValueError(
      f"cannot tell the cell axis of an output of shape {leaf.shape} (M = {m}); pass cell_axis"
    )
  return axes[0]


def permutation_error(
  fn: Callable,
  grid: SphericalGrid,
  *,
  points=None,
  cells=None,
  symmetries: Sequence | None = None,
  cell_axis: int | None = None,
  margin: float | None = None,
) -> InvarianceError:
  """How far fn is from commuting with the grid's symmetries g (non-raising).

  points (..., N, 3): fn maps points to per-cell outputs; compares fn(g P) with fn(P) moved as
    g moves the cells (`symmetries.permute_cells`). Points whose direction lies within `margin`
    of a cell edge (`symmetries.interior_mask`, in any example of a batch) are left out first:
    which cell takes them is decided by rounding, not by the grid.
  cells (..., M, C): fn maps per-cell inputs to per-cell outputs; compares fn(g . x) with
    g . fn(x), g . x = `permute_cells(x, g)` (a cell-level function such as an encoder).
  symmetries: the elements to test (default: all of `grid_symmetries(grid)`).
  cell_axis: the cell axis of fn's outputs (default: the one axis of length M).
  """
  if (points is None) == (cells is None):
    raise ValueError("permutation_error: pass exactly one of points= or cells=")
  elements = _symmetry_list(grid, symmetries)
  dropped = 0
  if points is not None:
    keep = symmetry_lib.interior_mask(grid, points, margin)
    for g in elements:
      keep &= symmetry_lib.interior_mask(grid, np.asarray(_rotate(points, g.rotation)), margin)
    keep = np.all(keep.reshape(-1, keep.shape[-1]), axis=0)  # a point index, in every example
    dropped = int(np.sum(~keep))
    if not keep.any():
      raise ValueError("permutation_error: every point lies on a cell edge; give other points")
    if dropped:
      points = (np.asarray(points) if isinstance(points, np.ndarray) else points)[..., keep, :]
  inputs = points if points is not None else cells
  base_tree = fn(inputs)
  base = _leaves(base_tree)
  state = _new_state()
  m = grid.num_cells
  for k, g in enumerate(elements):
    if points is not None:
      # fn(g P)[perm] against fn(P): cell m of P is cell perm[m] of g P (the report's index is
      # m, in P's numbering).
      moved = _leaves(fn(_rotate(points, g.rotation)))
      moved = [(n, np.take(v, g.permutation, axis=_cell_axis(v, m, cell_axis))) for n, v in moved]
      _compare(base, moved, k, state)
    else:
      axis_in = _cell_axis(np.asarray(cells), m, cell_axis)
      moved = _leaves(fn(np.take(np.asarray(cells), g.inverse, axis=axis_in)))
      want = [(n, np.take(v, g.inverse, axis=_cell_axis(v, m, cell_axis))) for n, v in base]
      _compare(want, moved, k, state)
  rotations = np.stack([g.rotation for g in elements])
  return _finish(base, state, rotations, dropped)


def assert_permutation_equivariant(
  fn: Callable,
  grid: SphericalGrid,
  *,
  points=None,
  cells=None,
  symmetries: Sequence | None = None,
  cell_axis: int | None = None,
  margin: float | None = None,
  rtol: float | None = None,
  atol: float | None = None,
  require_nonzero: bool = True,
) -> InvarianceError:
  """Raises AssertionError unless fn commutes with every symmetry of `grid` within tolerance
  (`permutation_error`'s arguments; rtol / atol / require_nonzero as `assert_invariant`)."""
  err = permutation_error(
    fn,
    grid,
    points=points,
    cells=cells,
    symmetries=symmetries,
    cell_axis=cell_axis,
    margin=margin,
  )
  _nontrivial(err, require_nonzero, "assert_permutation_equivariant")
  limit, how = _limit(err, rtol, atol)
  if not err.max_error <= limit:
    title = f"fn does not commute with the {grid.name} grid's symmetries (M = {grid.num_cells})"
    if points is not None:
      raise AssertionError(_report(title, err, limit, how, points))
    raise AssertionError(_report(title, err, limit, how, cells, what="cell"))
  return err


def equivariance_error(
  pose_fn: Callable,
  points,
  rotations: int | Sequence = 8,
  *,
  seed: int = 0,
  symmetric_axis: int | None = None,
) -> EquivarianceError:
  """Angles (degrees) between pose_fn(g P) and g pose_fn(P) for rotations g.

  pose_fn maps points (..., N, 3) to rotations (..., 3, 3) (object -> frame of the points).
  symmetric_axis: compare only that column (1: the y axis of a y-symmetric object, as the NOCS
  protocol scores bottles, bowls and cans).
  """
  rotations = _rotations(rotations, seed)
  base = np.asarray(pose_fn(points))
  dtype = _least_precise([base.dtype, np.asarray(points).dtype]).name
  base = base.astype(np.float64)
  if base.shape[-2:] != (3, 3):
    raise ValueError(f"pose_fn must return (..., 3, 3) rotations, got shape {base.shape}")
  angles = []
  for g in rotations:
    got = np.asarray(pose_fn(_rotate(points, g)), np.float64)
    want = g @ base
    if symmetric_axis is None:
      angles.append(so3.rotation_angle(got, want))
    else:
      angles.append(so3.axis_direction_angle(got, want, symmetric_axis))
  degrees = np.nan_to_num(np.stack(angles), nan=np.inf)
  worst = np.unravel_index(int(np.argmax(degrees)), degrees.shape)
  return EquivarianceError(
    degrees,
    float(degrees[worst]),
    rotations,
    int(worst[0]),
    tuple(int(i) for i in worst[1:]),
    dtype,
  )


def assert_rotation_equivariant(
  pose_fn: Callable,
  points,
  rotations: int | Sequence = 8,
  *,
  seed: int = 0,
  symmetric_axis: int | None = None,
  max_degrees: float | None = None,
) -> EquivarianceError:
  """Raises AssertionError unless pose_fn(g P) = g pose_fn(P) within `max_degrees` for every g.

  max_degrees default: the points' dtype's `default_rtol` in radians, as degrees (5.7e-8 deg
  in float64, 5.7e-3 deg in float32).
  """
  err = equivariance_error(pose_fn, points, rotations, seed=seed, symmetric_axis=symmetric_axis)
  limit = np.rad2deg(default_rtol(err.dtype)) if max_degrees is None else float(max_degrees)
  if not err.max_degrees <= limit:
    g = err.rotations[err.worst_rotation]
    per = " ".join(f"{a:.1e}" for a in err.degrees.reshape(len(err.rotations), -1).max(axis=1))
    raise AssertionError(
      f"pose_fn is not rotation-equivariant: angle(pose_fn(g P), g pose_fn(P)) = "
      f"{err.max_degrees:.3e} deg > {limit:.3e} deg ({err.dtype})\n"
      f"  worst rotation: #{err.worst_rotation} of {len(err.rotations)}, {so3.describe(g)}\n"
      f"  worst instance: {err.worst_instance or '(unbatched)'}\n"
      f"  per rotation (deg): {per}"
    )
  return err
