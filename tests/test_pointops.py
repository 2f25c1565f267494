"""pointops against NumPy float64 loop implementations of the PointNet++ CUDA semantics."""

import functools

import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sphere_jax.geometry import pointops

B, N, S, K = 3, 96, 24, 8

# -- NumPy oracles: direct translations of the CUDA kernels' loops, float64 ------------------


def np_sq_dists(x, y):
  return ((x[:, None, :] - y[None, :, :]) ** 2).sum(-1)


def np_fps(points, n, skip=1e-3):
  num = len(points)
  min_d2 = np.full(num, 1e10)
  idx, last = [0], 0
  for _ in range(1, n):
    best, best_i = -1.0, 0
    for k in range(num):
      if skip is not None and (points[k] ** 2).sum() <= skip:
        continue
      d2 = ((points[k] - points[last]) ** 2).sum()
      min_d2[k] = min(min_d2[k], d2)
      if min_d2[k] > best:  # strict: ties keep the lowest index
        best, best_i = min_d2[k], k
    idx.append(best_i)
    last = best_i
  return np.array(idx)


def np_ball_query(points, centers, radius, k):
  out = np.zeros((len(centers), k), np.int64)  # zero-initialised buffer
  for j, c in enumerate(centers):
    cnt = 0
    for i, p in enumerate(points):
      if cnt == k:
        break
      if ((c - p) ** 2).sum() < radius * radius:
        if cnt == 0:
          out[j, :] = i
        out[j, cnt] = i
        cnt += 1
  return out


def np_three_nn_interpolate(known, feats, unknown):
  out = np.zeros((len(unknown), feats.shape[1]))
  for u, q in enumerate(unknown):
    d = np.sqrt(((known - q) ** 2).sum(-1))
    nn = np.argsort(d, kind="stable")[:3]
    w = 1.0 / (d[nn] + 1e-8)
    out[u] = (w / w.sum()) @ feats[nn]
  return out


# -- jitted, vmapped functions under test (compiled once per shape) ---------------------------

fps_b = jax.jit(jax.vmap(pointops.farthest_point_sample, (0, None)), static_argnums=1)
fps_noskip_b = jax.jit(
  jax.vmap(functools.partial(pointops.farthest_point_sample, skip_sq_norm=None), (0, None)),
  static_argnums=1,
)
ball_query_b = jax.jit(jax.vmap(pointops.ball_query, (0, 0, None, None)), static_argnums=(2, 3))
knn_b = jax.jit(jax.vmap(pointops.knn, (0, 0, None)), static_argnums=2)
interp_b = jax.jit(jax.vmap(pointops.three_nn_interpolate))
pairwise_b = jax.jit(jax.vmap(pointops.pairwise_sq_dists))

# Integer lattice clouds: exact float64 arithmetic, so ties and exact-boundary distances occur
# and the tie rules are tested, not just generic positions.
lattice = hnp.arrays(np.float64, (B, N, 3), elements=st.integers(-3, 3).map(float))


def _cloud(seed, shape=(B, N, 3)):
  return np.random.default_rng(seed).uniform(-1.0, 1.0, shape)


def test_pairwise_sq_dists_matches_numpy_and_clamps():
  x, y = _cloud(0, (B, N, 3)), _cloud(1, (B, S, 3))
  with jax.enable_x64(True):
    got = np.asarray(pairwise_b(jnp.asarray(x), jnp.asarray(y)))
  np.testing.assert_allclose(got, np.stack([np_sq_dists(a, b) for a, b in zip(x, y)]), atol=1e-12)
  # Far from the origin the expansion cancels catastrophically in float32: coincident points
  # must give >= 0 (the clamp), and every entry stays within the rounding of |x|^2.
  far = (1000.0 + _cloud(2, (1, 64, 3))).astype(np.float32)
  d2 = np.asarray(pairwise_b(jnp.asarray(far), jnp.asarray(far)))
  raw = (far**2).sum(-1)[..., :, None] + (far**2).sum(-1)[..., None, :]
  raw = raw - 2 * np.einsum("bic,bjc->bij", far, far)
  assert raw.min() < 0, "test premise: the unclamped float32 expansion goes negative here"
  assert d2.min() >= 0.0
  exact = np_sq_dists(far[0].astype(np.float64), far[0].astype(np.float64))
  assert np.abs(d2[0] - exact).max() < 3e6 * np.finfo(np.float32).eps * 10


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_fps_matches_numpy_random(seed):
  pts = _cloud(seed) * 0.5  # some points fall inside the skip ball |p|^2 <= 1e-3
  with jax.enable_x64(True):
    got = np.asarray(fps_b(jnp.asarray(pts), S))
  for b in range(B):
    np.testing.assert_array_equal(got[b], np_fps(pts[b], S))
  assert (got[:, 0] == 0).all()


