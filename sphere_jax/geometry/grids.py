"""Spherical grids of the paper's grid ablation table, behind one interface, plus a registry.

The model bins point directions into M cells and attaches one token to each cell's anchor:

  * 'healpix': HEALPix, 12 nside^2 equal-area cells (the paper's choice; nside 8 -> 768),
    anchors = pixel centres, cells = exact HEALPix pixels (`healpix.vec2pix`).
  * 'equirectangular': uniform bins in polar angle theta in [0, pi] (n_lat rows) and
    azimuth phi in [0, 2 pi) (n_lon columns); the paper uses 28 x 28 = 784 cells. Cell
    i_lat * n_lon + i_lon, anchors at bin centres. theta = pi is clamped into the last row
    and phi wraps. (VI-Net's own 64 x 64 map rounds angles to the nearest index instead;
    the paper describes the ablation grid only as even latitude / longitude division, so
    we take plain bins with centred anchors.)
  * 'super_fibonacci': M = 768 nearly uniform cells from a Fibonacci spiral (see below).

Super-Fibonacci on S^2, the decision. Alexa's Super-Fibonacci spirals (CVPR 2022) sample
S^3 (unit quaternions, i.e. SO(3)): sample i at s = i + 1/2 gets an equal-volume radius
sqrt(s / M) and two azimuths 2 pi s / sqrt(2) and 2 pi s / psi. A grid on the 2-sphere has
one fewer dimension, and the same construction there - equal-area height plus one
irrational azimuth step - is the spherical Fibonacci lattice that Super-Fibonacci extends
(Gonzalez 2010; Keinert et al. 2015):

    z_i = 1 - (2 i + 1) / M,   phi_i = 2 pi frac(i / Phi),   Phi = (1 + sqrt 5) / 2.

The literal alternative, rotating a fixed axis by Alexa's M quaternions (the Hopf map), is
far less uniform on S^2: at M = 768 its anchors cluster and its cells differ several-fold in
area, while the lattice's are nearly equal, close to HEALPix's (docs/performance.md, "Measured
choices inside the code"; tests/test_grids.py asserts the lattice's bounds). The paper
calls the Super-Fibonacci grid "nearly uniform" and places it just below HEALPix, which fits
the lattice, so the lattice is what we implement. Cells are the Voronoi cells of
the anchors (a direction goes to its nearest anchor; ties to the lowest index).

Every `cell_of` maps xyz (..., 3) (any length, any float dtype) to int32 (...) cell ids in
[0, M), is pure jnp and jit/vmap-able. For all grids the zero vector is binned as +z
(into the cell containing the north pole) and a direction with a non-finite component
gets -1, an id that `jax.ops.segment_*` and `projection.project_to_cells` drop.

A research fork adds a grid with `@register(name)` on a factory returning a `SphericalGrid`
(`voronoi_grid` makes one from any anchors) and selects it with `config.model.grid = name`;
CONTRIBUTING.md has a tested example.
"""

import functools
import math
import operator
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sphere_jax.geometry import healpix
from sphere_jax.registry import Registry

GRID_NAMES = ("healpix", "equirectangular", "super_fibonacci")
_GOLDEN_RATIO = (1 + math.sqrt(5)) / 2


class SphericalGrid(NamedTuple):
  """A partition of the sphere into `num_cells` cells, each with an anchor direction."""

  name: str
  num_cells: int  # M, static
  anchors: np.ndarray  # (M, 3) float32 unit vectors, read-only NumPy constant
  cell_of: Callable  # xyz (..., 3) -> int32 (...) cell ids in [0, M)


def _positive_int(value, what: str) -> int:
  try:
    if isinstance(value, bool):
      raise TypeError
    n = operator.index(value)
  except TypeError:
    raise ValueError(f"{what} must be a positive int, got {value!r}.") from None
  if n < 1:
    raise ValueError(f"{what} must be a positive int, got {n}.")
  return n


def _frozen(anchors: np.ndarray) -> np.ndarray:
  anchors = np.ascontiguousarray(anchors, dtype=np.float32)
  anchors.flags.writeable = False  # shared by every caller through the cache
  return anchors


def _float_xyz(xyz):
  xyz = jnp.asarray(xyz)
  if xyz.ndim < 1 or xyz.shape[-1] != 3:
    raise ValueError(f"cell_of: xyz must have shape (..., 3), got {xyz.shape}.")
  return xyz.astype(jnp.promote_types(xyz.dtype, jnp.float32))


