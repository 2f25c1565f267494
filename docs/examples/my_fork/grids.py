"""A new spherical grid in one file: the 12 Voronoi cells of an icosahedron's vertices."""

import numpy as np

from sphere_jax.geometry import grids


@grids.register("icosahedron")
def icosahedron_grid(**unused_grid_fields):
  g = (1 + 5**0.5) / 2  # the vertices are the cyclic permutations of (0, +-1, +-g)
  corners = [(0.0, a, b * g) for a in (-1, 1) for b in (-1, 1)]
  vertices = np.array([np.roll(c, k) for c in corners for k in range(3)])
  return grids.voronoi_grid("icosahedron", vertices / np.linalg.norm(vertices, axis=1)[:, None])
