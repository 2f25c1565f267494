"""Tests for sphere_jax.geometry.procrustes against NumPy float64 and finite differences."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from sphere_jax.geometry import procrustes

# --- independent oracles ---------------------------------------------------------------------


def umeyama_np(src, dst, weights=None, with_scale=True):
  """Umeyama (1991) closed form in float64 NumPy, with normalised weights."""
  src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
  w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
  w = w / w.sum()
  mu_x, mu_y = w @ src, w @ dst
  xc, yc = src - mu_x, dst - mu_y
  sigma_xy = (yc * w[:, None]).T @ xc
  var_x = np.sum(w * np.sum(xc**2, axis=1))
  u, d, vt = np.linalg.svd(sigma_xy)
  s = np.eye(3)
  if np.linalg.det(u) * np.linalg.det(vt) < 0:  # Umeyama's S = diag(1, 1, -1)
    s[2, 2] = -1.0
  r = u @ s @ vt
  c = np.trace(np.diag(d) @ s) / var_x if with_scale else 1.0
  return c, r, mu_y - c * r @ mu_x


def angle_np(r1, r2):
  cos = (np.trace(np.asarray(r1, np.float64).T @ np.asarray(r2, np.float64)) - 1.0) / 2.0
  return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def fibonacci_sphere(n):
  i = np.arange(n) + 0.5
  z = 1.0 - 2.0 * i / n
  phi = np.pi * (3.0 - np.sqrt(5.0)) * i
  r = np.sqrt(1.0 - z * z)
  return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def reflected_problem(seed):
  """dst = s0 R F src + t0, F reflecting src's smallest principal axis: det(covariance) < 0.

  With src covariance R0 diag(a2, b2, c2) R0^T (c2 smallest) and F = R0 diag(1, 1, -1) R0^T, the
  covariance is H = s0 R F cov_src, whose proper-rotation Procrustes answer is R exactly, with
  scale s0 (a2 + b2 - c2) / (a2 + b2 + c2).
  """
  rng = np.random.default_rng(seed)
  r0, r = Rotation.random(2, random_state=rng).as_matrix()
  axes = np.sqrt(3.0) * np.concatenate([np.eye(3), -np.eye(3)])  # identity second moment
  a2b2c2 = np.array([2.0, 1.0, 0.25])
  src = axes * np.sqrt(a2b2c2) @ r0.T + rng.normal(size=3)
  f = r0 @ np.diag([1.0, 1.0, -1.0]) @ r0.T
  s0, t0 = 1.5, rng.normal(size=3)
  dst = s0 * src @ (r @ f).T + t0
  scale = s0 * (a2b2c2[0] + a2b2c2[1] - a2b2c2[2]) / a2b2c2.sum()
  return src, dst, scale, r, dst.mean(0) - scale * r @ src.mean(0)


_umeyama_jit = jax.jit(procrustes.umeyama, static_argnames="with_scale")

# --- values ----------------------------------------------------------------------------------


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), weighted=st.booleans())
def test_umeyama_recovers_exact_similarity(seed, weighted):
  rng = np.random.default_rng(seed)
  src = rng.normal(size=(12, 3))
  r = Rotation.random(random_state=rng).as_matrix()
  scale, t = rng.uniform(0.5, 2.0), rng.uniform(-1.0, 1.0, size=3)
  dst = scale * src @ r.T + t
  w = rng.uniform(0.1, 3.0, size=12).astype(np.float32) if weighted else None
  fit = _umeyama_jit(jnp.asarray(src, jnp.float32), jnp.asarray(dst, jnp.float32), w)
  assert abs(float(fit.scale) - scale) < 1e-5
  np.testing.assert_allclose(fit.rotation, r, atol=1e-5)
  np.testing.assert_allclose(fit.translation, t, atol=1e-5)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_umeyama_reflected_covariance_known_answer(seed):
  src, dst, scale, r, t = reflected_problem(seed)
  cov = (dst - dst.mean(0)).T @ (src - src.mean(0))
  assert np.linalg.det(cov) < 0  # the case the reflection correction exists for
  fit = _umeyama_jit(jnp.asarray(src, jnp.float32), jnp.asarray(dst, jnp.float32))
  assert abs(float(fit.scale) - scale) < 1e-5
  np.testing.assert_allclose(fit.rotation, r, atol=1e-5)
  np.testing.assert_allclose(fit.translation, t, atol=1e-5)
  assert np.linalg.det(np.asarray(fit.rotation)) == pytest.approx(1.0, abs=1e-5)
  np.testing.assert_allclose(umeyama_np(src, dst)[1], r, atol=1e-12)  # the oracle agrees


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), weighted=st.booleans(), reflect=st.booleans())
def test_umeyama_matches_numpy_on_noisy_data(seed, weighted, reflect):
  rng = np.random.default_rng(seed)
  src = rng.normal(size=(12, 3))
  r = Rotation.random(random_state=rng).as_matrix()
  if reflect:
    r = r @ np.diag([1.0, 1.0, -1.0])
  dst = 1.3 * src @ r.T + rng.normal(size=3) + 0.05 * rng.normal(size=(12, 3))
  w = rng.uniform(0.1, 3.0, size=12) if weighted else None
  c, r_np, t_np = umeyama_np(src, dst, w)
  fit = _umeyama_jit(
    jnp.asarray(src, jnp.float32),
    jnp.asarray(dst, jnp.float32),
    None if w is None else jnp.asarray(w, jnp.float32),
  )
  assert abs(float(fit.scale) - c) < 1e-5
  np.testing.assert_allclose(fit.rotation, r_np, atol=1e-5)
  np.testing.assert_allclose(fit.translation, t_np, atol=2e-5)


def test_umeyama_zero_one_weights_fit_the_subset_and_rigid_mode():
  rng = np.random.default_rng(7)
  src, dst = rng.normal(size=(12, 3)), rng.normal(size=(12, 3))
  mask = np.arange(12) % 3 != 0
  c, r_np, t_np = umeyama_np(src[mask], dst[mask])
  fit = _umeyama_jit(
    jnp.asarray(src, jnp.float32), jnp.asarray(dst, jnp.float32), jnp.asarray(mask, jnp.float32)
  )
  assert abs(float(fit.scale) - c) < 1e-5
  np.testing.assert_allclose(fit.rotation, r_np, atol=1e-5)
  np.testing.assert_allclose(fit.translation, t_np, atol=1e-5)
  _, r_rigid, t_rigid = umeyama_np(src, dst, with_scale=False)
  rigid = _umeyama_jit(jnp.asarray(src, jnp.float32), jnp.asarray(dst, jnp.float32), None, False)
  assert float(rigid.scale) == 1.0
  np.testing.assert_allclose(rigid.rotation, r_rigid, atol=1e-5)
  np.testing.assert_allclose(rigid.translation, t_rigid, atol=1e-5)


def test_umeyama_degenerate_inputs_are_finite_and_bad_shapes_raise():
  ones = jnp.ones((6, 3))
  line = jnp.outer(jnp.arange(6.0), jnp.array([1.0, 2.0, 3.0]))
  cases = [(ones, ones, None), (line, 2.0 * line, None), (line, line, jnp.zeros(6))]
  for src, dst, w in cases:
    fit = procrustes.umeyama(src, dst, w)
    for leaf in fit:
      assert np.all(np.isfinite(leaf))
    assert np.linalg.det(np.asarray(fit.rotation)) == pytest.approx(1.0, abs=1e-5)
  with pytest.raises(ValueError, match="dst"):
    procrustes.umeyama(jnp.ones((5, 3)), jnp.ones((4, 3)))
  with pytest.raises(ValueError, match="src"):
    procrustes.umeyama(jnp.ones((5, 2)), jnp.ones((5, 2)))
  with pytest.raises(ValueError, match="weights"):
    procrustes.umeyama(jnp.ones((5, 3)), jnp.ones((5, 3)), jnp.ones(4))


# --- gradients (float64, central differences) ------------------------------------------------


def _fd_relative_error(f, x, step=1e-6):
  """|grad f - central differences| / |central differences| for f: R^n -> R at x (float64)."""
  n = x.size
  basis = np.eye(n).reshape((n,) + x.shape)
  f_batch = jax.jit(jax.vmap(f))
  fd = (f_batch(x + step * basis) - f_batch(x - step * basis)) / (2 * step)
  grad = jax.grad(f)(x)
  assert np.all(np.isfinite(grad)) and np.all(np.isfinite(fd))
  return float(np.linalg.norm(grad.reshape(-1) - fd) / np.linalg.norm(fd))


def _polar_cases():
  rng = np.random.default_rng(3)
  generic = rng.normal(size=(3, 3))
  if np.linalg.det(generic) < 0:
    generic = -generic
  reflected = rng.normal(size=(3, 3)) @ np.diag([3.0, 2.0, 1.0])
  reflected = reflected if np.linalg.det(reflected) < 0 else -reflected
  return {
    "identity": np.eye(3),
    "diag221": np.diag([2.0, 2.0, 1.0]),
    "generic": generic,
    "reflected": reflected,
  }


@pytest.mark.parametrize("case", ["identity", "diag221", "generic", "reflected"])
def test_special_procrustes_gradient_matches_finite_differences(case):
  with jax.enable_x64(True):
    h = jnp.asarray(_polar_cases()[case], jnp.float64)
    g = jnp.asarray(np.random.default_rng(4).normal(size=(3, 3)))
    r = procrustes.special_procrustes(h)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert float(jnp.linalg.det(r)) == pytest.approx(1.0)
    err = _fd_relative_error(lambda x: jnp.sum(g * procrustes.special_procrustes(x)), h)
    assert err < 1e-6, err


def test_plain_svd_gradient_is_nan_where_ours_is_not():
  """The identity and diag(2, 2, 1) are the points that catch a regression to jnp.linalg.svd."""

  def plain(h):
    u, _, vh = jnp.linalg.svd(h)
    return u @ vh

  g = jnp.arange(9.0).reshape(3, 3)
  for h in (jnp.eye(3), jnp.diag(jnp.array([2.0, 2.0, 1.0]))):
    assert np.any(np.isnan(jax.grad(lambda x: jnp.sum(g * plain(x)))(h)))
    ours = jax.grad(lambda x: jnp.sum(g * procrustes.special_procrustes(x)))(h)
    assert np.all(np.isfinite(ours))
  # At H = I the polar factor is I + skew(dH) to first order: the gradient is skew(g).
  ours = jax.grad(lambda x: jnp.sum(g * procrustes.special_procrustes(x)))(jnp.eye(3))
  np.testing.assert_allclose(ours, 0.5 * (g - g.T), atol=1e-6)


def test_special_procrustes_gradient_finite_at_genuine_singularity():
  # det < 0 with s_2 = s_3: the rotation is not unique; the clamp keeps the gradient finite.
  h = jnp.diag(jnp.array([2.0, 1.0, -1.0]))
  grad = jax.grad(
    lambda x: jnp.sum(jnp.arange(9.0).reshape(3, 3) * procrustes.special_procrustes(x))
  )(h)
  assert np.all(np.isfinite(grad))
  assert np.all(
    np.isfinite(jax.grad(lambda x: procrustes.special_procrustes(x)[0, 1])(jnp.zeros((3, 3))))
  )


def _umeyama_cases():
  rng = np.random.default_rng(5)
  octahedron = np.concatenate([np.eye(3), -np.eye(3)]) + 0.3  # covariance ∝ I
  diag221 = np.concatenate([np.eye(3), -np.eye(3)]) * np.sqrt([2.0, 2.0, 1.0])
  generic_src = rng.normal(size=(6, 3))
  r = Rotation.random(random_state=rng).as_matrix()
  generic_dst = 0.8 * generic_src @ r.T + 0.1 * rng.normal(size=(6, 3)) + 1.0
  ref_src, ref_dst, *_ = reflected_problem(6)
  ref_dst = ref_dst + 0.05 * rng.normal(size=ref_dst.shape)
  return {
    "identity_isotropic": (octahedron, octahedron),
    "identity_diag221": (diag221, diag221),
    "generic": (generic_src, generic_dst),
    "reflected": (ref_src, ref_dst),
  }


@pytest.mark.parametrize("case", ["identity_isotropic", "identity_diag221", "generic", "reflected"])
def test_umeyama_gradient_matches_finite_differences(case):
  with jax.enable_x64(True):
    src, dst = (jnp.asarray(a, jnp.float64) for a in _umeyama_cases()[case])
    n = src.shape[0]
    rng = np.random.default_rng(8)
    c_s, c_r, c_t = (
      rng.normal(),
      jnp.asarray(rng.normal(size=(3, 3))),
      jnp.asarray(rng.normal(size=3)),
    )
    w0 = jnp.asarray(rng.uniform(0.5, 2.0, size=n))

    def objective(x):
      s, r, t = procrustes.umeyama(x[:n], x[n : 2 * n], x[2 * n :, 0])
      return c_s * s + jnp.sum(c_r * r) + jnp.dot(c_t, t)

    weights = jnp.broadcast_to(w0[:, None], (n, 3)) if case == "generic" else jnp.ones((n, 3))
    x = jnp.concatenate([src, dst, weights])
    fit = procrustes.umeyama(src, dst, x[2 * n :, 0])
    for leaf in fit:
      assert np.all(np.isfinite(leaf))
    err = _fd_relative_error(objective, x)
    assert err < 1e-6, err


# --- RANSAC ----------------------------------------------------------------------------------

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