def _finite(xyz):
  return jnp.all(jnp.isfinite(xyz), axis=-1)


# --- HEALPix -----------------------------------------------------------------------------


def healpix_grid(nside: int = 8, nest: bool = False) -> SphericalGrid:
  """HEALPix grid with 12 nside^2 cells; RING order unless `nest`."""
  healpix.nside2npix(nside)  # validates nside
  return _healpix_grid(int(nside), bool(nest))


_jit_anchors = jax.jit(healpix.anchors, static_argnums=0, static_argnames="nest")


@functools.cache
def _healpix_grid(nside: int, nest: bool) -> SphericalGrid:
  # Evaluated even when the model is built inside a trace (nnx.eval_shape, jit), as one jitted
  # call: op by op, its few hundred small ops each compiled on every start-up cost seconds
  # (most of building a model); one program compiles once and the persistent cache keeps it.
  with jax.ensure_compile_time_eval():
    anchors = np.asarray(_jit_anchors(nside, nest=nest))
  return SphericalGrid(
    name="healpix",
    num_cells=healpix.nside2npix(nside),
    anchors=_frozen(anchors),
    cell_of=functools.partial(healpix.vec2pix, nside, nest=nest),
  )


# --- Equirectangular ---------------------------------------------------------------------


def equirectangular_grid(n_lat: int = 28, n_lon: int = 28) -> SphericalGrid:
  """Uniform theta x phi bins: n_lat rows from the north pole, n_lon columns from phi = 0."""
  return _equirectangular_grid(_positive_int(n_lat, "n_lat"), _positive_int(n_lon, "n_lon"))


@functools.cache
def _equirectangular_grid(n_lat: int, n_lon: int) -> SphericalGrid:
  theta = (np.arange(n_lat) + 0.5) * (np.pi / n_lat)
  phi = (np.arange(n_lon) + 0.5) * (2 * np.pi / n_lon)
  theta, phi = np.meshgrid(theta, phi, indexing="ij")  # cell = i_lat * n_lon + i_lon
  anchors = np.stack(
    [np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=-1
  ).reshape(-1, 3)

  @jax.jit
  def cell_of(xyz):
    xyz = _float_xyz(xyz)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    dtype = xyz.dtype
    zero = (x == 0) & (y == 0) & (z == 0)
    # atan2 of (rho, z) is accurate at the poles (arccos is not) and needs no unit length.
    theta = jnp.arctan2(jnp.hypot(x, y), z)
    phi = jnp.arctan2(y, x)
    phi = jnp.where(phi < 0, phi + jnp.asarray(2 * np.pi, dtype), phi)
    i_lat = jnp.floor(theta * jnp.asarray(n_lat / np.pi, dtype)).astype(jnp.int32)
    i_lon = jnp.floor(phi * jnp.asarray(n_lon / (2 * np.pi), dtype)).astype(jnp.int32)
    # theta = pi belongs to the last row; phi rounding up to 2 pi wraps to column 0.
    cell = jnp.minimum(i_lat, n_lat - 1) * n_lon + i_lon % n_lon
    cell = jnp.where(zero, 0, cell)
    return jnp.where(_finite(xyz), cell, -1).astype(jnp.int32)

  return SphericalGrid("equirectangular", n_lat * n_lon, _frozen(anchors), cell_of)


# --- Super-Fibonacci (spherical Fibonacci lattice) ---------------------------------------


def fibonacci_anchors(num_cells: int) -> np.ndarray:
  """(M, 3) float64 spherical Fibonacci lattice (module docstring), z from +1 down to -1."""
  m = _positive_int(num_cells, "num_cells")
  i = np.arange(m, dtype=np.float64)
  z = 1 - (2 * i + 1) / m
  phi = 2 * np.pi * np.mod(i / _GOLDEN_RATIO, 1.0)
  rho = np.sqrt((1 - z) * (1 + z))
  return np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=-1)


def super_fibonacci_grid(num_cells: int = 768) -> SphericalGrid:
  """Voronoi cells of the `num_cells`-point spherical Fibonacci lattice."""
  return _super_fibonacci_grid(_positive_int(num_cells, "num_cells"))


@functools.cache
def _super_fibonacci_grid(num_cells: int) -> SphericalGrid:
  return voronoi_grid("super_fibonacci", fibonacci_anchors(num_cells))


