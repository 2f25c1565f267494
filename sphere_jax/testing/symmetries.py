"""The finite rotation group of a spherical grid: the rotations that map its cells onto its cells.

For a rotation g with g a_m = a_{perm[m]} for every anchor a_m, and cells that move with their
anchors (cell_of(g x) = perm[cell_of(x)]), the projection of a rotated cloud is the permuted
projection of the cloud, exactly: projection(g P)[perm] = projection(P). `grid_symmetries`
finds these g for any `SphericalGrid` by search, and checks each on the grid's own `cell_of`:

  * HEALPix (any nside, RING or NESTED): 8 elements, the rotations by k x 90 deg about z, each
    alone or after the half turn about x (the pixelisation's 4-fold azimuthal symmetry and its
    north-south symmetry; 45 deg about z maps the equatorial belt's pixels, but not those of
    the polar rings with an odd count per quadrant). They are signed permutation matrices, so
    g P is exact in floating point.
  * equirectangular n_lat x n_lon: 2 n_lon elements, the n_lon rotations by multiples of
    360 / n_lon deg about z, and the n_lon half turns about the equatorial axes at multiples of
    180 / n_lon deg from x (theta -> pi - theta, phi -> 2 alpha - phi keep the bins).
  * Super-Fibonacci: 2 elements, the identity and one half turn. The lattice z_i = 1 - (2i+1)/M,
    phi_i = 2 pi frac(i / Phi) has z_{M-1-i} = -z_i and phi_{M-1-i} = c - phi_i (mod 2 pi), so the
    half turn about the equatorial axis at azimuth c / 2 reverses the index; the irrational
    azimuth step leaves no other rotation. Voronoi grids of irregular anchors: the identity.
  * a fork's grid: whatever its anchors and cells allow (an icosahedron's vertices: 60).

The search. A rotation is fixed by the images of two non-parallel anchors a0, a1, and a
symmetry maps each anchor to an anchor with the same sorted distances to its nearest anchors.
So for every anchor b with a0's distance profile and every anchor c with c . b = a1 . a0, the
rotation taking (a0, a1) to (b, c) is a candidate; it is kept when it maps every anchor within
`tolerance` of an anchor, one-to-one. Its matrix is then refitted on all M pairs (Kabsch,
float64) and snapped to exact 0 / +-1 entries when it is within 1e-6 of a signed permutation.
Each kept rotation is then checked on the cells: for 4096 fixed random directions away from any
cell edge (`interior_mask`), cell_of(g x) must equal perm[cell_of(x)]; a rotation that maps the
anchors but not the cells is left out. Finally the set is checked to be a group (closed under
composition), so a tolerance problem shows as an error, never as a wrong group.
"""

import functools
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from sphere_jax.geometry.grids import SphericalGrid
from sphere_jax.testing import so3

_PROFILE_NEIGHBOURS = 6  # distance-profile length used to pair anchors
_SNAP = 1e-6  # entries this close to 0 / +-1 are snapped (a signed permutation matrix)
_CHECK_DIRECTIONS = 4096


class GridSymmetry(NamedTuple):
  """One rotation of a grid's symmetry group and its action on the cells."""

  rotation: np.ndarray  # (3, 3) float64: g
  permutation: np.ndarray  # (M,) int64: g a_m = a_{permutation[m]}, cell m -> cell permutation[m]
  name: str  # so3.describe(g)

  @property
  def inverse(self) -> np.ndarray:
    """(M,) the inverse permutation: permuted = cells[inverse] puts cell m's value at perm[m]."""
    return np.argsort(self.permutation)


def permute_cells(values, symmetry: GridSymmetry, axis: int = -2):
  """The per-cell array `values` moved as g moves the cells: out[..., perm[m], ...] = values[m].

  This is what a g-equivariant per-cell function must give for g P when it gives `values` for
  P (axis: the cell axis of `values`, -2 for (..., M, C)).
  """
  return jnp.take(jnp.asarray(values), jnp.asarray(symmetry.inverse), axis=axis)