@settings(max_examples=8, deadline=None)
@given(pts=lattice)
def test_fps_matches_numpy_with_ties(pts):
  with jax.enable_x64(True):
    got = np.asarray(fps_b(jnp.asarray(pts), S))
    got_noskip = np.asarray(fps_noskip_b(jnp.asarray(pts), S))
  for b in range(B):
    np.testing.assert_array_equal(got[b], np_fps(pts[b], S))
    np.testing.assert_array_equal(got_noskip[b], np_fps(pts[b], S, skip=None))


def test_fps_skip_rule():
  # Point 0 at (1, 0, 0); the farthest point from it is the one at the origin (index 1), which
  # the CUDA kernel never selects.
  pts = np.array([[1.0, 0, 0], [0.01, 0, 0], [0.9, 0, 0], [0.8, 0.1, 0], [0.7, 0, 0.1]])
  got = np.asarray(pointops.farthest_point_sample(jnp.asarray(pts, jnp.float32), 4))
  np.testing.assert_array_equal(got, np_fps(pts, 4))
  assert 1 not in got[1:]
  got = pointops.farthest_point_sample(jnp.asarray(pts, jnp.float32), 4, skip_sq_norm=None)
  assert int(got[1]) == 1
  # Every point inside the skip ball: the kernel's fallback index 0 throughout.
  tiny = np.asarray(pointops.farthest_point_sample(jnp.asarray(pts * 0.01, jnp.float32), 3))
  np.testing.assert_array_equal(tiny, [0, 0, 0])


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_ball_query_matches_numpy_random(seed):
  pts = _cloud(seed)
  # Centres: some on points, some elsewhere, one far away (no neighbour -> all index 0).
  centers = np.concatenate(
    [pts[:, : S - 8], _cloud(seed + 1, (B, 7, 3)), np.full((B, 1, 3), 9.0)], 1
  )
  with jax.enable_x64(True):
    got = np.asarray(ball_query_b(jnp.asarray(pts), jnp.asarray(centers), 0.45, K))
  for b in range(B):
    np.testing.assert_array_equal(got[b], np_ball_query(pts[b], centers[b], 0.45, K))
  np.testing.assert_array_equal(got[:, -1], 0)


@settings(max_examples=8, deadline=None)
@given(
  pts=lattice, centers=hnp.arrays(np.float64, (B, S, 3), elements=st.integers(-3, 3).map(float))
)
def test_ball_query_matches_numpy_lattice(pts, centers):
  # Radius 1 on an integer lattice: distance-1 neighbours sit exactly on the sphere (strict <
  # excludes them), so only coincident points are hits: padding and empty balls are common.
  with jax.enable_x64(True):
    got = np.asarray(ball_query_b(jnp.asarray(pts), jnp.asarray(centers), 1.0, K))
    got2 = np.asarray(ball_query_b(jnp.asarray(pts), jnp.asarray(centers), 2.0, K))
  for b in range(B):
    np.testing.assert_array_equal(got[b], np_ball_query(pts[b], centers[b], 1.0, K))
    np.testing.assert_array_equal(got2[b], np_ball_query(pts[b], centers[b], 2.0, K))


def test_ball_query_padding_by_hand():
  pts = jnp.array([[5.0, 0, 0], [0.1, 0, 0], [3.0, 0, 0], [0.2, 0, 0], [0.0, 0.3, 0]])
  centers = jnp.array([[0.0, 0, 0], [9.0, 9, 9], [0.0, 0.2, 0]])
  got = np.asarray(pointops.ball_query(pts, centers, 0.25, 4))
  np.testing.assert_array_equal(got, [[1, 3, 1, 1], [0, 0, 0, 0], [1, 4, 1, 1]])
  # k > N is allowed (the CUDA loop just pads): 7 slots from 5 points.
  got = np.asarray(pointops.ball_query(pts, centers, 10.0, 7))
  np.testing.assert_array_equal(got, [[0, 1, 2, 3, 4, 0, 0], [0] * 7, [0, 1, 2, 3, 4, 0, 0]])


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_knn_matches_argsort(seed):
  pts, queries = _cloud(seed), _cloud(seed + 1, (B, S, 3))
  with jax.enable_x64(True):
    idx, d2 = knn_b(jnp.asarray(pts), jnp.asarray(queries), K)
  for b in range(B):
    ref = np_sq_dists(queries[b], pts[b])
    want = np.argsort(ref, axis=1, kind="stable")[:, :K]
    np.testing.assert_array_equal(np.asarray(idx[b]), want)
    np.testing.assert_allclose(np.asarray(d2[b]), np.take_along_axis(ref, want, 1), atol=1e-12)
  assert idx.dtype == jnp.int32


def test_knn_ties_keep_index_order():
  pts = jnp.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0], [0, 0, 2.0], [0, -1.0, 0]])
  idx, d2 = pointops.knn(pts, jnp.zeros((1, 3)), 4)
  np.testing.assert_array_equal(np.asarray(idx), [[0, 1, 2, 4]])
  np.testing.assert_allclose(np.asarray(d2), [[1.0, 1.0, 1.0, 1.0]])


