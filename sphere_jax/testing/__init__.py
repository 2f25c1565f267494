"""`sphere_jax.testing`: SO(3) property tests for sphere-jax and its forks (docs/testing.md).

  from sphere_jax import testing as so3t
  so3t.assert_invariant(my_feature, points)                    # fn(g P) = fn(P)
  so3t.assert_permutation_equivariant(my_projection, grid, points=points)
  so3t.assert_rotation_equivariant(my_pose, points)            # R(g P) = g R(P)
  so3t.grid_symmetries(grid)                                   # the grid's rotation group
  so3t.strategies.rotations(), .point_clouds(64), ...          # hypothesis strategies

Modules: `so3` (Haar rotations, angles), `symmetries` (grid_symmetries, interior_mask,
permute_cells), `checks` (the checks and their figures), `strategies` (hypothesis: imported
on first use, so everything else works without hypothesis installed), `plugin` (the pytest
plugin: `pytest -p sphere_jax.testing` loads it through `pytest_plugins` below).
"""

import importlib

from sphere_jax.testing.checks import (
  EquivarianceError,
  InvarianceError,
  assert_invariant,
  assert_permutation_equivariant,
  assert_rotation_equivariant,
  default_rtol,
  equivariance_error,
  invariance_error,
  permutation_error,
)
from sphere_jax.testing.so3 import haar_rotations, rotation_angle
from sphere_jax.testing.symmetries import (
  GridSymmetry,
  grid_symmetries,
  interior_mask,
  permute_cells,
)

# `pytest -p sphere_jax.testing` registers this package as a plugin; pytest then loads these.
pytest_plugins = ["sphere_jax.testing.plugin"]

__all__ = [
  "EquivarianceError",
  "GridSymmetry",
  "InvarianceError",
  "assert_invariant",
  "assert_permutation_equivariant",
  "assert_rotation_equivariant",
  "default_rtol",
  "equivariance_error",
  "grid_symmetries",
  "haar_rotations",
  "interior_mask",
  "invariance_error",
  "permutation_error",
  "permute_cells",
  "rotation_angle",
]  # `strategies` is not in it: `import *` must work without hypothesis


def __getattr__(name: str):
  """`sphere_jax.testing.strategies` on first use: a clear ImportError without hypothesis."""
  if name == "strategies":
    return importlib.import_module("sphere_jax.testing.strategies")
  raise AttributeError(f"module 'sphere_jax.testing' has no attribute {name!r}")