# --- Voronoi cells of any anchors ---------------------------------------------------------


def voronoi_grid(name: str, anchors) -> SphericalGrid:
  """The grid whose cells are the Voronoi cells of `anchors` (M, 3) unit vectors.

  A direction goes to its nearest anchor (largest dot product; ties to the lowest index). This
  is the Super-Fibonacci grid's rule, and the quickest way to try a new set of anchors.
  """
  anchors = np.asarray(anchors, np.float64)
  if anchors.ndim != 2 or anchors.shape[1] != 3 or len(anchors) < 1:
    raise ValueError(f"{name}: anchors must have shape (M, 3), got {anchors.shape}.")
  if not np.all(np.abs(np.linalg.norm(anchors, axis=1) - 1) < 1e-6):
    raise ValueError(f"{name}: anchors must be finite unit vectors.")
  anchors = _frozen(anchors)

  @jax.jit  # also when called eagerly, so that the scores below stay fused
  def cell_of(xyz):
    xyz = _float_xyz(xyz)
    a = jnp.asarray(anchors, xyz.dtype)
    # Nearest anchor = largest dot product (scale-free, so xyz need not be unit length).
    # Written elementwise rather than as a matmul: XLA fuses it into the argmax, so the
    # (..., M) scores are never stored (N = 2048 points, M = 768), and no reduced-precision
    # (TF32) matmul can misplace directions near cell edges. argmax ties -> lowest index.
    x, y, z = (xyz[..., k, None] for k in range(3))
    scores = x * a[:, 0] + y * a[:, 1] + z * a[:, 2]
    cell = jnp.argmax(scores, axis=-1).astype(jnp.int32)  # zero vector: all 0 -> anchor 0
    return jnp.where(_finite(xyz), cell, -1)

  return SphericalGrid(name, len(anchors), anchors, cell_of)


# --- Selection by name -------------------------------------------------------------------

# name -> factory(**get's keyword arguments) -> SphericalGrid; the built-ins first, then the
# grids research forks add with `register`.
_GRIDS: Registry[Callable[..., SphericalGrid]] = Registry(
  "grid", field="model.grid", decorator="grids.register"
)


def register(name: str):
  """Decorator: makes `factory(**grid_fields) -> SphericalGrid` the grid `model.grid = name`.

  The factory is called with `get`'s keyword arguments (nside, nest, equirect_shape,
  fibonacci_cells) and reads those it needs; the model caches the grid it returns. A taken
  name (built-in or registered) is a ValueError.
  """
  return _GRIDS.register(name)


def names() -> tuple[str, ...]:
  """The built-in grid names, then the registered ones."""
  return _GRIDS.names()


@register("healpix")
def _healpix_factory(*, nside, nest, **_):
  return healpix_grid(nside, nest)


@register("equirectangular")
def _equirectangular_factory(*, equirect_shape, **_):
  shape = tuple(equirect_shape)
  if len(shape) != 2:
    raise ValueError(f"equirect_shape must be (n_lat, n_lon), got {equirect_shape!r}.")
  return equirectangular_grid(*shape)


@register("super_fibonacci")
def _super_fibonacci_factory(*, fibonacci_cells, **_):
  return super_fibonacci_grid(fibonacci_cells)



def get(
  name: str,
  *,
  nside: int = 8,
  nest: bool = False,
  equirect_shape: tuple[int, int] = (28, 28),
  fibonacci_cells: int = 768,
) -> SphericalGrid:
  """The grid called `name`; only that grid's own arguments are read (and validated).

  Called by the model as `get(cfg.grid, nside=cfg.nside, nest=cfg.nest,
  equirect_shape=tuple(cfg.equirect_shape), fibonacci_cells=cfg.fibonacci_cells)`.

  Raises:
    ValueError: for an unknown name (listing the grids) or bad arguments of that grid.
    TypeError: when a registered factory returns something other than a `SphericalGrid`.
  """
  grid = _GRIDS.get(name)(
    nside=nside, nest=nest, equirect_shape=equirect_shape, fibonacci_cells=fibonacci_cells
  )
  if not isinstance(grid, SphericalGrid):
    kind = type(grid).__name__
    raise TypeError(f"grid {name!r}: its factory returned a {kind}, not a SphericalGrid")
  return grid