def grid_symmetries(grid: SphericalGrid, *, tolerance: float = 1e-5) -> tuple[GridSymmetry, ...]:
  """The rotations mapping `grid`'s cells onto its cells, identity first (module docstring).

  Args:
    grid: any `SphericalGrid` (`sphere_jax.geometry.grids.get(...)`, or a fork's).
    tolerance: how far (chord length) a rotated anchor may lie from an anchor; the built-in
      grids' float32 anchors are within 1e-6 of their ideal positions.

  Raises:
    AssertionError: when the found rotations do not form a group (a tolerance too loose or too
      tight for this grid's anchors), naming the offending pair.
  """
  anchors = np.asarray(grid.anchors, np.float64)
  key = (grid.name, grid.num_cells, anchors.tobytes(), float(tolerance))
  if key not in _CACHE:
    _CACHE[key] = _find(grid, anchors, tolerance)
  return _CACHE[key]


_CACHE: dict = {}


def _find(grid: SphericalGrid, anchors: np.ndarray, tolerance: float) -> tuple:
  if anchors.ndim != 2 or anchors.shape != (grid.num_cells, 3):
    raise ValueError(f"grid {grid.name!r}: anchors {anchors.shape} != ({grid.num_cells}, 3)")
  anchors = anchors / np.linalg.norm(anchors, axis=1, keepdims=True)
  identity = GridSymmetry(np.eye(3), np.arange(len(anchors)), "identity")
  rotations = _anchor_rotations(anchors, tolerance)
  directions = np.random.default_rng(0).standard_normal((_CHECK_DIRECTIONS, 3))
  base_cells, interior = _cells_and_interior(grid, directions)
  found = [identity]
  for rotation, perm in rotations:
    if np.array_equal(perm, identity.permutation):
      continue
    rotated = np.asarray(grid.cell_of(jnp.asarray(directions @ rotation.T, jnp.float32)))
    keep = interior & _cells_and_interior(grid, directions @ rotation.T)[1]
    if np.array_equal(rotated[keep], perm[base_cells[keep]]):
      found.append(GridSymmetry(rotation, perm, so3.describe(rotation)))
  _check_group(grid, found)
  return tuple(found)


def _anchor_rotations(anchors: np.ndarray, tolerance: float) -> list:
  """(rotation, permutation) pairs mapping the anchors onto themselves (module docstring)."""
  m = len(anchors)
  if m < 3:
    return []  # one or two anchors: a continuous family, not a finite group; identity only
  gram = anchors @ anchors.T
  k = min(_PROFILE_NEIGHBOURS, m - 1)
  profile = -np.sort(-gram, axis=1)[:, 1 : k + 1]  # largest dots after the anchor itself
  a0 = 0
  others = np.flatnonzero(np.abs(gram[a0]) < 1 - 1e-6)
  if not len(others):
    return []  # all anchors on one axis
  a1 = others[np.argmax(gram[a0, others])]  # the nearest non-parallel anchor
  frame0 = _frame(anchors[a0], anchors[a1])
  dot_tol = 2 * tolerance
  images = np.flatnonzero(np.all(np.abs(profile - profile[a0]) < dot_tol, axis=1))
  probe = np.linspace(0, m - 1, min(m, 16)).astype(int)
  out, seen = [], set()
  for b in images:
    for c in np.flatnonzero(np.abs(gram[b] - gram[a0, a1]) < dot_tol):
      if abs(gram[b, c]) > 1 - 1e-6:
        continue
      rotation = _frame(anchors[b], anchors[c]) @ frame0.T
      if not _maps_onto(anchors[probe] @ rotation.T, anchors, tolerance):
        continue
      perm = _nearest(anchors @ rotation.T, anchors, tolerance)
      if perm is None or tuple(perm) in seen:
        continue
      seen.add(tuple(perm))
      out.append((_snap(_kabsch(anchors, anchors[perm])), perm))
  return out


def _frame(u: np.ndarray, v: np.ndarray) -> np.ndarray:
  """(3, 3) orthonormal columns: u, v's part orthogonal to u, their cross product."""
  w = v - (u @ v) * u
  w /= np.linalg.norm(w)
  return np.stack([u, w, np.cross(u, w)], axis=1)


def _nearest(points: np.ndarray, anchors: np.ndarray, tolerance: float) -> np.ndarray | None:
  """Index of each point's anchor when every point lies within `tolerance` of a distinct one."""
  dots = points @ anchors.T
  idx = np.argmax(dots, axis=1)
  chord_sq = 2 - 2 * dots[np.arange(len(points)), idx]
  if np.any(chord_sq > tolerance**2) or len(np.unique(idx)) != len(idx):
    return None
  return idx


