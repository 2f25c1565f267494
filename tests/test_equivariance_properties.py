"""The SO(3) laws the model is built on, checked with sphere_jax.testing on the real modules.

The networks come from the model builder (models/build.py) on `configs/synthetic.py:size=tiny`
with one switch each, not from hand-built layers:
  * every point feature (RGB, radius, ColorPointNet++ with each grouping, HP-PPF) is invariant
    under any rotation, in float64;
  * for every grid and each of its symmetries, projection(g P)[perm] = projection(P) exactly;
  * the encoder without its position embedding commutes with the grid's permutations, and so
    does the whole rotation network (with the embedding it does not: a measurement, not a law);
  * RANSAC-Umeyama is equivariant: R(g A, O) = g R(A, O);
  * and the checks fail on broken functions (PointNet++ with xyz, the embedding switched on).

Ties, the one place exactness depends on the input: a direction within rounding of a cell edge
may land in either cell after g (its cell is then decided by the last bit of a float
operation, not by the grid), and of two distinct points in one cell whose radii agree to
rounding either may win. The first are left out by `interior_mask` (margin 1e-6 rad), the
second by `_without_radius_near_ties`; exact ties (duplicate points) stay, since a duplicate
rotates to a duplicate and both sides then pick the lowest index.
"""

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from hypothesis import given, settings

from sphere_jax import testing as so3t
from sphere_jax.config import load_config_file
from sphere_jax.geometry import grids, procrustes, projection
from sphere_jax.models import build
from sphere_jax.testing import strategies as so3st

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = load_config_file(os.path.join(REPO, "configs", "synthetic.py:size=tiny"))
N = TINY.data.num_points  # 128
FEW = settings(so3st.CI, max_examples=4)


def model_config(**changes):
  m = TINY.model.copy_and_resolve_references()
  for path, value in changes.items():
    node, *keys = path.split("__")
    target = m
    for key in [node, *keys][:-1]:
      target = target[key]
    target[[node, *keys][-1]] = value
  return m


def rotation_network(**changes):
  model = build.rotation_model(model_config(**changes), rngs=nnx.Rngs(0))
  model.eval()
  return model


