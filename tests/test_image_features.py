"""Tests for sphere_jax.models.image_features.

Oracles: torch's F.interpolate(bilinear, align_corners=False) + gather, stored in
tests/fixtures/dinov2/reference.npz by the fixture script; a float64 NumPy upsample-then-gather
written from aten's upsample_bilinear2d formula; jax.image.resize; and the official DINOv2 tokens.
"""

import pathlib

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
from flax import nnx

from sphere_jax import config
from sphere_jax.models import image_features as imf

FIXTURES = pathlib.Path(__file__).parent / "fixtures" / "dinov2"
CROP = 224


def _numpy_upsample(tokens: np.ndarray, size: int) -> np.ndarray:
  """aten upsample_bilinear2d (align_corners=False) of (h, w, D) to (size, size, D), float64."""

  def taps(in_size):
    src = np.maximum((np.arange(size) + 0.5) * (in_size / size) - 0.5, 0.0)
    i0 = np.floor(src).astype(int)
    i1 = np.where(i0 < in_size - 1, i0 + 1, i0)
    lam = src - i0
    return i0, i1, 1.0 - lam, lam

  r0, r1, a0, a1 = taps(tokens.shape[0])
  c0, c1, b0, b1 = taps(tokens.shape[1])
  t = tokens.astype(np.float64)
  rows = a0[:, None, None] * t[r0] + a1[:, None, None] * t[r1]  # (size, w, D)
  return b0[None, :, None] * rows[:, c0] + b1[None, :, None] * rows[:, c1]


_point_features = jax.jit(imf.point_image_features, static_argnames="crop_size")


def test_normalize_image_is_imagenet_normalisation():
  image = np.random.default_rng(0).integers(0, 256, (2, 5, 7, 3), dtype=np.uint8)
  want = (image / 255.0 - [0.485, 0.456, 0.406]) / [0.229, 0.224, 0.225]
  got = imf.normalize_image(jnp.asarray(image))
  assert got.dtype == jnp.float32
  np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
  with pytest.raises(ValueError, match="uint8"):
    imf.normalize_image(jnp.zeros((2, 5, 7, 3), jnp.float32))


def test_point_features_match_torch_upsample_then_gather():
  ref = np.load(FIXTURES / "reference.npz")
  tokens = jnp.asarray(ref["tokens"][0])  # (16, 16, 32) official x_prenorm tokens
  got = _point_features(tokens, jnp.asarray(ref["pixel_index"]), crop_size=CROP)
  want = ref["point_features"]  # torch, including the four corners and edges
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())


@pytest.mark.parametrize("grid", [(16, 16), (14, 14), (5, 9)])
def test_point_features_equal_full_upsample_at_every_pixel(grid):
  tokens = np.random.default_rng(1).normal(size=(*grid, 4)).astype(np.float32)
  every_pixel = jnp.arange(CROP * CROP, dtype=jnp.int32)
  got = np.asarray(_point_features(jnp.asarray(tokens), every_pixel, crop_size=CROP))
  full = _numpy_upsample(tokens, CROP)
  np.testing.assert_allclose(got, full.reshape(-1, 4), rtol=1e-5, atol=1e-5)
  # jax.image.resize is an independent implementation of the same half-pixel bilinear upsample.
  resized = jax.image.resize(jnp.asarray(tokens), (CROP, CROP, 4), "bilinear")
  np.testing.assert_allclose(got, np.asarray(resized).reshape(-1, 4), rtol=1e-5, atol=1e-5)


def test_point_features_vmap_over_batch_and_differentiate():
  rng = np.random.default_rng(2)
  tokens = jnp.asarray(rng.normal(size=(3, 16, 16, 8)), jnp.float32)
  index = jnp.asarray(rng.integers(0, CROP * CROP, (3, 50)), jnp.int32)
  out = jax.jit(jax.vmap(imf.point_image_features))(tokens, index)
  assert out.shape == (3, 50, 8)
  np.testing.assert_allclose(out[1], _point_features(tokens[1], index[1], crop_size=CROP))
  grad = jax.jit(jax.grad(lambda t: jnp.sum(imf.point_image_features(t, index[0]))))(tokens[0])
  # Bilinear weights of each pixel sum to one, so the gradient of the sum is the point count.
  np.testing.assert_allclose(jnp.sum(grad), 50 * 8, rtol=1e-5)


def _model_cfg(**dinov2_fields) -> ml_collections.ConfigDict:
  cfg = config.model_config()
  cfg.dinov2.update(dinov2_fields)
  return cfg


def test_build_none_and_unknown():
  assert imf.build_image_backbone("none", _model_cfg(), rngs=nnx.Rngs(0)) == (None, 0)
  with pytest.raises(ValueError, match=r"'vit_h'.*'dinov2', 'resnet18', 'none'"):
    imf.build_image_backbone("vit_h", _model_cfg(), rngs=nnx.Rngs(0))


def test_build_dinov2_from_checkpoint_matches_official_tokens():
  ref = np.load(FIXTURES / "reference.npz")
  cfg = _model_cfg(checkpoint=str(FIXTURES / "vit_tiny.pth"), depth=2, embed_dim=32, num_heads=2)
  backbone, dim = imf.build_image_backbone("dinov2", cfg, rngs=nnx.Rngs(0))
  assert dim == 32
  graphdef, state = nnx.split(backbone)
  tokens = jax.jit(lambda s, x: nnx.merge(graphdef, s)(x))(state, jnp.asarray(ref["image"]))
  want = ref["tokens"]
  np.testing.assert_allclose(tokens, want, rtol=1e-4, atol=1e-4 * np.abs(want).max())


def test_build_dinov2_random_init_and_the_trainable_filter():
  cfg = _model_cfg(depth=1, embed_dim=32, num_heads=2)

  class Net(nnx.Module):  # a stand-in for the rotation network holding the backbone
    def __init__(self, rngs):
      self.image_backbone, dim = imf.build_image_backbone("dinov2", cfg, rngs=rngs)
      self.head = nnx.Linear(dim, 2, rngs=rngs)

  net = nnx.eval_shape(lambda: Net(nnx.Rngs(0)))
  assert isinstance(net.image_backbone, imf.FrozenDinoV2)
  trainable = nnx.to_flat_state(nnx.state(net, imf.TRAINABLE))
  assert sorted(p for p, _ in trainable) == [("head", "bias"), ("head", "kernel")]
  frozen = nnx.state(net, nnx.All(nnx.Param, nnx.PathContains("dinov2")))
  assert sum(x.size for x in jax.tree.leaves(frozen)) > 0
  out = jax.eval_shape(lambda m, x: m(x), net.image_backbone, jnp.zeros((2, 28, 28, 3), jnp.uint8))
  assert out.shape == (2, 2, 2, 32)


def test_build_resnet18():
  dims = []

  def build():
    module, dim = imf.build_image_backbone("resnet18", _model_cfg(), rngs=nnx.Rngs(0))
    dims.append(dim)
    return module

  backbone = nnx.eval_shape(build)  # shapes only: no 11M-parameter init
  assert isinstance(backbone, imf.ResNet18Backbone) and dims == [512]
  out = jax.eval_shape(lambda m, x: m(x), backbone, jnp.zeros((2, CROP, CROP, 3), jnp.uint8))
  assert out.shape == (2, 14, 14, 512)
  assert len(nnx.to_flat_state(nnx.state(backbone, imf.TRAINABLE))) > 0
