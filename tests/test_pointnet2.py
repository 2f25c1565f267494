"""PointNet2MSG: the paper's parameter counts, a NumPy float64 forward oracle, SO(3) invariance
of ColorPointNet++ (and its absence with use_xyz=True), BatchNorm statistics and sharding."""

import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from sphere_jax.models.pointnet2 import PointNet2MSG

B, N = 2, 256
# A small table for laws that do not depend on size; radii for points in a ball of radius 0.5.
SMALL = dict(
  npoints=(64, 32, 16, 8),
  radii=((0.15, 0.3), (0.3, 0.45), (0.45, 0.6), (0.6, 0.9)),
  nsamples=(8, 16),
  sa_mlps=((8, 8, 16), (16, 16, 32), (32, 32, 32), (32, 32, 64)),
  fp_mlps=((32, 32), (32, 32), (32, 32), (64, 64)),
)


def count(module, kind):
  return sum(x.size for x in jax.tree.leaves(nnx.state(module, kind)))


def random_batch_norms(model, seed):
  """Random BatchNorm affine parameters and running statistics (not the init's 1/0/0/1)."""
  rng = np.random.default_rng(seed)
  for _, m in model.iter_modules():
    if isinstance(m, nnx.BatchNorm):
      c = m.scale.shape[0]
      m.scale.value = jnp.asarray(rng.uniform(0.5, 1.5, c), jnp.float32)
      m.bias.value = jnp.asarray(rng.normal(0, 0.3, c), jnp.float32)
      m.mean.value = jnp.asarray(rng.normal(0, 0.3, c), jnp.float32)
      m.var.value = jnp.asarray(rng.uniform(0.5, 2.0, c), jnp.float32)
  return model


def make(use_xyz, seed=0, **table):
  return random_batch_norms(
    PointNet2MSG(3, use_xyz=use_xyz, **(table or SMALL), rngs=nnx.Rngs(seed)), seed
  )


@jax.jit
def forward(model, xyz, feats):
  return model(xyz, feats)


def copy(model, *, train, dtype=jnp.float32):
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


def np_fps(p, n):
  min_d2, idx = np.full(len(p), np.inf), [0]
  eligible = (p**2).sum(-1) > 1e-3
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


def np_interpolate(known, feats, unknown):
  d = np.sqrt(((unknown[:, None] - known[None]) ** 2).sum(-1))
  nn = np.argsort(d, axis=1, kind="stable")[:, :3]
  w = 1 / (np.take_along_axis(d, nn, 1) + 1e-8)
  return np.einsum("uj,ujc->uc", w / w.sum(1, keepdims=True), feats[nn])


def np_mlp(mlp, x, train):
  for dense, bn in zip(mlp.dense, mlp.norm):
    x = x @ np.asarray(dense.kernel.value)
    if train:
      axes = tuple(range(x.ndim - 1))
      mean, var = x.mean(axes), x.var(axes)
    else:
      mean, var = np.asarray(bn.mean.value), np.asarray(bn.var.value)
    x = (x - mean) / np.sqrt(var + 1e-5) * np.asarray(bn.scale.value) + np.asarray(bn.bias.value)
    x = np.maximum(x, 0)
  return x


def np_pointnet2(model, xyz, feats, use_xyz, train):
  lx, lf = [xyz], [feats]
  for sa in model.sa:
    px, pf = lx[-1], lf[-1]
    centres = np.stack([px[b, np_fps(px[b], sa.npoint)] for b in range(len(px))])
    pooled = []
    for r, k, mlp in zip(sa.radii, sa.nsamples, sa.scales):
      idx = [np_ball_query(px[b], centres[b], r, k) for b in range(len(px))]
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


@pytest.mark.parametrize("use_xyz", [False, True])
def test_forward_matches_numpy_oracle(use_xyz):
  table = dict(SMALL, npoints=(32, 16, 8, 4))
  model = make(use_xyz, seed=1, **table)
  xyz, rgb = cloud(1, n=64)
  for train in (False, True):
    want = np_pointnet2(model, xyz, rgb, use_xyz, train)
    with jax.enable_x64(True):
      m = copy(model, train=train, dtype=jnp.float64)
      got = np.asarray(forward(m, jnp.asarray(xyz), jnp.asarray(rgb)))
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


