"""PointNet2MSG: the paper's parameter counts, a NumPy float64 forward oracle, SO(3) invariance
of ColorPointNet++ (and its absence with use_xyz=True), BatchNorm statistics and sharding; the
four groupings (ball query dense / segment, kNN knn / knn_dense) against the oracle, their
layouts' gradients against each other."""

import functools

import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from jax.sharding import AxisType, NamedSharding
from jax.sharding import PartitionSpec as P

from sphere_jax.models.pointnet2 import PointNet2MSG

B, N = 4, 256  # B = 4: one example per virtual device in the sharding test
# A small table for laws that do not depend on size; radii for points in a ball of radius 0.5.
SMALL = dict(
  npoints=(64, 32, 16, 8),
  radii=((0.15, 0.3), (0.3, 0.45), (0.45, 0.6), (0.6, 0.9)),
  nsamples=(8, 16),
  sa_mlps=((8, 16), (16, 32), (32, 32), (32, 64)),
  fp_mlps=((32,), (32,), (32,), (64,)),
)


def count(module, kind):
  return sum(x.size for x in jax.tree.leaves(nnx.state(module, kind)))


def random_batch_norms(model, seed):
  """Random BatchNorm affine parameters and running statistics (not the init's 1/0/0/1)."""
  rng = np.random.default_rng(seed)
  for _, m in nnx.iter_modules(model):
    if isinstance(m, nnx.BatchNorm):
      c = m.scale.shape[0]
      m.scale[...] = jnp.asarray(rng.uniform(0.5, 1.5, c), jnp.float32)
      m.bias[...] = jnp.asarray(rng.normal(0, 0.3, c), jnp.float32)
      m.mean[...] = jnp.asarray(rng.normal(0, 0.3, c), jnp.float32)
      m.var[...] = jnp.asarray(rng.uniform(0.5, 2.0, c), jnp.float32)
  return model


def make(use_xyz, seed):
  return random_batch_norms(PointNet2MSG(3, use_xyz=use_xyz, **SMALL, rngs=nnx.Rngs(seed)), seed)


# Unoptimised XLA: half the compile time of the default, which dominates these tests.
@functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})
def forward(model, xyz, feats):
  """Features and the BatchNorm statistics after the call (updated in train mode)."""
  return model(xyz, feats), nnx.state(model, nnx.BatchStat)


def clone(model, *, train, dtype=jnp.float32):
  """A copy in train or eval mode, cast to `dtype` (float64: call inside jax.enable_x64)."""
  graphdef, state = nnx.split(model)
  model = nnx.merge(graphdef, jax.tree.map(lambda a: jnp.asarray(a, dtype), state))
  if train:
    model.train()
  else:
    model.eval()
  return model


def cloud(seed, b=B, n=N):
  rng = np.random.default_rng(seed)
  d = rng.normal(size=(b, n, 3))
  xyz = 0.5 * d / np.linalg.norm(d, axis=-1, keepdims=True) * rng.uniform(0, 1, (b, n, 1)) ** 0.3
  return xyz, rng.uniform(0, 1, (b, n, 3))


