"""TSNet: parameter count, head wiring against NumPy, translation voting and size gathering by
construction, and a few Adam steps that reduce the L1 loss."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from sphere_jax.models.pointnet2 import SetAbstractionMSG
from sphere_jax.models.tsnet import TSNet

B, N, NUM_CLASSES = 4, 256, 6
# A small two-level backbone for laws that do not depend on its size (radii in metres for a
# 10 cm object); the real table is checked by the parameter count.
SMALL = dict(
  radii=((0.03, 0.06), (0.06, 0.12)),
  npoints=(64, 16),
  nsamples=(8, 16),
  sa_mlps=((8, 16), (16, 32)),
  fp_mlps=((32,), (32,)),
)
FAST = {"xla_backend_optimization_level": 0}  # unoptimised XLA: compile time dominates here


def count(module, kind=nnx.Param):
  return sum(x.size for x in jax.tree.leaves(nnx.state(module, kind)))


def build(seed):
  """TSNet(SMALL) in eval mode, initialised in one jitted program (faster than eagerly)."""
  make = lambda: TSNet(NUM_CLASSES, **SMALL, rngs=nnx.Rngs(seed, dropout=seed + 1))
  graphdef, _ = nnx.split(nnx.eval_shape(make))
  model = nnx.merge(graphdef, jax.jit(lambda: nnx.state(make()), compiler_options=FAST)())
  model.eval()
  return model


@functools.partial(jax.jit, compiler_options=FAST)
def run(model, points, rgb, category):
  """The outputs and the backbone features they were computed from."""
  feats = model.backbone(points, jnp.concatenate([points, rgb], axis=-1))
  return model(points, rgb, category), feats


def batch(seed):
  rng = np.random.default_rng(seed)
  d = rng.normal(size=(B, N, 3))
  pts = 0.1 * d / np.linalg.norm(d, axis=-1, keepdims=True) * rng.uniform(0, 1, (B, N, 1)) ** 0.3
  pts = pts - pts.mean(1, keepdims=True)  # centred at the centroid, as the t/s net's input
  f32 = lambda a: jnp.asarray(a, jnp.float32)
  return f32(pts), f32(rng.uniform(0, 1, (B, N, 3))), jnp.asarray(rng.integers(0, NUM_CLASSES, B))


MODEL = build(0)
POINTS, RGB, CATEGORY = batch(0)


def test_parameter_count():
  model = nnx.eval_shape(lambda: TSNet(NUM_CLASSES, rngs=nnx.Rngs(0)))
  assert count(model.backbone) == 1_391_968  # PointNet2MSG(6, use_xyz=True)
  assert count(model.translation_head) == 99_843  # 256*256+256 + 256*128+128 + 128*3+3 + BN
  assert count(model.size_head) == 101_778  # ... + 128*18+18
  assert count(model) == 1_593_589


def np_head(head, x):
  """Dense BN ReLU, Dense BN ReLU, (eval: no dropout), Dense, in float64 NumPy."""
  a = lambda v: np.asarray(v[...], np.float64)
  for dense, bn in ((head.dense1, head.norm1), (head.dense2, head.norm2)):
    x = x @ a(dense.kernel) + a(dense.bias)
    x = (x - a(bn.mean)) / np.sqrt(a(bn.var) + 1e-5) * a(bn.scale) + a(bn.bias)
    x = np.maximum(x, 0)
  return x @ a(head.out.kernel) + a(head.out.bias)


def test_heads_match_numpy():
  (t, s), feats = run(MODEL, POINTS, RGB, CATEGORY)
  assert t.shape == (B, 3) and s.shape == (B, 3) and feats.shape == (B, N, 32)
  x, pts = np.asarray(feats, np.float64), np.asarray(POINTS, np.float64)
  want_t = (np_head(MODEL.translation_head, x) + pts).mean(1)
  per_class = np_head(MODEL.size_head, x).mean(1).reshape(B, NUM_CLASSES, 3)
  want_s = per_class[np.arange(B), np.asarray(CATEGORY)]
  np.testing.assert_allclose(np.asarray(t), want_t, rtol=1e-4, atol=1e-6)
  np.testing.assert_allclose(np.asarray(s), want_s, rtol=1e-4, atol=1e-6)


def test_translation_votes_and_size_gather_by_construction():
  model = nnx.clone(MODEL)
  # Zero last kernels: every point votes offset = bias, so t = bias + centroid of the input,
  # and every class's size is its slice of the bias.
  offset = np.array([0.01, -0.02, 0.03], np.float32)
  sizes = np.arange(3 * NUM_CLASSES, dtype=np.float32).reshape(NUM_CLASSES, 3) / 10 + 0.05
  model.translation_head.out.kernel[...] = jnp.zeros_like(model.translation_head.out.kernel[...])
  model.translation_head.out.bias[...] = jnp.asarray(offset)
  model.size_head.out.kernel[...] = jnp.zeros_like(model.size_head.out.kernel[...])
  model.size_head.out.bias[...] = jnp.asarray(sizes.reshape(-1))
  shifted = POINTS + jnp.array([0.1, 0.2, -0.3])  # an uncentred cloud: t follows its mean
  category = jnp.array([0, 5, 2, 2])
  (t, s), _ = run(model, shifted, RGB, category)
  np.testing.assert_allclose(np.asarray(t), offset + np.asarray(shifted).mean(1), atol=1e-6)
  np.testing.assert_allclose(np.asarray(s), sizes[[0, 5, 2, 2]], atol=1e-6)
  # The reference's zero-initialised translation bias.
  np.testing.assert_array_equal(np.asarray(MODEL.translation_head.out.bias[...]), 0)
  # An out-of-range class gives NaN, never another class's size.
  (_, s), _ = run(model, shifted, RGB, jnp.array([0, 6, -1, 2]))
  assert np.isnan(np.asarray(s)[1:3]).all() and np.isfinite(np.asarray(s)[[0, 3]]).all()


def test_adam_steps_reduce_l1_loss():
  model = nnx.clone(MODEL)
  rng = np.random.default_rng(1)
  t_gt = jnp.asarray(rng.uniform(-0.02, 0.02, (B, 3)), jnp.float32)
  s_gt = jnp.asarray(rng.uniform(0.05, 0.3, (B, 3)), jnp.float32)

  def l1(out):
    return jnp.mean(jnp.abs(out[0] - t_gt)) + jnp.mean(jnp.abs(out[1] - s_gt))

  model.train()  # batch statistics and dropout: the training objective
  graphdef, params, rest = nnx.split(model, nnx.Param, ...)
  tx = optax.adam(3e-3)

  @functools.partial(jax.jit, compiler_options=FAST)
  def step(params, rest, opt_state):
    def loss_fn(params):
      # copy=True: fresh Variables at this trace level, so BatchNorm may update them here.
      m = nnx.merge(graphdef, params, rest, copy=True)
      loss = l1(m(POINTS, RGB, CATEGORY))
      return loss, nnx.state(m, nnx.Not(nnx.Param))  # updated BatchNorm stats, dropout rng

    (loss, rest), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), rest, opt_state, loss

  opt_state = tx.init(params)
  losses = []
  for _ in range(30):
    params, rest, opt_state, loss = step(params, rest, opt_state)
    losses.append(float(loss))
  print(f"TSNet train-mode L1 over Adam steps: {np.round(losses, 4)}")
  assert np.isfinite(losses).all()
  # The loss optimised (train mode, with dropout noise) falls to a fraction of its start. An
  # eval-mode loss is not a fair measure after so few steps: the running statistics have not
  # converged to the batch statistics the parameters were fitted under.
  assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5]), losses


def test_bad_inputs_raise():
  with pytest.raises(ValueError, match="category"):
    MODEL(POINTS, RGB, jnp.zeros((B,), jnp.float32))
  with pytest.raises(ValueError, match="rgb"):
    MODEL(POINTS, RGB[..., :2], CATEGORY)


def _origin_cloud():
  """(1, 64, 3): point 0 at (0.1, 0, 0), point 1 at the origin (the farthest from point 0 of all
  but a few), the rest on a 2 cm shell around (0.1, 0, 0)."""
  rng = np.random.default_rng(3)
  d = rng.normal(size=(64, 3))
  pts = np.array([0.1, 0.0, 0.0]) + 0.02 * d / np.linalg.norm(d, axis=-1, keepdims=True)
  pts[0], pts[1] = (0.1, 0.0, 0.0), (0.0, 0.0, 0.0)
  return jnp.asarray(pts[None], jnp.float32)


def _origin_is_centre(fps_skip_sq_norm):
  """Whether an SA level with this skip rule draws the origin point of `_origin_cloud` by FPS."""
  sa = SetAbstractionMSG(
    0,
    npoint=8,
    radii=(0.05,),
    nsamples=(4,),
    mlp=(4,),
    use_xyz=True,
    fps_skip_sq_norm=fps_skip_sq_norm,
    rngs=nnx.Rngs(0),
  )
  pts = _origin_cloud()
  centres, _ = sa(pts, jnp.zeros((*pts.shape[:2], 0)))
  return bool(np.any(np.all(np.asarray(centres[0]) == 0.0, axis=-1)))


def test_fps_near_origin_rule_per_network():
  # VI-Net's kernel has `if (mag <= 1e-3) continue;` commented out: the point at the centroid
  # can be a centre. Both networks are VI-Net's PointNet2MSG layout, so the paper configs (the
  # schema) build both with VI-Net's rule; AG-Pose's / DPDN's skip is one switch per network.
  from sphere_jax.config import model_config
  from sphere_jax.models import build as build_lib

  cfg = model_config()
  cfg.image_features = "none"
  model = nnx.eval_shape(lambda: build_lib.pose_model(cfg, rngs=nnx.Rngs(0, dropout=1)))
  ts_rule = {sa.fps_skip_sq_norm for sa in model.ts.backbone.sa}
  rot_rule = {sa.fps_skip_sq_norm for sa in model.rotation.point_backbone.sa}
  assert ts_rule == {None} and rot_rule == {None}
  assert _origin_is_centre(None) and not _origin_is_centre(1e-3)
  # The switch turns each network's skip on.
  cfg.tsnet.fps_skip_origin = True
  model = nnx.eval_shape(lambda: build_lib.pose_model(cfg, rngs=nnx.Rngs(0, dropout=1)))
  assert {sa.fps_skip_sq_norm for sa in model.ts.backbone.sa} == {1e-3}
  assert {sa.fps_skip_sq_norm for sa in model.rotation.point_backbone.sa} == {None}
  cfg.pointnet2.fps_skip_origin = True
  model = nnx.eval_shape(lambda: build_lib.pose_model(cfg, rngs=nnx.Rngs(0, dropout=1)))
  assert {sa.fps_skip_sq_norm for sa in model.rotation.point_backbone.sa} == {1e-3}


def test_the_config_grouping_reaches_both_pointnets():
  # The paper configs: kNN in ColorPointNet++ (the paper's text), ball query in the t/s net
  # (VI-Net's PN2); every grouping is one field per network.
  from sphere_jax.config import model_config
  from sphere_jax.models import build as build_lib

  cfg = model_config()
  cfg.image_features = "none"
  model = nnx.eval_shape(lambda: build_lib.pose_model(cfg, rngs=nnx.Rngs(0, dropout=1)))
  assert {sa.grouping for sa in model.ts.backbone.sa} == {"dense"}
  assert {sa.grouping for sa in model.rotation.point_backbone.sa} == {"knn_dense"}
  cfg.tsnet.grouping, cfg.pointnet2.grouping = "knn", "segment"
  model = nnx.eval_shape(lambda: build_lib.pose_model(cfg, rngs=nnx.Rngs(0, dropout=1)))
  assert {sa.grouping for sa in model.ts.backbone.sa} == {"knn"}
  assert {sa.grouping for sa in model.rotation.point_backbone.sa} == {"segment"}


def test_knn_tsnet_votes_from_its_k_nearest():
  """The t/s net under kNN grouping: finite outputs, and other than under ball query (the
  neighbourhoods differ; the equality of its layouts is tested in test_pointnet2.py)."""
  knn = TSNet(NUM_CLASSES, **SMALL, grouping="knn", rngs=nnx.Rngs(0, dropout=1))
  knn.eval()
  (got, _), (ball, _) = run(knn, POINTS, RGB, CATEGORY), run(MODEL, POINTS, RGB, CATEGORY)
  assert np.all(np.isfinite(got.translation)) and np.all(np.isfinite(got.size))
  assert np.abs(np.asarray(got.size) - np.asarray(ball.size)).max() > 1e-4