def _maps_onto(points, anchors, tolerance) -> bool:
  dots = points @ anchors.T
  return bool(np.all(2 - 2 * np.max(dots, axis=1) <= tolerance**2))


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
  """The rotation R minimising sum |R src_i - dst_i|^2 (float64 SVD, reflection-corrected)."""
  u, _, vt = np.linalg.svd(dst.T @ src)
  d = np.sign(np.linalg.det(u @ vt))
  return u @ np.diag([1.0, 1.0, d]) @ vt


def _snap(rotation: np.ndarray) -> np.ndarray:
  """Exact 0 / +-1 entries for a rotation within _SNAP of a signed permutation matrix."""
  rounded = np.round(rotation)
  if np.all(np.abs(rotation - rounded) < _SNAP) and np.allclose(rounded @ rounded.T, np.eye(3)):
    return rounded + 0.0  # no negative zeros
  return rotation


@functools.cache
def _margin(dtype_name: str) -> float:
  """Default `interior_mask` margin in radians: far above the rounding of a rotated direction
  (1e-7 rad in float32, 1e-15 in float64) and of a refitted rotation (1e-9), far below a cell."""
  return 1e-4 if dtype_name in ("float32", "bfloat16", "float16") else 1e-6


def interior_mask(grid: SphericalGrid, points, margin: float | None = None) -> np.ndarray:
  """(...) bool: True where the direction of points (..., 3) is at least ~`margin` radians
  from every cell edge of `grid`, i.e. its cell cannot change under rounding.

  Decided with the grid's own `cell_of`: a direction is interior when it and its six
  neighbours at angle `margin` (along +-x, +-y, +-z projected on the tangent plane) share a
  cell. A direction within margin / sqrt(3) of an edge has at least one neighbour across it.
  The zero vector and non-finite points are never interior. margin None: 1e-6 for float64
  points, 1e-4 otherwise.
  """
  points = np.asarray(points)
  dtype = np.float64 if points.dtype == np.float64 else np.float32
  if margin is None:
    margin = _margin(np.dtype(dtype).name)
  flat = points.reshape(-1, 3).astype(np.float64)
  with np.errstate(invalid="ignore", divide="ignore"):
    unit = flat / np.linalg.norm(flat, axis=1, keepdims=True)
  ok = np.all(np.isfinite(unit), axis=1)
  unit = np.where(ok[:, None], unit, [0.0, 0.0, 1.0])
  offsets = np.concatenate([np.eye(3), -np.eye(3)])  # (6, 3)
  tangent = offsets[:, None, :] - (unit @ offsets.T).T[:, :, None] * unit[None]
  norm = np.linalg.norm(tangent, axis=-1, keepdims=True)
  tangent = np.where(norm > 1e-3, tangent / np.maximum(norm, 1e-300), 0.0)
  moved = unit[None] + margin * tangent  # (6, P, 3)
  stack = np.concatenate([unit[None], moved]).reshape(-1, 3).astype(dtype)
  cells = np.asarray(grid.cell_of(jnp.asarray(stack))).reshape(7, -1)
  return (ok & np.all(cells == cells[:1], axis=0)).reshape(points.shape[:-1])


def _cells_and_interior(grid, directions) -> tuple[np.ndarray, np.ndarray]:
  cells = np.asarray(grid.cell_of(jnp.asarray(directions, jnp.float32)))
  return cells, interior_mask(grid, directions.astype(np.float32))


def _check_group(grid: SphericalGrid, elements: list[GridSymmetry]) -> None:
  """Closure: the composition of any two elements (as permutations) is an element."""
  perms = {tuple(e.permutation): e for e in elements}
  for a in elements:
    for b in elements:
      composed = a.permutation[b.permutation]  # g_a g_b: m -> perm_b[m] -> perm_a[perm_b[m]]
      if tuple(composed) not in perms:
        raise AssertionError(
          f"grid {grid.name!r}: the symmetries found are not a group: ({a.name}) after "
          f"({b.name}) is not among them; try another tolerance"
        )
