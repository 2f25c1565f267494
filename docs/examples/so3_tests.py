"""A fork's SO(3) tests with sphere_jax.testing: `pytest -p sphere_jax.testing tests/`."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given

from sphere_jax import testing as so3t
from sphere_jax.geometry import grids, projection
from sphere_jax.testing import strategies as so3st


def centroid_distance(points):
  """The fork's new point feature: each point's distance to the centroid, (N, 3) -> (N, 1)."""
  centred = points - jnp.mean(points, axis=-2, keepdims=True)
  return jnp.linalg.norm(centred, axis=-1, keepdims=True)


@given(so3st.point_clouds(32), so3st.rotations())
def test_the_feature_is_rotation_invariant(points, g):
  with jax.enable_x64(True):  # float64: the tolerance is then 1e-9 of the feature's scale
    so3t.assert_invariant(centroid_distance, jnp.asarray(points), [g])


def test_its_projection_follows_the_grids_symmetries():
  grid = grids.equirectangular_grid(6, 8)  # the fork's grid: grids.get("its_name")
  assert len(so3t.grid_symmetries(grid)) == 16  # 8 turns about z, 8 half turns

  def cells(points):
    feats = centroid_distance(points)
    return projection.project_to_cells(points, feats, grid.cell_of(points), grid.num_cells)

  points = np.random.default_rng(0).normal(size=(200, 3)) * 0.2
  so3t.assert_permutation_equivariant(cells, grid, points=points)  # float32 tolerance


def test_the_pose_fit_is_rotation_equivariant(so3_rotations):
  reference = np.random.default_rng(1).normal(size=(20, 3))

  def pose(points):  # Kabsch: the rotation R with points ~ R reference
    u, _, vt = np.linalg.svd(np.asarray(points).T @ reference)
    return u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt

  so3t.assert_rotation_equivariant(pose, reference @ so3_rotations[0].T, so3_rotations)