def rotation(q):
  w, x, y, z = q / np.linalg.norm(q)
  return np.array(
    [
      [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
  )


quaternions = hnp.arrays(np.float64, (4,), elements=st.floats(-1.0, 1.0))


# -- the paper's parameter counts at the real layer table -------------------------------------


def test_parameter_counts_match_paper():
  color = nnx.eval_shape(lambda: PointNet2MSG(3, use_xyz=False, rngs=nnx.Rngs(0)))
  plain = nnx.eval_shape(lambda: PointNet2MSG(3, use_xyz=True, rngs=nnx.Rngs(0)))
  assert count(color, nnx.Param) == 1_389_664  # ColorPointNet++
  assert count(plain, nnx.Param) == 1_391_104  # PointNet++ ablation
  # Running statistics are BatchStat (mean + var of the 32 BatchNorms), not parameters.
  assert count(color, nnx.BatchStat) == 2 * (2 * (64 + 128 + 256 + 512) + 512 * 2 + 256 * 6)
  # The layer table: SA1 first layer sees RGB (+3 with xyz); FP1 sees FP2's 256 + the input 3.
  assert color.sa[0].scales[0].dense[0].kernel.shape == (3, 16)
  assert plain.sa[0].scales[0].dense[0].kernel.shape == (6, 16)
  assert plain.sa[3].scales[1].dense[0].kernel.shape == (256 + 3, 128)
  assert [fp.mlp.dense[0].kernel.shape[0] for fp in color.fp] == [256 + 3, 256 + 64, 512 + 128, 768]
  assert color.out_features == 256


# -- NumPy float64 oracle of the whole forward pass -------------------------------------------


def np_fps(p, n, skip=True):
  min_d2, idx = np.full(len(p), np.inf), [0]
  eligible = (p**2).sum(-1) > 1e-3 if skip else np.ones(len(p), bool)
  for _ in range(1, n):
    min_d2 = np.minimum(min_d2, ((p - p[idx[-1]]) ** 2).sum(-1))
    idx.append(int(np.argmax(np.where(eligible, min_d2, -1.0))))
  return np.array(idx)


def np_ball_query(p, c, r, k):
  out = np.zeros((len(c), k), int)
  for j in range(len(c)):
    hits = np.flatnonzero(((p - c[j]) ** 2).sum(-1) < r * r)[:k]
    if len(hits):
      out[j] = hits[0]
      out[j, : len(hits)] = hits
  return out


def np_knn(p, c, k):
  """The k nearest of p to each centre, in float64; equal distances keep index order."""
  d2 = ((c[:, None] - p[None]) ** 2).sum(-1)
  return np.argsort(d2, axis=1, kind="stable")[:, :k]


def np_interpolate(known, feats, unknown):
  d = np.sqrt(((unknown[:, None] - known[None]) ** 2).sum(-1))
  nn = np.argsort(d, axis=1, kind="stable")[:, :3]
  w = 1 / (np.take_along_axis(d, nn, 1) + 1e-8)
  return np.einsum("uj,ujc->uc", w / w.sum(1, keepdims=True), feats[nn])


def f64_of(variable):
  return np.asarray(variable[...], np.float64)


def np_mlp(mlp, x, train):
  for dense, bn in zip(mlp.dense, mlp.norm):
    x = x @ f64_of(dense.kernel)
    if train:
      axes = tuple(range(x.ndim - 1))
      mean, var = x.mean(axes), x.var(axes)  # biased variance, as PyTorch normalises
    else:
      mean, var = f64_of(bn.mean), f64_of(bn.var)
    x = np.maximum((x - mean) / np.sqrt(var + 1e-5) * f64_of(bn.scale) + f64_of(bn.bias), 0)
  return x


def np_pointnet2(model, xyz, feats, use_xyz, train, knn=False, skip=True):
  lx, lf = [xyz], [feats]
  for sa in model.sa:
    px, pf = lx[-1], lf[-1]
    centres = np.stack([px[b, np_fps(px[b], sa.npoint, skip)] for b in range(len(px))])
    pooled = []
    for r, k, mlp in zip(sa.radii, sa.nsamples, sa.scales):
      group = (lambda p, c, r, k: np_knn(p, c, k)) if knn else np_ball_query
      idx = [group(px[b], centres[b], r, k) for b in range(len(px))]
      g = np.stack([pf[b][idx[b]] for b in range(len(px))])
      if use_xyz:
        rel = np.stack([px[b][idx[b]] - centres[b][:, None] for b in range(len(px))])
        g = np.concatenate([rel, g], -1)
      pooled.append(np_mlp(mlp, g, train).max(2))
    lx.append(centres)
    lf.append(np.concatenate(pooled, -1))
  coarse = lf[-1]
  for i in reversed(range(len(model.fp))):
    interp = np.stack([np_interpolate(lx[i + 1][b], coarse[b], lx[i][b]) for b in range(len(xyz))])
    coarse = np_mlp(model.fp[i].mlp, np.concatenate([interp, lf[i]], -1), train)
  return coarse


# The models and cloud shared by every test below, so each (model, mode, dtype) compiles once.
COLOR = make(False, seed=3)
PLAIN = make(True, seed=3)
XYZ, RGB = cloud(3)


@pytest.mark.parametrize(
  "model, use_xyz, train", [(COLOR, False, False), (COLOR, False, True), (PLAIN, True, False)]
)
def test_forward_matches_numpy_oracle(model, use_xyz, train):
  want = np_pointnet2(model, XYZ, RGB, use_xyz, train)
  with jax.enable_x64(True):
    got, _ = forward(
      clone(model, train=train, dtype=jnp.float64), jnp.asarray(XYZ), jnp.asarray(RGB)
    )
  np.testing.assert_allclose(np.asarray(got), want, rtol=1e-9, atol=1e-9)


# -- SO(3) invariance -------------------------------------------------------------------------


@settings(max_examples=3, deadline=None)
@given(q=quaternions)
def test_colorpointnet2_is_rotation_invariant_float64(q):
  assume(np.linalg.norm(q) > 0.1)
  g = rotation(q)
  with jax.enable_x64(True):
    for train in (False, True):  # BatchNorm with running stats, and with batch stats
      m = clone(COLOR, train=train, dtype=jnp.float64)
      base, _ = forward(m, jnp.asarray(XYZ), jnp.asarray(RGB))
      turned, _ = forward(m, jnp.asarray(XYZ @ g.T), jnp.asarray(RGB))
      np.testing.assert_allclose(np.asarray(turned), np.asarray(base), atol=1e-6, rtol=0)
      assert np.abs(np.asarray(base)).max() > 1e-2  # not trivially zero


@settings(max_examples=3, deadline=None)
@given(q=quaternions)
def test_pointnet2_with_xyz_is_not_rotation_invariant(q):
  assume(np.linalg.norm(q) > 0.1)
  g = rotation(q)
  assume(np.degrees(np.arccos(np.clip((np.trace(g) - 1) / 2, -1, 1))) > 10)
  with jax.enable_x64(True):
    m = clone(PLAIN, train=False, dtype=jnp.float64)
    base, _ = forward(m, jnp.asarray(XYZ), jnp.asarray(RGB))
    turned, _ = forward(m, jnp.asarray(XYZ @ g.T), jnp.asarray(RGB))
  changed = np.abs(np.asarray(turned) - np.asarray(base)).max(-1) > 1e-3
  assert changed.mean() > 0.5, changed.mean()


def float32_train_forward(xyz):
  """ColorPointNet++ in train mode, float32, on a batch sharded over the 4 virtual devices as
  train/parallel.py does (Auto mesh axis 'data'); one compile shared by the tests below."""
  xyz, rgb = jnp.asarray(xyz, jnp.float32), jnp.asarray(RGB, jnp.float32)
  if len(jax.devices()) >= B:
    mesh = jax.make_mesh((B,), ("data",), axis_types=(AxisType.Auto,))
    shard = NamedSharding(mesh, P("data"))
    xyz, rgb = jax.device_put(xyz, shard), jax.device_put(rgb, shard)
  out, stats = forward(clone(COLOR, train=True), xyz, rgb)
  return np.asarray(out), stats


def test_colorpointnet2_float32_invariance_report():
  """In float32, distance round-off can flip FPS or ball-query ties; report how often."""
  rng = np.random.default_rng(4)
  base, _ = float32_train_forward(XYZ)
  fractions = []
  for _ in range(4):
    turned, _ = float32_train_forward(XYZ @ rotation(rng.normal(size=4)).T)
    err = np.abs(turned - base).max(-1) / np.abs(base).max()
    fractions.append(float((err > 1e-4).mean()))
  print(f"float32 ColorPointNet++: fraction of points whose features change > 1e-4: {fractions}")
  assert np.median(fractions) < 0.5  # loose: most points keep their features


# -- BatchNorm: global-batch statistics under a sharded jit, PyTorch momentum -----------------


def test_sharded_train_mode_uses_global_batch_statistics():
  if len(jax.devices()) < B:
    pytest.skip(f"needs {B} (virtual) devices")
  out, stats = float32_train_forward(XYZ)
  # One example per device: the output equals the oracle normalising over the whole batch...
  np.testing.assert_allclose(out, np_pointnet2(COLOR, XYZ, RGB, False, True), atol=1e-4)
  # ... and per-device statistics would differ (the premise that makes the check meaningful).
  alone = np_pointnet2(COLOR, XYZ[:1], RGB[:1], False, train=True)
  assert np.abs(alone - out[:1]).max() > 1e-2
  # Running statistics: new = 0.9 old + 0.1 batch (PyTorch momentum 0.1), batch statistics of
  # the first layer's pre-activations over (B, S, k) from the NumPy oracle.
  first = COLOR.sa[0].scales[0]
  centres = [XYZ[b, np_fps(XYZ[b], SMALL["npoints"][0])] for b in range(B)]
  radius, k = SMALL["radii"][0][0], SMALL["nsamples"][0]
  idx = [np_ball_query(XYZ[b], centres[b], radius, k) for b in range(B)]
  pre = np.stack([RGB[b][idx[b]] for b in range(B)]) @ f64_of(first.dense[0].kernel)
  new = stats["sa"][0]["scales"][0]["norm"][0]
  for name, batch in (("mean", pre.mean((0, 1, 2))), ("var", pre.var((0, 1, 2)))):
    old = f64_of(getattr(first.norm[0], name))
    np.testing.assert_allclose(new[name][...], 0.9 * old + 0.1 * batch, rtol=1e-4, atol=1e-5)


def test_bad_inputs_raise():
  with pytest.raises(ValueError, match="features"):
    COLOR(jnp.zeros((1, N, 3)), jnp.zeros((1, N, 4)))
  with pytest.raises(ValueError, match="npoints"):
    COLOR(jnp.zeros((1, 32, 3)), jnp.zeros((1, 32, 3)))
  with pytest.raises(ValueError, match="no input feature"):
    PointNet2MSG(0, use_xyz=False, rngs=nnx.Rngs(0))


# -- segment grouping: exact (centre, neighbour) pairs + segment_max ---------------------------

# SA1 radii at which most but not all balls hold fewer than k points: the padded copies then
# count in the dense path's BatchNorm statistics, which the segment path must reproduce.
SHORT = dict(SMALL, radii=((0.15, 0.2), *SMALL["radii"][1:]))


def make_grouped(use_xyz, grouping, seed=5):
  model = PointNet2MSG(3, use_xyz=use_xyz, grouping=grouping, **SHORT, rngs=nnx.Rngs(seed))
  return random_batch_norms(model, seed)


def test_short_table_has_short_balls():
  """The premise of the segment tests below: padding really occurs in SA1."""
  centres = XYZ[0, np_fps(XYZ[0], SHORT["npoints"][0])]
  hits = (((XYZ[0][None] - centres[:, None]) ** 2).sum(-1) < SHORT["radii"][0][0] ** 2).sum(1)
  assert 0.2 < (hits < SHORT["nsamples"][0]).mean() < 0.9


@pytest.mark.parametrize("use_xyz, train", [(False, True), (True, True), (True, False)])
def test_segment_grouping_matches_numpy_oracle(use_xyz, train):
  """The oracle normalises over the padded (B, S, k) table, copies included, as the reference."""
  model = make_grouped(use_xyz, "segment")
  want = np_pointnet2(model, XYZ, RGB, use_xyz, train)
  with jax.enable_x64(True):
    got, stats = forward(
      clone(model, train=train, dtype=jnp.float64), jnp.asarray(XYZ), jnp.asarray(RGB)
    )
  np.testing.assert_allclose(np.asarray(got), want, rtol=1e-9, atol=1e-9)
  if train:  # running mean of SA1's first BatchNorm: 0.9 old + 0.1 padded-table batch mean
    first = model.sa[0].scales[0]
    centres = [XYZ[b, np_fps(XYZ[b], SHORT["npoints"][0])] for b in range(B)]
    idx = [np_ball_query(XYZ[b], centres[b], SHORT["radii"][0][0], 8) for b in range(B)]
    g = np.stack([RGB[b][idx[b]] for b in range(B)])
    if use_xyz:
      rel = np.stack([XYZ[b][idx[b]] - centres[b][:, None] for b in range(B)])
      g = np.concatenate([rel, g], -1)
    batch_mean = (g @ f64_of(first.dense[0].kernel)).mean((0, 1, 2))
    np.testing.assert_allclose(
      stats["sa"][0]["scales"][0]["norm"][0]["mean"][...],
      0.9 * f64_of(first.norm[0].mean) + 0.1 * batch_mean,
      rtol=1e-9,
      atol=1e-12,
    )


# Default XLA optimisation here: at level 0 (jax 0.12.1, CPU) the dense path's gradient of this
# model came out wrong (6% off the finite difference and off the eager value), the segment
# path's right.
@jax.jit
def loss_and_grads(model, xyz, feats):
  return nnx.value_and_grad(lambda m: jnp.sum(jnp.sin(m(xyz, feats))))(model)


def test_segment_and_dense_grouping_give_equal_gradients_float64():
  """Same weights, train mode: equal loss and parameter gradients (ties split alike)."""
  with jax.enable_x64(True):
    xyz, rgb = jnp.asarray(XYZ[:2]), jnp.asarray(RGB[:2])
    # Two levels of the SHORT table: the same laws, half the compile.
    two = {k: v[:2] for k, v in SHORT.items() if k != "nsamples"} | {"nsamples": (8, 16)}
    models = [
      random_batch_norms(PointNet2MSG(3, use_xyz=True, grouping=g, **two, rngs=nnx.Rngs(5)), 5)
      for g in ("dense", "segment")
    ]
    dense, segment = (clone(m, train=True, dtype=jnp.float64) for m in models)
    v_d, g_d = loss_and_grads(dense, xyz, rgb)
    v_s, g_s = loss_and_grads(segment, xyz, rgb)
  np.testing.assert_allclose(float(v_s), float(v_d), rtol=1e-12)
  leaves_d, leaves_s = jax.tree.leaves(g_d), jax.tree.leaves(g_s)
  assert len(leaves_d) == len(leaves_s) and max(np.abs(g).max() for g in leaves_d) > 1e-2
  for a, b in zip(leaves_s, leaves_d):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-8, atol=1e-10)


def test_unknown_grouping_raises():
  with pytest.raises(ValueError, match="grouping='sparse'"):
    PointNet2MSG(3, use_xyz=False, grouping="sparse", rngs=nnx.Rngs(0))


# -- kNN grouping (the paper's): knn (pairs + segment_max) and knn_dense (top-k table) ---------


def make_knn(use_xyz, grouping, seed=7):
  """The paper configs' ColorPointNet++ rules: kNN grouping, VI-Net's FPS (no origin skip)."""
  model = PointNet2MSG(
    3, use_xyz=use_xyz, grouping=grouping, fps_skip_sq_norm=None, **SMALL, rngs=nnx.Rngs(seed)
  )
  return random_batch_norms(model, seed)


KNN_COLOR = make_knn(False, "knn")


@pytest.mark.parametrize(
  "model, use_xyz, train",
  [(KNN_COLOR, False, True), (make_knn(True, "knn"), True, False)],
)
def test_knn_grouping_matches_numpy_oracle(model, use_xyz, train):
  """Each scale's k = nsamples nearest (ties by index), every level; BatchNorm in train mode
  over the (B, S, k) table, which kNN fills without padding. (knn_dense: equal to knn in
  `test_knn_layouts_give_equal_gradients_float64`.)"""
  want = np_pointnet2(model, XYZ, RGB, use_xyz, train, knn=True, skip=False)
  with jax.enable_x64(True):
    got, _ = forward(
      clone(model, train=train, dtype=jnp.float64), jnp.asarray(XYZ), jnp.asarray(RGB)
    )
  np.testing.assert_allclose(np.asarray(got), want, rtol=1e-9, atol=1e-9)
  # Not the ball query's answer: the oracle tells the two neighbourhoods apart here.
  ball = np_pointnet2(model, XYZ, RGB, use_xyz, train, knn=False, skip=False)
  assert np.abs(ball - want).max() > 1e-3


@settings(max_examples=3, deadline=None)
@given(q=quaternions)
def test_knn_colorpointnet2_is_rotation_invariant_float64(q):
  """kNN, FPS and 3-NN see only distances: the features of the rotated normalised cloud are the
  features of the cloud (no radius, no origin rule involved). Train mode: the batch statistics
  too are those of the unrotated batch."""
  assume(np.linalg.norm(q) > 0.1)
  g = rotation(q)
  with jax.enable_x64(True):
    m = clone(KNN_COLOR, train=True, dtype=jnp.float64)
    base, stats = forward(m, jnp.asarray(XYZ), jnp.asarray(RGB))
    turned, turned_stats = forward(m, jnp.asarray(XYZ @ g.T), jnp.asarray(RGB))
  np.testing.assert_allclose(np.asarray(turned), np.asarray(base), atol=1e-9, rtol=0)
  assert np.abs(np.asarray(base)).max() > 1e-2
  for a, b in zip(jax.tree.leaves(turned_stats), jax.tree.leaves(stats), strict=True):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-9, rtol=0)


