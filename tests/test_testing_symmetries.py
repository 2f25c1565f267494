"""grid_symmetries against independent oracles: healpy's pixelisation (nside 2, 4, 8), the
equirectangular bins' closed-form index maps, the Fibonacci lattice's index reversal, an
icosahedron's 60 rotations; interior_mask and permute_cells on hand-made cases."""

import healpy
import jax.numpy as jnp
import numpy as np
import pytest

from sphere_jax.geometry import grids
from sphere_jax.testing import so3, symmetries

RNG = np.random.default_rng(0)
DIRECTIONS = RNG.standard_normal((20_000, 3))


def _expected_healpix_rotations():
  """k x 90 deg about z, each alone or after the half turn about x: the 8 of the docstring."""
  turns = [so3.axis_angle("z", 90 * k) for k in range(4)]
  return [np.round(t) for t in turns] + [np.round(t @ so3.axis_angle("x", 180)) for t in turns]


@pytest.mark.parametrize("nside, nest", [(2, False), (4, False), (8, False), (4, True)])
def test_healpix_has_exactly_the_8_rotations_and_they_move_healpys_pixels(nside, nest):
  found = symmetries.grid_symmetries(grids.healpix_grid(nside, nest))
  assert len(found) == 8
  key = lambda r: np.round(r).astype(int).tobytes()
  assert {key(g.rotation) for g in found} == {key(r) for r in _expected_healpix_rotations()}
  centres = np.stack(healpy.pix2vec(nside, np.arange(12 * nside**2), nest=nest), axis=1)
  pix = healpy.vec2pix(nside, *DIRECTIONS.T, nest=nest)
  for g in found:
    np.testing.assert_array_equal(g.rotation, np.round(g.rotation))  # exact signed permutation
    # healpy's centres rotate onto healpy's centres in the permutation's order ...
    moved = healpy.vec2pix(nside, *(centres @ g.rotation.T).T, nest=nest)
    np.testing.assert_array_equal(moved, g.permutation)
    # ... and healpy's pixel of g x is the permuted pixel of x, for random directions.
    rotated = healpy.vec2pix(nside, *(DIRECTIONS @ g.rotation.T).T, nest=nest)
    np.testing.assert_array_equal(rotated, g.permutation[pix])


def test_healpix_45_degrees_about_z_is_not_a_symmetry():
  """Polar ring i holds 4 i centres at phi = (j - 1/2) 90 / i deg: a 45 deg turn is i / 2 steps,
  so it maps rings 1 and 3 of each cap (4 + 12 centres) between centres at nside 4."""
  centres = np.stack(healpy.pix2vec(4, np.arange(192)), axis=1)
  moved = centres @ so3.axis_angle("z", 45).T
  off = np.max(moved @ centres.T, axis=1) < 1 - 1e-6
  assert off.sum() == 2 * (4 + 12)
  assert not any(
    abs(so3.rotation_angle(g.rotation) - 45) < 1
    for g in symmetries.grid_symmetries(grids.healpix_grid(4))
  )


def test_healpix_search_is_complete_against_brute_force_over_healpys_centres():
  """Every rotation that maps healpy's nside-2 centres onto themselves, found by trying every
  ordered pair of centres as the image of two fixed ones: 8, the same as grid_symmetries."""
  centres = np.stack(healpy.pix2vec(2, np.arange(48)), axis=1)
  a, b = centres[0], centres[1]
  frame = lambda u, v: np.stack(
    [u, w := (v - (u @ v) * u) / np.linalg.norm(v - (u @ v) * u), np.cross(u, w)], axis=1
  )
  found = set()
  for i in range(48):
    for j in range(48):
      if i == j or abs(centres[i] @ centres[j] - a @ b) > 1e-9:
        continue
      r = frame(centres[i], centres[j]) @ frame(a, b).T
      if np.all(np.max((centres @ r.T) @ centres.T, axis=1) > 1 - 1e-9):
        found.add(np.round(r, 6).tobytes())
  assert len(found) == 8 == len(symmetries.grid_symmetries(grids.healpix_grid(2)))


