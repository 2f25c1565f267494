"""sphere_jax.testing.checks: figures on hand-computed cases, failure reports, tolerances."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sphere_jax.geometry import grids
from sphere_jax.testing import checks, so3, symmetries

RZ90 = np.round(so3.axis_angle("z", 90))
P = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])


def x_coordinate(points):
  return np.asarray(points)[..., 0]


def test_invariance_error_on_a_hand_computed_case():
  # Rz(90) P = [[0, 1, 0], [-2, 0, 0]]: x goes from (1, 0) to (0, -2), differences (1, 2).
  err = checks.invariance_error(x_coordinate, P, [RZ90])
  assert (err.max_error, err.scale, err.relative) == (2.0, 1.0, 2.0)
  assert (err.worst_rotation, err.worst_index, err.expected, err.got) == (0, (1,), 0.0, -2.0)
  np.testing.assert_array_equal(err.per_rotation, [2.0])
  assert err.dtype == "float64" and err.dropped_points == 0


def test_assert_invariant_reports_the_worst_rotation_entry_and_point():
  with pytest.raises(AssertionError) as info:
    checks.assert_invariant(x_coordinate, P, [np.eye(3), RZ90])
  text = str(info.value)
  assert "max |difference| = 2.000e+00 > tolerance 1.000e-09" in text
  assert "worst rotation: #1 of 2, 90 deg about (0, 0, 1)" in text
  assert "worst entry: output index (1,): expected 0, got -2" in text
  assert "input point (1,): [0.0, 2.0, 0.0]" in text
  assert "per rotation: 0.0e+00 2.0e+00" in text


def test_pytree_outputs_name_the_worst_leaf():
  fn = lambda p: {"radius": np.linalg.norm(p, axis=-1), "x": x_coordinate(p)}
  err = checks.invariance_error(fn, P, [RZ90])
  assert err.worst_leaf == "['x']" and err.max_error == 2.0
  checks.assert_invariant(lambda p: {"radius": np.linalg.norm(p, axis=-1)}, P, 4)


def test_tolerances_follow_the_output_dtype():
  assert checks.default_rtol(np.float64) == 1e-9 and checks.default_rtol(np.float32) == 1e-4
  assert checks.default_rtol(jnp.bfloat16) == 3e-2 and checks.default_rtol(np.int32) == 0
  points = np.random.default_rng(0).standard_normal((100, 3)).astype(np.float32)
  norm = jax.jit(lambda p: jnp.linalg.norm(p, axis=-1))
  err = checks.assert_invariant(norm, points, 4)  # float32 rounding passes ...
  assert err.dtype == "float32" and 0 < err.relative < 1e-5
  with pytest.raises(AssertionError, match=r"\(exact\)"):  # ... but is not bit-exact
    checks.assert_invariant(norm, points, 4, rtol=0, atol=0)
  # The sorted |coordinates| are bit-exactly invariant under the 24 signed permutations.
  sorted_abs = lambda p: np.sort(np.abs(np.asarray(p)), axis=-1)
  checks.assert_invariant(sorted_abs, points, so3.exact_quarter_turns(), rtol=0, atol=0)
  # An error of 1e-3 relative fails float32's default and passes rtol=1e-2.
  leaky = lambda p: np.linalg.norm(p, axis=-1) * (1 + 1e-3 * np.asarray(p)[..., :1].T[0])
  with pytest.raises(AssertionError):
    checks.assert_invariant(leaky, points, 4)
  checks.assert_invariant(leaky, points, 4, rtol=1e-2)


def test_a_vacuous_check_is_refused():
  with pytest.raises(AssertionError, match="zero everywhere"):
    checks.assert_invariant(lambda p: np.zeros(len(p)), P)
  checks.assert_invariant(lambda p: np.zeros(len(p)), P, require_nonzero=False)
  with pytest.raises(ValueError, match="proper rotation"):
    checks.invariance_error(x_coordinate, P, [np.diag([1.0, 1.0, -1.0])])


GRID = grids.healpix_grid(2)
GROUP = symmetries.grid_symmetries(GRID)


def test_cell_mode_figures_of_an_equivariant_and_a_position_dependent_function():
  cells = np.random.default_rng(1).standard_normal((48, 3))
  checks.assert_permutation_equivariant(lambda x: 2 * x, GRID, cells=cells, rtol=0, atol=0)
  # + a per-cell offset (a position embedding): fn(g.x) - g.fn(x) = offset - offset[inverse].
  offset = np.arange(48.0)[:, None]
  err = checks.permutation_error(lambda x: x + offset, GRID, cells=cells)
  want = max(np.abs(offset[:, 0] - offset[g.inverse, 0]).max() for g in GROUP)
  assert err.max_error == want > 0
  with pytest.raises(AssertionError, match="healpix grid's symmetries"):
    checks.assert_permutation_equivariant(lambda x: x + offset, GRID, cells=cells)


def cell_counts(grid, turn=None):
  cell_of = jax.jit(grid.cell_of)
  turn = np.eye(3) if turn is None else turn
  return lambda p: np.bincount(np.asarray(cell_of(np.asarray(p) @ turn.T)), minlength=48)


def test_points_mode_drops_edge_points_and_catches_a_turned_binning():
  points = np.random.default_rng(2).standard_normal((300, 3))
  points[0] = [0.0, 0.0, 0.0]  # no direction: dropped
  points[1] = [1.0, 0.0, 0.0]  # on a HEALPix edge (phi = 0 is a face boundary): dropped
  err = checks.assert_permutation_equivariant(cell_counts(GRID), GRID, points=points, rtol=0)
  assert err.dropped_points == 2
  with pytest.raises(AssertionError, match="worst rotation"):
    turned = cell_counts(GRID, so3.axis_angle("z", 10))
    checks.assert_permutation_equivariant(turned, GRID, points=points)


def kabsch(reference):
  """pose_fn: the rotation R with points ~ R reference (float64 SVD, an independent fit)."""

  def pose(points):
    u, _, vt = np.linalg.svd(np.asarray(points).T @ reference)
    return u @ np.diag([1, 1, np.sign(np.linalg.det(u @ vt))]) @ vt

  return pose


def test_rotation_equivariance_of_a_fit_and_its_broken_variants():
  rng = np.random.default_rng(3)
  reference = rng.standard_normal((20, 3))
  points = reference @ so3.haar_rotations(1, 4)[0].T + 0.01 * rng.standard_normal((20, 3))
  err = checks.assert_rotation_equivariant(kabsch(reference), points, 6)
  assert err.degrees.shape == (6,) and err.max_degrees < 1e-10
  with pytest.raises(AssertionError, match="not rotation-equivariant") as info:
    checks.assert_rotation_equivariant(lambda p: kabsch(reference)(p).T, points, 6)
  assert "worst rotation: #" in str(info.value)
  # A spin about the object's own y axis that depends on the input: wrong as a rotation,
  # right for a y-symmetric object.
  spin = lambda p: kabsch(reference)(p) @ so3.axis_angle("y", 40 * float(np.asarray(p)[0, 0]))
  with pytest.raises(AssertionError):
    checks.assert_rotation_equivariant(spin, points, 6)
  checks.assert_rotation_equivariant(spin, points, 6, symmetric_axis=1)