def test_knn_layouts_give_equal_gradients_float64():
  """knn (pairs, segment_max) and knn_dense (top-k table, max over k): the same loss and
  parameter gradients in train mode, relative xyz included (the t/s net's features)."""
  with jax.enable_x64(True):
    xyz, rgb = jnp.asarray(XYZ[:2]), jnp.asarray(RGB[:2])
    two = {k: v[:2] for k, v in SMALL.items() if k != "nsamples"} | {"nsamples": (8, 16)}
    models = [
      random_batch_norms(PointNet2MSG(3, use_xyz=True, grouping=g, **two, rngs=nnx.Rngs(5)), 5)
      for g in ("knn", "knn_dense")
    ]
    pairs, table = (clone(m, train=True, dtype=jnp.float64) for m in models)
    v_p, g_p = loss_and_grads(pairs, xyz, rgb)
    v_t, g_t = loss_and_grads(table, xyz, rgb)
  np.testing.assert_allclose(float(v_p), float(v_t), rtol=1e-12)
  leaves_p, leaves_t = jax.tree.leaves(g_p), jax.tree.leaves(g_t)
  assert len(leaves_p) == len(leaves_t) and max(np.abs(g).max() for g in leaves_t) > 1e-2
  for a, b in zip(leaves_p, leaves_t):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-8, atol=1e-10)


def test_knn_needs_k_points_at_every_level():
  table = dict(npoints=(8,), radii=((0.1, 0.2),), nsamples=(4, 12), sa_mlps=((4,),))
  model = PointNet2MSG(3, use_xyz=False, grouping="knn", fp_mlps=((4,),), **table, rngs=nnx.Rngs(0))
  model.eval()
  with pytest.raises(ValueError, match="kNN grouping of 12 neighbours needs at least 12 points"):
    model(jnp.zeros((1, 10, 3)), jnp.zeros((1, 10, 3)))