def test_train_mode_updates_running_stats_with_torch_momentum():
  model = make(False, seed=2)
  first = model.sa[0].scales[0]
  old_mean, old_var = np.asarray(first.norm[0].mean.value), np.asarray(first.norm[0].var.value)
  xyz, rgb = cloud(2)
  model.train()
  nnx.jit(lambda m, x, f: m(x, f))(
    model, jnp.asarray(xyz, jnp.float32), jnp.asarray(rgb, jnp.float32)
  )
  # Batch statistics of the first layer's pre-activations, over (B, S, k): np oracle.
  idx = [
    np_ball_query(xyz[b], xyz[b, np_fps(xyz[b], SMALL["npoints"][0])], SMALL["radii"][0][0], 8)
    for b in range(B)
  ]
  pre = np.stack([rgb[b][idx[b]] for b in range(B)]) @ np.asarray(first.dense[0].kernel.value)
  mean, var = pre.mean((0, 1, 2)), pre.var((0, 1, 2))
  np.testing.assert_allclose(
    first.norm[0].mean.value, 0.9 * old_mean + 0.1 * mean, rtol=1e-4, atol=1e-5
  )
  np.testing.assert_allclose(
    first.norm[0].var.value, 0.9 * old_var + 0.1 * var, rtol=1e-4, atol=1e-5
  )


# -- SO(3) invariance -------------------------------------------------------------------------

COLOR = make(False, seed=3)
PLAIN = make(True, seed=3)
XYZ, RGB = cloud(3)


@settings(max_examples=4, deadline=None)
@given(q=quaternions)
def test_colorpointnet2_is_rotation_invariant_float64(q):
  assume(np.linalg.norm(q) > 0.1)
  g = rotation(q)
  with jax.enable_x64(True):
    for train in (False, True):  # BatchNorm with running stats, and with batch stats
      m = copy(COLOR, train=train, dtype=jnp.float64)
      base = np.asarray(forward(m, jnp.asarray(XYZ), jnp.asarray(RGB)))
      turned = np.asarray(forward(m, jnp.asarray(XYZ @ g.T), jnp.asarray(RGB)))
      np.testing.assert_allclose(turned, base, atol=1e-6, rtol=0)
      assert np.abs(base).max() > 1e-2  # not trivially zero


@settings(max_examples=4, deadline=None)
@given(q=quaternions)
def test_pointnet2_with_xyz_is_not_rotation_invariant(q):
  assume(np.linalg.norm(q) > 0.1)
  g = rotation(q)
  assume(np.degrees(np.arccos(np.clip((np.trace(g) - 1) / 2, -1, 1))) > 10)
  with jax.enable_x64(True):
    m = copy(PLAIN, train=False, dtype=jnp.float64)
    base = np.asarray(forward(m, jnp.asarray(XYZ), jnp.asarray(RGB)))
    turned = np.asarray(forward(m, jnp.asarray(XYZ @ g.T), jnp.asarray(RGB)))
  changed = np.abs(turned - base).max(-1) > 1e-3
  assert changed.mean() > 0.5, changed.mean()


def test_colorpointnet2_float32_invariance_report():
  """In float32, distance round-off can flip FPS or ball-query ties; report how often."""
  rng = np.random.default_rng(4)
  m = copy(COLOR, train=False)
  xyz, rgb = jnp.asarray(XYZ, jnp.float32), jnp.asarray(RGB, jnp.float32)
  base = np.asarray(forward(m, xyz, rgb))
  fractions = []
  for _ in range(4):
    g = rotation(rng.normal(size=4))
    turned = np.asarray(forward(m, jnp.asarray(XYZ @ g.T, jnp.float32), rgb))
    err = np.abs(turned - base).max(-1) / (np.abs(base).max() + 1e-12)
    fractions.append(float((err > 1e-4).mean()))
  print(f"float32 ColorPointNet++: fraction of points whose features change: {fractions}")
  assert np.median(fractions) < 0.5  # loose: most points keep their features


# -- global BatchNorm statistics under a sharded jit ------------------------------------------


def test_sharded_batch_gives_global_batch_norm():
  devices = jax.devices()
  if len(devices) < 4:
    pytest.skip("needs 4 (virtual) devices")
  mesh = jax.make_mesh((4,), ("data",))
  xyz, rgb = cloud(5, b=4)
  m = copy(COLOR, train=True)
  xyz, rgb = jnp.asarray(xyz, jnp.float32), jnp.asarray(rgb, jnp.float32)
  whole = np.asarray(forward(m, xyz, rgb))
  shard = NamedSharding(mesh, P("data"))
  out = forward(m, jax.device_put(xyz, shard), jax.device_put(rgb, shard))
  np.testing.assert_allclose(np.asarray(out), whole, rtol=1e-4, atol=1e-4)
  # Per-example statistics would differ: normalising one example alone changes its output.
  alone = np.asarray(forward(m, xyz[:1], rgb[:1]))
  assert np.abs(alone - whole[:1]).max() > 1e-2


def test_bad_inputs_raise():
  with pytest.raises(ValueError, match="features"):
    COLOR(jnp.zeros((1, N, 3)), jnp.zeros((1, N, 4)))
  with pytest.raises(ValueError, match="npoints"):
    COLOR(jnp.zeros((1, 32, 3)), jnp.zeros((1, 32, 3)))
  with pytest.raises(ValueError, match="no input feature"):
    PointNet2MSG(0, use_xyz=False, rngs=nnx.Rngs(0))
