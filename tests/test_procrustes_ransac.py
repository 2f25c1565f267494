"""Tests for sphere_jax.geometry.procrustes.ransac_umeyama: outliers, ties, degenerate samples and
non-finite pairs, against NumPy float64 Umeyama and known rotations.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from procrustes_oracle import angle_np, fibonacci_sphere, umeyama_np
from scipy.spatial.transform import Rotation

from sphere_jax.geometry import procrustes

_BATCH, _ANCHORS = 64, 768


@functools.cache
def _ransac_batch():
  """64 problems: src = noisy NOCS (2 deg per inlier, 30 % random unit vectors), dst = anchors."""
  rng = np.random.default_rng(11)
  anchors = fibonacci_sphere(_ANCHORS)
  rotations = Rotation.random(_BATCH, random_state=rng).as_matrix()
  src = np.empty((_BATCH, _ANCHORS, 3))
  outlier = np.zeros((_BATCH, _ANCHORS), bool)
  for b in range(_BATCH):
    o = anchors @ rotations[b]  # O = R^T A, row-wise
    u = np.cross(o, rng.normal(size=o.shape))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = np.cos(np.radians(2.0)) * o + np.sin(np.radians(2.0)) * u  # exactly 2 degrees off
    out = rng.permutation(_ANCHORS)[: int(0.3 * _ANCHORS)]
    v = rng.normal(size=(len(out), 3))
    o[out] = v / np.linalg.norm(v, axis=1, keepdims=True)
    src[b], outlier[b, out] = o, True
  dst = np.broadcast_to(anchors, src.shape)
  return jnp.asarray(src, jnp.float32), jnp.asarray(dst, jnp.float32), rotations, outlier


_ransac_batched = jax.jit(jax.vmap(procrustes.ransac_umeyama))


def test_ransac_recovers_rotations_with_outliers_and_is_deterministic():
  src, dst, rotations, outlier = _ransac_batch()
  keys = jax.random.split(jax.random.key(0), _BATCH)
  res = _ransac_batched(keys, src, dst)
  errors = [angle_np(res.rotation[b], rotations[b]) for b in range(_BATCH)]
  assert max(errors) < 1.0, max(errors)
  inliers = np.asarray(res.inliers)
  assert np.mean(inliers[~outlier]) > 0.98  # nearly all true inliers kept
  assert np.mean(inliers[outlier]) < 0.05  # outliers rarely pass the diameter / 10 threshold
  again = _ransac_batched(keys, src, dst)
  for a, b in zip(res, again):
    np.testing.assert_array_equal(a, b)


def test_ransac_ties_go_to_lowest_hypothesis_index():
  # Two exact, equally large consistent sets (even / odd anchors, rotations r1 / r2): every pure
  # sample scores exactly 384 inliers, so the first pure hypothesis must win.
  rng = np.random.default_rng(12)
  src = fibonacci_sphere(_ANCHORS)
  r1, r2 = Rotation.random(2, random_state=rng).as_matrix()
  even = np.arange(_ANCHORS) % 2 == 0
  dst = np.where(even[:, None], src @ r1.T, src @ r2.T)
  assert np.min(np.linalg.norm(src @ r1.T - src @ r2.T, axis=1)) > 1e-2  # no point fits both
  key = jax.random.key(3)
  res = jax.jit(functools.partial(procrustes.ransac_umeyama, inlier_threshold=1e-3))(
    key, jnp.asarray(src, jnp.float32), jnp.asarray(dst, jnp.float32)
  )
  # The documented sampling: (num_hypotheses, sample_size) indices with replacement.
  idx = np.asarray(jax.random.randint(key, (128, 5), 0, _ANCHORS))
  pure = [i for i in range(128) if len(set(even[idx[i]])) == 1]
  assert pure, "no pure sample drawn; pick another key"
  expected = r1 if even[idx[pure[0]][0]] else r2
  np.testing.assert_allclose(res.rotation, expected, atol=1e-5)
  np.testing.assert_array_equal(res.inliers, even == even[idx[pure[0]][0]])


def test_ransac_degenerate_and_no_inlier_cases_are_finite():
  rng = np.random.default_rng(13)
  src = rng.normal(size=(32, 3))
  dst = src @ Rotation.random(random_state=rng).as_matrix().T
  key = jax.random.key(1)
  ransac = jax.jit(
    procrustes.ransac_umeyama, static_argnames=("num_hypotheses", "sample_size", "with_scale")
  )
  # No hypothesis can have an inlier with a zero threshold: plain Umeyama on all pairs.
  res = ransac(
    key, jnp.asarray(src, jnp.float32), jnp.asarray(dst, jnp.float32), inlier_threshold=0.0
  )
  c, r_np, t_np = umeyama_np(src, dst)
  assert not np.any(res.inliers)
  np.testing.assert_allclose(res.rotation, r_np, atol=1e-5)
  # Only two distinct points (every sample collinear), and a constant source: no NaN.
  two = jnp.asarray(np.resize(src[:2], (32, 3)), jnp.float32)
  const = jnp.ones((32, 3), jnp.float32)
  for s, d in [(two, two), (const, jnp.asarray(dst, jnp.float32)), (const, const)]:
    res = ransac(key, s, d)
    for leaf in res[:3]:
      assert np.all(np.isfinite(leaf))
  with pytest.raises(ValueError, match="sample_size"):
    procrustes.ransac_umeyama(key, const, const, sample_size=2)


def _pairs_with_outliers(n=50, seed=14):
  """n pairs: dst = s R src + t with 0.5 deg noise, 6 outliers; (src, dst, R) float32 / f64."""
  rng = np.random.default_rng(seed)
  src = rng.normal(size=(n, 3))
  r = Rotation.random(random_state=rng).as_matrix()
  dst = 1.3 * src @ r.T + np.array([0.1, -0.2, 0.3]) + 0.005 * rng.normal(size=(n, 3))
  dst[rng.permutation(n)[:6]] = rng.normal(size=(6, 3))
  return src.astype(np.float32), dst.astype(np.float32), r


_ransac_small = jax.jit(functools.partial(procrustes.ransac_umeyama, num_hypotheses=32))


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_ransac_ignores_non_finite_pairs(bad):
  src, dst, r = _pairs_with_outliers()
  j = 17
  key = jax.random.key(5)
  finite = _ransac_small(key, np.delete(src, j, 0), np.delete(dst, j, 0))
  assert angle_np(finite.rotation, r) < 1.0  # the 49 finite pairs determine R
  for array in ("src", "dst"):
    s, d = src.copy(), dst.copy()
    (s if array == "src" else d)[j, 1] = bad
    res = _ransac_small(key, s, d)
    for leaf in res[:3]:
      assert np.all(np.isfinite(leaf)), array
    # Samples are drawn among the finite pairs: the same hypotheses as without pair j.
    np.testing.assert_allclose(res.rotation, finite.rotation, atol=1e-5)
    np.testing.assert_allclose(res.scale, finite.scale, rtol=1e-5)
    np.testing.assert_allclose(res.translation, finite.translation, atol=1e-5)
    assert not res.inliers[j]
    np.testing.assert_array_equal(np.delete(res.inliers, j), finite.inliers)


def test_ransac_gradient_is_finite_and_zero_on_non_finite_pairs():
  src, dst, _ = _pairs_with_outliers()
  g = np.random.default_rng(15).normal(size=(3, 3)).astype(np.float32)
  key = jax.random.key(6)

  def loss(s, d):
    return jnp.sum(g * procrustes.ransac_umeyama(key, s, d, num_hypotheses=32).rotation)

  src[3, 0] = np.nan
  grad = jax.jit(jax.grad(loss))(src, dst)
  expected = jax.jit(jax.grad(loss))(np.delete(src, 3, 0), np.delete(dst, 3, 0))
  assert np.all(np.isfinite(grad))
  np.testing.assert_array_equal(grad[3], 0.0)
  np.testing.assert_allclose(np.delete(grad, 3, 0), expected, atol=1e-5)


def test_ransac_on_no_finite_pair_is_the_identity():
  src = np.full((50, 3), np.nan, np.float32)  # the shape of the tests above: no new compile
  res = _ransac_small(jax.random.key(0), src, np.ones((50, 3), np.float32))
  np.testing.assert_array_equal(res.rotation, np.eye(3))
  assert res.scale == 1.0 and not np.any(res.translation) and not np.any(res.inliers)


@settings(max_examples=20, deadline=None)
@given(
  j=st.integers(0, 49),
  seed=st.integers(0, 2**31 - 1),
  bad=st.sampled_from([np.nan, np.inf, -np.inf]),
  where=st.tuples(st.integers(0, 1), st.integers(0, 2)),
)
def test_ransac_with_one_non_finite_pair_is_ransac_without_it(j, seed, bad, where):
  """For any pair, key and bad value: the result is that of the other 49 pairs (same draws)."""
  src, dst, _ = _pairs_with_outliers()
  key = jax.random.key(seed)
  expected = _ransac_small(key, np.delete(src, j, 0), np.delete(dst, j, 0))
  (src, dst)[where[0]][j, where[1]] = bad
  res = _ransac_small(key, src, dst)
  np.testing.assert_allclose(res.rotation, expected.rotation, atol=1e-5)
  np.testing.assert_array_equal(np.delete(res.inliers, j), expected.inliers)
  assert not res.inliers[j]


def test_inlier_threshold_auto_is_a_tenth_of_the_diameter_by_hand():
  """NOCS estimateSimilarityTransform: 2 x the largest distance to the centroid, / 10; only
  the valid points count (RANSAC passes the finite pairs; the others hold placeholders)."""
  src = jnp.asarray([[1.0, 0, 0], [-1.0, 0, 0], [0, 3.0, 0], [0, -3.0, 0]])
  assert float(procrustes.inlier_threshold_auto(src)) == pytest.approx(0.6)  # 2 * 3 / 10
  only_x = jnp.asarray([True, True, False, False])
  assert float(procrustes.inlier_threshold_auto(src, only_x)) == pytest.approx(0.2)
  # A mask that moves the centroid to (0.5, 1.5, 0): the largest distance is sqrt(2.5).
  shifted = jnp.asarray([True, False, True, False])
  assert float(procrustes.inlier_threshold_auto(src, shifted)) == pytest.approx(
    2 * np.sqrt(2.5) / 10, rel=1e-6
  )
  assert float(procrustes.inlier_threshold_auto(src, jnp.zeros(4, bool))) == 0.0


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(3, 40))
def test_inlier_threshold_auto_matches_numpy_for_any_masked_cloud(seed, n):
  rng = np.random.default_rng(seed)
  src = rng.normal(size=(n, 3)) * rng.uniform(0.1, 5, 3) + rng.normal(size=3)
  valid = rng.random(n) < 0.7
  valid[0] = True
  kept = src[valid]
  want = 2 * np.linalg.norm(kept - kept.mean(0), axis=1).max() / 10
  got = procrustes.inlier_threshold_auto(jnp.asarray(src, jnp.float32), jnp.asarray(valid))
  np.testing.assert_allclose(float(got), want, rtol=1e-5)