@pytest.mark.parametrize("n_lat, n_lon", [(12, 16), (5, 7)])
def test_equirectangular_symmetries_are_the_dihedral_index_maps(n_lat, n_lon):
  grid = grids.equirectangular_grid(n_lat, n_lon)
  found = symmetries.grid_symmetries(grid)
  assert len(found) == 2 * n_lon
  i, j = np.divmod(np.arange(n_lat * n_lon), n_lon)
  # Rotation by k columns: (i, j) -> (i, j + k); half turn about the axis at k x 180 / n_lon
  # deg: phi -> k dphi - phi, theta -> pi - theta, i.e. (i, j) -> (n_lat - 1 - i, k - 1 - j).
  maps = {tuple(i * n_lon + (j + k) % n_lon) for k in range(n_lon)}
  maps |= {tuple((n_lat - 1 - i) * n_lon + (k - 1 - j) % n_lon) for k in range(n_lon)}
  assert {tuple(g.permutation) for g in found} == maps
  for g in found:  # each rotation is the one its permutation says, to refit accuracy
    np.testing.assert_allclose(grid.anchors @ g.rotation.T, grid.anchors[g.permutation], atol=1e-6)


@pytest.mark.parametrize("cells", [48, 192])
def test_super_fibonacci_has_the_identity_and_the_index_reversal(cells):
  """z_i = 1 - (2i + 1) / M and phi_i = 2 pi frac(i / Phi) give z_{M-1-i} = -z_i and
  phi_{M-1-i} = c - phi_i (mod 2 pi): a half turn about an equatorial axis, and nothing else."""
  found = symmetries.grid_symmetries(grids.super_fibonacci_grid(cells))
  assert [g.name for g in found][0] == "identity" and len(found) == 2
  np.testing.assert_array_equal(found[1].permutation, np.arange(cells)[::-1])
  assert abs(so3.rotation_angle(found[1].rotation) - 180) < 1e-6
  assert abs(found[1].rotation[2, 2] + 1) < 1e-8  # z -> -z: the axis is equatorial


def test_an_icosahedrons_voronoi_grid_has_60_rotations():
  phi = (1 + 5**0.5) / 2
  corners = [(0.0, a, b * phi) for a in (-1, 1) for b in (-1, 1)]
  vertices = np.array([np.roll(c, k) for c in corners for k in range(3)])
  grid = grids.voronoi_grid(
    "icosahedron_test", vertices / np.linalg.norm(vertices, axis=1)[:, None]
  )
  found = symmetries.grid_symmetries(grid)
  assert len(found) == 60
  angles = sorted({round(float(so3.rotation_angle(g.rotation)), 3) for g in found})
  assert angles == [0.0, 72.0, 120.0, 144.0, 180.0]


def test_interior_mask_flags_directions_on_cell_edges():
  grid = grids.equirectangular_grid(4, 8)
  on_edge = np.array([[1.0, 0.0, 0.3], [0.0, 0.0, 0.0], [np.nan, 0.0, 1.0], [1.0, 1e-9, 0.0]])
  inside = np.array([[np.cos(0.2), np.sin(0.2), 0.3]])
  mask = symmetries.interior_mask(grid, np.concatenate([on_edge, inside]).astype(np.float32))
  np.testing.assert_array_equal(mask, [False, False, False, False, True])
  assert symmetries.interior_mask(grid, DIRECTIONS.astype(np.float32)).mean() > 0.99


def test_permute_cells_moves_values_with_the_cells():
  grid = grids.healpix_grid(2)
  g = symmetries.grid_symmetries(grid)[1]
  values = np.arange(48.0)[:, None] * [1.0, -1.0]
  moved = np.asarray(symmetries.permute_cells(jnp.asarray(values), g))
  np.testing.assert_array_equal(moved[g.permutation], values)  # cell m's value is now at perm[m]
  np.testing.assert_array_equal(g.permutation[g.inverse], np.arange(48))
