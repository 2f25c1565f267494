"""The assembled SpherePose model: parameter budget, forward contract, a smoke training run."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx
from scipy.spatial.transform import Rotation

from sphere_jax import losses
from sphere_jax.config import default_config
from sphere_jax.models import build
from sphere_jax.models.spherepose import FROZEN, TRAINABLE, SpherePose, count_params


def _abstract(cfg):
  return nnx.eval_shape(lambda: build.pose_model(cfg, rngs=nnx.Rngs(params=0, dropout=1)))


@pytest.mark.parametrize("layers, paper_millions", [(2, 25.7), (4, 26.1), (6, 26.5), (8, 26.9)])
def test_parameter_budget_matches_paper_table_fps(layers, paper_millions):
  cfg = default_config().model
  cfg.num_layers = layers
  model = _abstract(cfg)
  total = count_params(model)
  assert abs(total / 1e6 - paper_millions) < 0.15, total
  # The pieces the paper's tables name exactly.
  assert count_params(model.rotation.point_backbone) == 1_389_664  # ColorPointNet++
  assert count_params(model.rotation.image_backbone) == 22_056_576  # DINOv2 ViT-S/14
  # Only DINOv2 is frozen.
  assert count_params(model, FROZEN) == 22_056_576
  assert count_params(model, TRAINABLE) == total - 22_056_576


def test_pointnet2_ablation_parameter_count():
  cfg = default_config().model
  cfg.point_backbone = "pointnet2"
  assert count_params(_abstract(cfg).rotation.point_backbone) == 1_391_104


def _inputs(rng, b, n, crop):
  points = rng.normal(size=(b, n, 3)).astype(np.float32)
  points *= (0.3 / np.linalg.norm(points, axis=-1, keepdims=True)) * rng.uniform(0.3, 1, (b, n, 1))
  rgb = rng.uniform(size=(b, n, 3)).astype(np.float32)
  pixel = rng.integers(0, crop * crop, size=(b, n)).astype(np.int32)
  image = rng.integers(0, 256, size=(b, crop, crop, 3)).astype(np.uint8)
  category = rng.integers(0, 6, size=(b,)).astype(np.int32)
  return points, rgb, pixel, image, category


def test_forward_contract_and_batch_independence():
  """Paper shapes (N = 2048, nside 8 -> M = 768, C = 128); DINOv2 depth cut to 1 for CI time."""
  cfg = default_config().model
  cfg.dinov2.depth = 1
  cfg.num_layers = 2
  model = build.pose_model(cfg, rngs=nnx.Rngs(params=0, dropout=1))
  model.eval()
  graphdef, state = nnx.split(model)

  @jax.jit
  def forward(state, points, rgb, pixel, image, category):
    m = nnx.merge(graphdef, state)
    centroid = points.mean(axis=1, keepdims=True)
    t, s = m.ts(points - centroid, rgb, category)
    return m.rotation(points, rgb, pixel, image), t, s

  args = _inputs(np.random.default_rng(0), 8, 2048, cfg.crop_size)
  nocs, t, s = forward(state, *args)
  assert nocs.shape == (8, 768, 3) and t.shape == (8, 3) and s.shape == (8, 3)
  np.testing.assert_allclose(np.linalg.norm(nocs, axis=-1), 1.0, atol=1e-5)
  assert np.all(np.isfinite(t)) and np.all(np.isfinite(s))
  # Inference-mode BatchNorm: instance 3 gives the same result whatever shares its batch. The
  # batch of eight copies of it keeps the shape, so nothing compiles twice.
  copies = forward(state, *(np.repeat(a[3:4], 8, axis=0) for a in args))
  for full, single in zip((nocs, t, s), copies):
    np.testing.assert_allclose(np.repeat(np.asarray(full)[3:4], 8, 0), single, atol=2e-5)


def test_per_class_nocs_head_is_the_shared_head_of_each_class():
  """The per_class head with class k's columns set to a shared head gives that head's output."""
  cfg = default_config().model
  cfg.update(nside=2, image_features="none", point_backbone="none", width=16, num_layers=1)
  shared = build.rotation_model(cfg, rngs=nnx.Rngs(0))
  cfg.nocs_head = "per_class"
  per_class = build.rotation_model(cfg, rngs=nnx.Rngs(0))  # same draws up to the head's last layer
  points, rgb, pixel, image, _ = _inputs(np.random.default_rng(1), 3, 64, cfg.crop_size)
  category = np.array([4, 0, 9], np.int32)  # 9 is not a class
  kernel = np.asarray(per_class.head_out.kernel[...]).copy()
  bias = np.asarray(per_class.head_out.bias[...]).copy()
  for k in (4, 0):
    kernel[:, 3 * k : 3 * k + 3] = shared.head_out.kernel[...]
    bias[3 * k : 3 * k + 3] = shared.head_out.bias[...]
  per_class.head_out.kernel[...] = jnp.asarray(kernel)
  per_class.head_out.bias[...] = jnp.asarray(bias)
  want = np.asarray(shared(points, rgb, pixel, image))
  got = np.asarray(per_class(points, rgb, pixel, image, jnp.asarray(category)))
  np.testing.assert_allclose(got[:2], want[:2], atol=1e-6)
  assert np.all(np.isnan(got[2]))
  assert per_class.head_out.kernel.shape == (16, 18)
  with pytest.raises(ValueError, match="need the instances' category ids"):
    per_class(points, rgb, pixel, image)


def test_class_embedding_conditions_every_cell_on_the_category():
  cfg = default_config().model
  cfg.update(nside=2, image_features="none", point_backbone="none", width=16, num_layers=1)
  cfg.class_embedding = True
  model = build.rotation_model(cfg, rngs=nnx.Rngs(0))
  points, rgb, pixel, image, _ = _inputs(np.random.default_rng(2), 1, 64, cfg.crop_size)
  run = lambda c: np.asarray(model(points, rgb, pixel, image, jnp.asarray([c], jnp.int32)))
  assert np.abs(run(1) - run(2)).max() > 1e-3  # the embedding reaches the output
  assert np.all(np.isnan(run(-1)))
  model.class_embed.embedding[...] = jnp.zeros_like(model.class_embed.embedding[...])
  np.testing.assert_array_equal(run(1), run(2))  # ... and nothing else depends on the class


def _asymmetric_shape(rng, n):
  """Points on a box of three unequal sides with a knob on one face: no rotational symmetry.

  Like a normalised object, the surface surrounds the origin, so most cells of a coarse grid
  hold a point. (A thin bracket through the origin left most cells empty; an empty cell's
  NOCS can only be learnt through attention to its neighbours, which 50 steps barely start.)
  """
  half = np.array([0.3, 0.2, 0.12])
  m = n - n // 8
  box = rng.uniform(-half, half, (m, 3))
  face = rng.integers(0, 3, m)
  box[np.arange(m), face] = rng.choice([-1.0, 1.0], m) * half[face]
  knob = rng.uniform([0.3, 0.05, 0.0], [0.4, 0.15, 0.1], (n - m, 3))
  return np.concatenate([box, knob]).astype(np.float32)


# Each grid has 48 cells: HEALPix nside 2, a 4 x 12 equirectangular grid, 48 Fibonacci cells.
# Over seeds 0-3 the error falls to 0.07-0.14x of its initial value from the default
# anchor-Fourier position embedding, and to 0.19-0.40x from the ViT-style trunc-normal one.
@pytest.mark.parametrize("pos_embed_init", ["anchor_fourier", "trunc_normal"])
@pytest.mark.parametrize("grid", ["healpix", "equirectangular", "super_fibonacci"])
def test_smoke_training_halves_anchor_error(grid, pos_embed_init):
  cfg = default_config().model
  cfg.update(
    grid=grid,
    nside=2,
    equirect_shape=(4, 12),
    fibonacci_cells=48,
    image_features="none",
    point_backbone="none",
    width=64,
    num_layers=2,
    num_heads=4,
    pos_embed_init=pos_embed_init,
  )
  rng = np.random.default_rng(0)
  shape = _asymmetric_shape(rng, 256)
  b = 4
  rots = Rotation.random(b, random_state=1).as_matrix()  # Haar-uniform
  points = jnp.asarray(np.einsum("bij,nj->bni", rots, shape))
  # Colour by object coordinates, as a textured object would look: RGB is SO(3)-invariant.
  rgb = jnp.asarray(np.broadcast_to(np.clip(shape + 0.5, 0, 1), points.shape))
  pixel = jnp.zeros(points.shape[:2], jnp.int32)
  image = jnp.zeros((b, cfg.crop_size, cfg.crop_size, 3), jnp.uint8)

  model = build.rotation_model(cfg, rngs=nnx.Rngs(0))
  graphdef, params, rest = nnx.split(model, nnx.Param, ...)
  target = jnp.einsum("mi,bij->bmj", model.anchors, rots)  # O_gt = R^T A
  loss_fn = jax.vmap(losses.get("hyperbolic_l2"))
  optimizer = optax.adam(3e-3)

  def anchor_error(params):
    nocs = nnx.merge(graphdef, params, rest)(points, rgb, pixel, image)
    return jnp.mean(jnp.linalg.norm(nocs - target, axis=-1)), nocs

  @functools.partial(jax.jit, donate_argnums=(0, 1))
  def step(params, opt_state):
    def loss(p):
      return jnp.mean(loss_fn(anchor_error(p)[1], target))

    grads = jax.grad(loss)(params)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state

  before = float(jax.jit(anchor_error)(params)[0])
  opt_state = optimizer.init(params)
  for _ in range(50):
    params, opt_state = step(params, opt_state)
  after = float(jax.jit(anchor_error)(params)[0])
  assert after <= 0.5 * before, (before, after)


def test_hp_ppf_point_features_are_wired_in_and_rotation_invariant():
  """The HP-PPF ablation: 4 features per kNN ring enter the fusion; point features stay
  SO(3)-invariant (RGB, radius and PPFs all are)."""
  cfg = default_config().model
  cfg.update(image_features="none", point_backbone="hp_ppf", nside=2, width=16, num_layers=1)
  cfg.ppf.update(num_points=32, normal_neighbors=6, rings=(4, 8, 16, 32))
  net = build.rotation_model(cfg, rngs=nnx.Rngs(0))
  assert net.fuse.kernel.shape == (3 + 1 + 4 * 4, 16)
  points, rgb, pixel, image, _ = _inputs(np.random.default_rng(1), 2, 64, 28)
  rot = Rotation.random(random_state=3).as_matrix()
  feats = jax.jit(lambda p: net.point_features(p, rgb, pixel, image))
  a, b = feats(points), feats(points @ rot.T)
  np.testing.assert_allclose(a, b, atol=2e-4)
  cfg.ppf.rings = (4, 8, 16, 64)  # more neighbours than sampled points: a clear error
  with pytest.raises(ValueError, match="model.ppf.rings ends at 64"):
    build.rotation_model(cfg, rngs=nnx.Rngs(0)).point_features(points, rgb, pixel, image)


def test_the_rotation_network_takes_plain_values_and_the_builder_maps_the_config():
  cfg = default_config().model
  cfg.update(image_features="none", point_backbone="none", nside=2, width=16, num_layers=1)
  plain = SpherePose(
    grid="healpix", nside=2, nest=False, equirect_shape=(28, 28), fibonacci_cells=768,
    max_radius=0.6, use_rgb=True, use_radius=True, crop_size=224, image_backbone=None,
    image_dim=0, point_backbone=None, ppf_spec=None, width=16, num_layers=1, num_heads=4,
    mlp_ratio=4, attention="softmax", attention_chunk=512, attention_implementation="",
    pos_embed_init="trunc_normal", scan_layers=False, num_classes=6, per_class_head=False,
    class_embedding=False, dtype=jnp.float32, rngs=nnx.Rngs(0),
  )  # fmt: skip
  built = build.rotation_model(cfg, rngs=nnx.Rngs(0))
  same = jax.tree.map(np.array_equal, nnx.state(plain, nnx.Param), nnx.state(built, nnx.Param))
  assert all(jax.tree.leaves(same)) and plain.num_cells == 48


def test_the_builder_names_a_value_that_skipped_validation():
  cfg = default_config().model
  cfg.point_backbone = "colorpointnet"  # a typo that validation would have named
  with pytest.raises(ValueError, match="model.point_backbone='colorpointnet'.*validate"):
    build.pose_model(cfg, rngs=nnx.Rngs(0))