def as_float64(model):
  """The model with every floating state leaf in float64 (call inside jax.enable_x64)."""
  graphdef, state = nnx.split(model)
  cast = lambda a: jnp.asarray(a, jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a
  return nnx.merge(graphdef, jax.tree.map(cast, state))


@functools.partial(jax.jit, static_argnums=0)
def _groups(graphdef, state, points, rgb):
  model = nnx.merge(graphdef, state)
  pixels = jnp.zeros(points.shape[:2], jnp.int32)
  image = jnp.zeros((points.shape[0], model.crop_size, model.crop_size, 3), jnp.uint8)
  return model.point_feature_groups(points, rgb, pixels, image)


def feature_groups(model, rgb):
  """points (1, N, 3) -> the model's named point features (a dict: each leaf is checked)."""
  graphdef, state = nnx.split(model)
  return lambda points: _groups(graphdef, state, points, rgb)


# -- every point feature is rotation-invariant (float64) -------------------------------------

BACKBONES = {
  "colorpointnet2 (dense grouping)": dict(point_backbone="colorpointnet2"),
  "colorpointnet2 (segment grouping)": dict(
    point_backbone="colorpointnet2", pointnet2__grouping="segment"
  ),
  "hp_ppf": dict(
    point_backbone="hp_ppf", ppf__num_points=64, ppf__normal_neighbors=8, ppf__rings=(8, 16, 64)
  ),
}
# HP-PPF's normals are not defined everywhere, and there it is not invariant (rounding picks):
# * a normal is the eigenvector of a neighbourhood's smallest covariance eigenvalue; when the
#   `normal_neighbors` nearest points hold fewer than three non-collinear distinct positions (a
#   collinear set; exact duplicates: 8 nearest = 4 copies of 2 points) that eigenvalue is
#   double and the normal any unit vector of a plane (measured: 0.32 on a duplicates cloud);
# * its sign makes n . p >= 0, undefined at p = 0 (near_origin clouds hold the origin itself).
# Those kinds are left out for HP-PPF alone; ColorPointNet++ (distances only) takes every kind.
KINDS = {"hp_ppf": ("gaussian", "ball", "planar", "outliers")}


@pytest.mark.parametrize("name", BACKBONES)
def test_point_features_are_rotation_invariant_float64(name):
  with jax.enable_x64(True):
    model = as_float64(rotation_network(**BACKBONES[name]))

    @FEW
    @given(so3st.coloured_clouds(N, kinds=KINDS.get(name, so3st.CLOUD_KINDS)), so3st.rotations())
    def check(cloud, g):
      fn = feature_groups(model, jnp.asarray(cloud.rgb[None]))
      err = so3t.assert_invariant(fn, jnp.asarray(cloud.points[None]), [g, *so3t.haar_rotations(2)])
      assert err.dtype == "float64"

    check()
    groups = feature_groups(model, jnp.zeros((1, N, 3)))(jnp.zeros((1, N, 3)) + 0.1)
    assert {"rgb", "radius"} < set(groups)  # every feature of the config was checked


def test_pointnet2_with_xyz_fails_the_invariance_check():
  """The paper's PointNet++ ablation concatenates neighbour offsets: not invariant, and the
  check says where."""
  cloud = so3st._colours(so3st._cloud("ball", N, 1, 0.5), 2, 1.0)
  with jax.enable_x64(True):
    model = as_float64(rotation_network(point_backbone="pointnet2"))
    fn = feature_groups(model, jnp.asarray(cloud.rgb[None]))
    with pytest.raises(AssertionError, match="not rotation-invariant") as info:
      so3t.assert_invariant(fn, jnp.asarray(cloud.points[None]), 2)
  assert "output['pointnet2']" in str(info.value) and "worst rotation: #" in str(info.value)


# -- projection(g P)[perm] = projection(P), exactly, for every grid symmetry ------------------

# name: (grid, the order of its symmetry group)
GRIDS = {
  "healpix nside 2": (grids.healpix_grid(2), 8),
  "healpix nside 4 nested": (grids.healpix_grid(4, nest=True), 8),
  "equirectangular 6 x 8": (grids.equirectangular_grid(6, 8), 16),
  "equirectangular 5 x 7": (grids.equirectangular_grid(5, 7), 14),
  "super_fibonacci 48": (grids.super_fibonacci_grid(48), 2),
}


def _without_radius_near_ties(grid, points, feats):
  """Drops the later of two distinct points of one cell whose radii agree to 1e-12."""
  cells = np.asarray(grid.cell_of(jnp.asarray(points)))
  radius = np.linalg.norm(points, axis=1)
  keep = np.ones(len(points), bool)
  for i in range(len(points)):
    same = (cells[:i] == cells[i]) & keep[:i]
    close = np.abs(radius[:i] - radius[i]) <= 1e-12 * radius[i]
    if np.any(same & close & np.any(points[:i] != points[i], axis=1)):
      keep[i] = False
  return points[keep], feats[keep]


@functools.cache
def _projector(name):
  grid = GRIDS[name][0]
  return jax.jit(lambda p, f: projection.project_to_cells(p, f, grid.cell_of(p), grid.num_cells))


@pytest.mark.parametrize("name", GRIDS)
def test_projection_commutes_exactly_with_the_grids_symmetries(name):
  grid, order = GRIDS[name]
  group = so3t.grid_symmetries(grid)
  assert len(group) == order

  @FEW
  @given(so3st.point_clouds(64))
  def check(points):
    feats = np.random.default_rng(len(points)).standard_normal((len(points), 4))
    keep = so3t.interior_mask(grid, points)
    for g in group:
      keep &= so3t.interior_mask(grid, points @ g.rotation.T)
    points, feats = _without_radius_near_ties(grid, points[keep], feats[keep])
    if not len(points):
      return
    fn = lambda p: _projector(name)(jnp.asarray(p), jnp.asarray(feats))
    so3t.assert_permutation_equivariant(
      fn, grid, points=points, rtol=0, atol=0, require_nonzero=False
    )

  with jax.enable_x64(True):
    check()


def test_projection_commutes_exactly_in_float32_with_healpix():
  grid = GRIDS["healpix nside 4 nested"][0]
  points = so3st._cloud("ball", 200, 3, 0.5).astype(np.float32)
  feats = np.random.default_rng(4).standard_normal((200, 4)).astype(np.float32)
  fn = lambda p: _projector("healpix nside 4 nested")(jnp.asarray(p), jnp.asarray(feats))
  err = so3t.assert_permutation_equivariant(fn, grid, points=points, rtol=0, atol=0)
  assert err.dtype == "float32" and err.dropped_points == 0 and len(err.rotations) == 8


# -- the encoder and the rotation network commute with the grid's permutations ----------------


@jax.jit
def _encode(graphdef, state, cells):
  return nnx.merge(graphdef, state)(cells)


def _encoder_fn(model, zero_embedding: bool):
  encoder = model.encoder
  if zero_embedding:
    encoder.pos_embed[...] = jnp.zeros_like(encoder.pos_embed[...])
  graphdef, state = nnx.split(encoder)
  return lambda cells: _encode(graphdef, state, jnp.asarray(cells))


def test_encoder_without_position_embedding_is_permutation_equivariant():
  model = rotation_network()
  cells = np.random.default_rng(5).standard_normal((2, model.num_cells, TINY.model.width))
  with pytest.raises(AssertionError, match="grid's symmetries"):  # the learned embedding
    so3t.assert_permutation_equivariant(_encoder_fn(model, False), model.grid, cells=cells)
  so3t.assert_permutation_equivariant(_encoder_fn(model, True), model.grid, cells=cells)


@functools.partial(jax.jit, static_argnums=0)
def _nocs(graphdef, state, points, rgb, category):
  model = nnx.merge(graphdef, state)
  pixels = jnp.zeros(points.shape[:2], jnp.int32)
  image = jnp.zeros((points.shape[0], model.crop_size, model.crop_size, 3), jnp.uint8)
  return model(points, rgb, pixels, image, category)


@pytest.mark.parametrize("grid", ["healpix", "equirectangular"])
def test_rotation_network_without_position_embedding_commutes_with_grid_symmetries(grid):
  """Invariant features, projected, then attention: the NOCS of g P is that of P, moved with
  the cells. The class embedding and per-class head (CPU default) keep the law."""
  model = rotation_network(grid=grid, equirect_shape=(4, 6))
  model.encoder.pos_embed[...] = jnp.zeros_like(model.encoder.pos_embed[...])
  cloud = so3st._colours(so3st._cloud("ball", N, 6, 0.5), 7, 1.0)
  graphdef, state = nnx.split(model)
  rgb, category = jnp.asarray(cloud.rgb[None], jnp.float32), jnp.array([2])
  fn = lambda p: _nocs(graphdef, state, jnp.asarray(p, jnp.float32), rgb, category)
  points = cloud.points[None].astype(np.float32)
  err = so3t.assert_permutation_equivariant(fn, model.grid, points=points)
  assert len(err.rotations) == (8 if grid == "healpix" else 12)


# -- RANSAC-Umeyama: R(g A, O) = g R(A, O) ------------------------------------------------------


def test_ransac_umeyama_is_rotation_equivariant_float64():
  rng = np.random.default_rng(8)
  nocs = rng.standard_normal((48, 3))
  nocs /= np.linalg.norm(nocs, axis=1, keepdims=True)
  anchors = nocs @ so3t.haar_rotations(1, 9)[0].T + 0.05 * rng.standard_normal((48, 3))
  anchors[:10] = rng.standard_normal((10, 3))  # outliers
  solve = jax.jit(
    lambda a: (
      procrustes.ransac_umeyama(
        jax.random.PRNGKey(3), jnp.asarray(nocs), a, num_hypotheses=32, sample_size=5
      ).rotation
    )
  )

  with jax.enable_x64(True):

    @FEW
    @given(so3st.rotations())
    def check(g):
      so3t.assert_rotation_equivariant(lambda a: solve(jnp.asarray(a)), anchors, [g])

    check()
    broken = lambda a: solve(jnp.asarray(a)).T  # R^T: the inverse, not equivariant
    with pytest.raises(AssertionError, match="not rotation-equivariant"):
      so3t.assert_rotation_equivariant(broken, anchors, 3)