def test_group_gathers_rows():
  values = np.arange(N * 5, dtype=np.float32).reshape(N, 5)
  idx = np.random.default_rng(0).integers(0, N, (S, K))
  got = pointops.group(jnp.asarray(values), jnp.asarray(idx, jnp.int32))
  np.testing.assert_array_equal(np.asarray(got), values[idx])
  bad = pointops.group(jnp.asarray(values), jnp.array([[0, N]], jnp.int32))
  assert np.isnan(np.asarray(bad[0, 1])).all() and not np.isnan(np.asarray(bad[0, 0])).any()


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_three_nn_interpolate_matches_numpy(seed):
  rng = np.random.default_rng(seed)
  known = _cloud(seed, (B, S, 3))
  feats = rng.normal(size=(B, S, 5))
  # Unknowns include the known points themselves (as in feature propagation): weight ~1e8.
  unknown = np.concatenate([_cloud(seed + 1, (B, N - S, 3)), known], axis=1)
  with jax.enable_x64(True):
    got = np.asarray(interp_b(jnp.asarray(known), jnp.asarray(feats), jnp.asarray(unknown)))
  for b in range(B):
    np.testing.assert_allclose(
      got[b], np_three_nn_interpolate(known[b], feats[b], unknown[b]), rtol=1e-9, atol=1e-9
    )
  np.testing.assert_allclose(got[:, N - S :], feats, atol=1e-4)  # weight 1e8: a copy


def test_three_nn_weights_by_hand_and_float32_coincidence():
  known = jnp.array([[0.0, 0, 0], [1.0, 0, 0], [0, 2.0, 0], [0, 0, 5.0]])
  feats = jnp.array([[1.0], [0.0], [0.0], [100.0]])
  interp = jax.jit(pointops.three_nn_interpolate)
  got = interp(known, feats, jnp.array([[0.0, 0, 0], [0.5, 0, 0]]))
  # Second query: d = 0.5, 0.5, sqrt(4.25) -> weights 2, 2, 1/sqrt(4.25), normalised.
  w = np.array([2.0, 2.0, 1 / np.sqrt(4.25)])
  np.testing.assert_allclose(np.asarray(got[:, 0]), [1.0, w[0] / w.sum()], rtol=1e-6)
  # Float32 far from the origin: a coincident point must still be copied (exact zero distance).
  far = _cloud(3, (S, 3)).astype(np.float32) * 0.1 + 0.5
  f = np.random.default_rng(4).normal(size=(S, 4)).astype(np.float32)
  got = interp(jnp.asarray(far), jnp.asarray(f), jnp.asarray(far))
  np.testing.assert_allclose(np.asarray(got), f, rtol=1e-5, atol=1e-5)


def test_three_nn_interpolate_gradients_finite_at_coincidence():
  known = jnp.asarray(_cloud(5, (S, 3)), jnp.float32)
  feats = jnp.asarray(np.random.default_rng(6).normal(size=(S, 4)), jnp.float32)
  unknown = jnp.concatenate([known, known[:4] + 0.01])

  def loss(k, f, u):
    return jnp.sum(pointops.three_nn_interpolate(k, f, u) ** 2)

  grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))
  grads = grad(known, feats, unknown)
  for g in grads:
    assert np.isfinite(np.asarray(g)).all()
  # Interpolation is linear in the features, out = W f, so d sum(out^2) / df = 2 W^T W f with
  # W the oracle's interpolation matrix (the oracle applied to identity features).
  k64, f64, u64 = (np.asarray(a, np.float64) for a in (known, feats, unknown))
  w = np_three_nn_interpolate(k64, np.eye(S), u64)
  with jax.enable_x64(True):
    gf = grad(*(jnp.asarray(a) for a in (k64, f64, u64)))[1]
  np.testing.assert_allclose(np.asarray(gf), 2 * w.T @ (w @ f64), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize(
  "call",
  [
    lambda: pointops.pairwise_sq_dists(jnp.zeros((4, 2)), jnp.zeros((4, 3))),
    lambda: pointops.farthest_point_sample(jnp.zeros((4, 3)), 5),
    lambda: pointops.ball_query(jnp.zeros((4, 3)), jnp.zeros((2, 3)), 0.1, 0),
    lambda: pointops.ball_query(jnp.zeros((4, 3)), jnp.zeros((2, 3)), -1.0, 2),
    lambda: pointops.knn(jnp.zeros((4, 3)), jnp.zeros((2, 3)), 0),
    lambda: pointops.three_nn_interpolate(jnp.zeros((2, 3)), jnp.zeros((2, 1)), jnp.zeros((4, 3))),
  ],
)
def test_bad_input_raises(call):
  with pytest.raises(ValueError, match="pointops"):
    call()
