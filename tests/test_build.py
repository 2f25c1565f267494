"""Tests of sphere_jax/models/build.py: the SO(3)-invariance of the point features the builder
makes from each shipped config (not only of hand-built networks), in float64.

The configs' level tables are shrunk (fewer points and channels: compile time), the backbone
choice and every other field are the config's own, so a builder that fed ColorPointNet++ its
xyz again fails here. The oracle is the law itself: features of R p equal those of p; the
pointnet2 ablation (xyz in) is the control that must break it.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from scipy.spatial.transform import Rotation

from sphere_jax.config import load_config_file
from sphere_jax.models import build

SMALL = dict(
  npoints=(32, 16, 8, 4),
  radii=((0.15, 0.3), (0.3, 0.45), (0.45, 0.6), (0.6, 0.9)),
  nsamples=(4, 8),
  sa_mlps=((8,), (8,), (8,), (8,)),
  fp_mlps=((8,), (8,), (8,), (8,)),
)
N = 64


def _model(spec: str):
  c = load_config_file(spec).model
  c.pointnet2.update(SMALL)
  c.update(image_features="none", nside=2, width=8, num_layers=1, num_heads=2)
  return build.rotation_model(c, rngs=nnx.Rngs(0))


@functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})
def _features(model, points, rgb):
  pixel = jnp.zeros(points.shape[:2], jnp.int32)
  image = jnp.zeros((points.shape[0], model.crop_size, model.crop_size, 3), jnp.uint8)
  return model.point_features(points, rgb, pixel, image)


def _turned_and_base(model):
  rng = np.random.default_rng(0)
  points = rng.uniform(-0.4, 0.4, (1, N, 3))
  rgb = rng.uniform(0, 1, (1, N, 3))
  rot = Rotation.random(random_state=5).as_matrix()
  with jax.enable_x64(True):
    graphdef, state = nnx.split(model)
    model = nnx.merge(graphdef, jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), state))
    model.eval()
    base = np.asarray(_features(model, jnp.asarray(points), jnp.asarray(rgb)))
    turned = np.asarray(_features(model, jnp.asarray(points @ rot.T), jnp.asarray(rgb)))
  return base, turned


@pytest.mark.parametrize("spec", ["synthetic", "real275", "camera25", "housecat6d"])
def test_the_point_features_of_every_shipped_config_are_rotation_invariant(spec):
  model = _model(spec)
  assert (model.point_backbone is not None) == (spec != "synthetic")  # the CPU default has none
  base, turned = _turned_and_base(model)
  assert np.abs(base).max() > 1e-2  # not trivially zero
  np.testing.assert_allclose(turned, base, atol=1e-8, rtol=0)


def test_the_pointnet2_ablation_from_its_switch_is_not_invariant():
  """The control: configs/real275.py:backbone=pointnet2 gives xyz to the backbone."""
  model = _model("real275:backbone=pointnet2")
  base, turned = _turned_and_base(model)
  assert np.abs(turned - base).max(-1).mean() > 1e-3
