"""Tests for sphere_jax.geometry.projection against a NumPy loop with VI-Net's semantics.

Points live on a 1/64 grid, so every squared radius is exact in float32 and float64 and
radius comparisons (ties, the max_radius cut) cannot depend on the precision: the float64
oracle and the float32 code must agree exactly.
"""

import functools

import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sphere_jax.geometry.projection import project_to_cells

N, C, M = 48, 5, 24


def _oracle(points, feats, cell_ids, num_cells, max_radius):
  """VI-Net's kernel run sequentially: cells start at radius 0, strictly greater replaces."""
  best = np.zeros(num_cells)
  winner = np.full(num_cells, -1)
  for i, (p, c) in enumerate(zip(np.asarray(points, np.float64), np.asarray(cell_ids))):
    r = np.sqrt(p @ p)
    if 0 <= c < num_cells and r <= max_radius and r > best[c]:
      best[c], winner[c] = r, i
  cell_feats = np.where(winner[:, None] >= 0, np.asarray(feats)[np.maximum(winner, 0)], 0)
  return cell_feats, winner >= 0, winner


def _random_example(rng, n=N, num_cells=M):
  points = rng.integers(-40, 41, size=(n, 3)) / 64
  # Exact radius ties: sign flips and copies of earlier points into the same cell.
  points[n // 2 :: 3] = points[: n // 6 + 1][: len(points[n // 2 :: 3])] * [-1, 1, -1]
  points[5] = 0.0  # radius 0 never wins
  ids = rng.integers(-1, num_cells - 4, size=n)  # cells M-4.. stay empty; -1 is dropped
  ids[n // 2 :: 3] = ids[: n // 6 + 1][: len(ids[n // 2 :: 3])]
  ids[7] = num_cells + 3  # out of range: dropped
  feats = rng.normal(size=(n, C))
  return points.astype(np.float32), feats.astype(np.float32), ids.astype(np.int32)


def _assert_matches_oracle(points, feats, ids, max_radius, out):
  cell_feats, occupied = (np.asarray(o) for o in out)
  expected, expected_occupied, _ = _oracle(points, feats, ids, M, max_radius)
  np.testing.assert_array_equal(occupied, expected_occupied)
  np.testing.assert_array_equal(cell_feats, expected.astype(np.float32))


_project = jax.jit(functools.partial(project_to_cells, num_cells=M))


def test_matches_oracle_random():
  rng = np.random.default_rng(0)
  for _ in range(5):
    points, feats, ids = _random_example(rng)
    for max_radius in (0.6, 0.625, 10.0):
      out = _project(points, feats, ids, max_radius=max_radius)
      _assert_matches_oracle(points, feats, ids, max_radius, out)


def test_semantics_on_constructed_cases():
  g = 1 / 64
  points = np.array(
    [
      [0, 0, 0],  # 0: cell 0, radius 0 -> never wins; cell 0 stays empty
      [24 * g, 32 * g, 0],  # 1: cell 1, radius exactly 0.625 = max_radius -> eligible
      [0, 32 * g, 0],  # 2: cell 1, radius 0.5
      [0, 0, 32 * g],  # 3: cell 2, radius 0.5
      [0, 0, -32 * g],  # 4: cell 2, radius 0.5, tie -> index 3 wins
      [32 * g, 0, 0],  # 5: cell 2, radius 0.5, tie
      [41 * g, 0, 0],  # 6: cell 3, radius > max_radius -> cell 3 empty
      [np.nan, 0, 0],  # 7: cell 4, NaN -> ignored
      [8 * g, 0, 0],  # 8: cell 4, radius 0.125 wins
      [30 * g, 0, 0],  # 9: cell -1 -> ignored
      [30 * g, 0, 0],  # 10: cell 5 = M -> ignored
    ],
    np.float32,
  )
  ids = np.array([0, 1, 1, 2, 2, 2, 3, 4, 4, -1, 5], np.int32)
  feats = np.arange(11 * 2, dtype=np.float32).reshape(11, 2) + 1
  cell_feats, occupied = project_to_cells(points, feats, ids, num_cells=5, max_radius=0.625)
  np.testing.assert_array_equal(occupied, [False, True, True, False, True])
  np.testing.assert_array_equal(cell_feats, [[0, 0], feats[1], feats[3], [0, 0], feats[8]])


def test_vmapped_batch_matches_oracle():
  rng = np.random.default_rng(1)
  batch = [_random_example(rng) for _ in range(4)]
  points, feats, ids = (np.stack(t) for t in zip(*batch))
  f = jax.jit(jax.vmap(functools.partial(project_to_cells, num_cells=M, max_radius=0.6)))
  cell_feats, occupied = f(points, feats, ids)
  assert cell_feats.shape == (4, M, C) and occupied.shape == (4, M)
  for b in range(4):
    _assert_matches_oracle(points[b], feats[b], ids[b], 0.6, (cell_feats[b], occupied[b]))


def test_gradient_is_one_hot_of_winners():
  rng = np.random.default_rng(2)
  points, feats, ids = _random_example(rng)
  points[9] = [np.nan, 0, 0]
  weights = rng.normal(size=(M, C)).astype(np.float32)

  def loss(points, feats):
    cell_feats, _ = project_to_cells(points, feats, ids, num_cells=M, max_radius=0.6)
    return jnp.sum(weights * cell_feats)

  d_points, d_feats = jax.jit(jax.grad(loss, argnums=(0, 1)))(points, feats)
  _, _, winner = _oracle(points, feats, ids, M, 0.6)
  expected = np.zeros((N, C), np.float32)
  for m in np.flatnonzero(winner >= 0):
    expected[winner[m]] = weights[m]
  assert (winner >= 0).sum() >= 5 and (winner < 0).sum() >= 4  # both kinds present
  np.testing.assert_array_equal(d_feats, expected)
  np.testing.assert_array_equal(d_points, np.zeros_like(points))  # no path through radii


def test_dtypes_empty_and_validation():
  points, feats, ids = _random_example(np.random.default_rng(3))
  cell_feats, _ = project_to_cells(points, feats.astype(jnp.bfloat16), ids, num_cells=M)
  assert cell_feats.dtype == jnp.bfloat16
  cell_feats, occupied = project_to_cells(np.zeros((0, 3)), np.zeros((0, C)), np.zeros(0, int), 7)
  assert cell_feats.shape == (7, C) and not occupied.any() and not cell_feats.any()
  assert occupied.dtype == jnp.bool_ and occupied.shape == (7,)  # as with points (a mask)
  for bad in (0, 24.0, True):
    with pytest.raises(ValueError, match="num_cells"):
      project_to_cells(points, feats, ids, num_cells=bad)
  with pytest.raises(ValueError, match="num_cells"):  # a traced count is not static
    jax.jit(lambda m: project_to_cells(points, feats, ids, num_cells=m))(M)
  with pytest.raises(ValueError, match="points"):
    project_to_cells(points[:, :2], feats, ids, num_cells=M)
  with pytest.raises(ValueError, match="feats"):
    project_to_cells(points, feats[:-1], ids, num_cells=M)
  with pytest.raises(ValueError, match="cell_ids"):
    project_to_cells(points, feats, ids.astype(np.float32), num_cells=M)


@settings(max_examples=40, deadline=None)
@given(
  hnp.arrays(np.int32, (N, 3), elements=st.integers(-40, 40)),
  hnp.arrays(np.int32, (N,), elements=st.integers(-1, M)),
  hnp.arrays(np.float32, (N, C), elements=st.floats(-10, 10, width=32)),
)
def test_matches_oracle_on_hypothesis_values(grid_points, ids, feats):
  points = grid_points.astype(np.float32) / 64
  _assert_matches_oracle(points, feats, ids, 0.6, _project(points, feats, ids, max_radius=0.6))
