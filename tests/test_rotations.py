"""Tests for sphere_jax.geometry.rotations against NumPy / SciPy float64 and brute force."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from sphere_jax.geometry import rotations


def ry_np(beta):
  c, s = np.cos(beta), np.sin(beta)
  return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def angle_np(r1, r2):
  cos = (np.trace(np.asarray(r1, np.float64).T @ np.asarray(r2, np.float64)) - 1.0) / 2.0
  return np.arccos(np.clip(cos, -1.0, 1.0))


def haar_angle_cdf(theta):
  """CDF of the rotation angle of a Haar-random rotation: density (1 - cos t) / pi on [0, pi]."""
  return (theta - np.sin(theta)) / np.pi


def ks_statistic(samples, cdf):
  x = np.sort(samples)
  n = len(x)
  c = cdf(x)
  return max(np.max(np.arange(1, n + 1) / n - c), np.max(c - np.arange(n) / n))


_N = 4096
_random_batch = jax.jit(jax.vmap(rotations.random_rotation))
_perturb_batch = jax.jit(jax.vmap(lambda k: rotations.random_euler_perturbation(k, 20.0)))
_geodesic = jax.jit(jax.vmap(rotations.geodesic_angle))
_y_angle = jax.jit(jax.vmap(rotations.y_axis_angle))
_canon = jax.jit(jax.vmap(rotations.canonicalize_y_symmetric))


def test_random_rotation_is_uniform_on_so3():
  r = np.asarray(_random_batch(jax.random.split(jax.random.key(0), _N)), np.float64)
  np.testing.assert_allclose(
    np.einsum("nji,njk->nik", r, r), np.broadcast_to(np.eye(3), r.shape), atol=1e-5
  )
  np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-5)
  # Haar moments: E[R] = 0 (each entry has variance 1/3), E[tr R] = 0, E[(tr R)^2] = 1.
  assert np.max(np.abs(r.mean(0))) < 5 * np.sqrt(1 / 3 / _N)
  trace = np.trace(r, axis1=1, axis2=2)
  assert abs(trace.mean()) < 5 / np.sqrt(_N)
  assert abs(np.mean(trace**2) - 1.0) < 0.1
  # Angle distribution: Kolmogorov-Smirnov against (t - sin t) / pi (1 % critical value).
  theta = np.arccos(np.clip((trace - 1) / 2, -1, 1))
  assert ks_statistic(theta, haar_angle_cdf) < 1.63 / np.sqrt(_N)
  # The test discriminates: uniform angles on [0, pi] (a common mistake) fail it.
  wrong = np.random.default_rng(0).uniform(0, np.pi, _N)
  assert ks_statistic(wrong, haar_angle_cdf) > 1.63 / np.sqrt(_N)


def test_quaternion_to_matrix_matches_scipy():
  q = np.random.default_rng(1).normal(size=(8, 4))
  ours = jax.vmap(rotations.quaternion_to_matrix)(jnp.asarray(q, jnp.float32))
  expected = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()  # scipy is scalar-last
  np.testing.assert_allclose(ours, expected, atol=1e-6)
  np.testing.assert_allclose(rotations.quaternion_to_matrix(jnp.zeros(4)), np.eye(3))


@settings(max_examples=20, deadline=None)
@given(
  angles=st.lists(st.floats(-np.pi, np.pi), min_size=3, max_size=3),
  order=st.sampled_from(["xyz", "zyx", "zxz"]),
)
def test_euler_to_matrix_matches_scipy_intrinsic(angles, order):
  expected = Rotation.from_euler(order.upper(), angles).as_matrix()
  ours = rotations.euler_to_matrix(jnp.asarray(angles, jnp.float32), order)
  np.testing.assert_allclose(ours, expected, atol=1e-6)


def test_euler_to_matrix_is_rx_ry_rz_and_validates():
  a, b, c = 0.3, -0.7, 1.1
  rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
  rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
  np.testing.assert_allclose(
    rotations.euler_to_matrix(jnp.array([a, b, c])), rx @ ry_np(b) @ rz, atol=1e-6
  )
  with pytest.raises(ValueError, match="order"):
    rotations.euler_to_matrix(jnp.zeros(3), "xxy")
  with pytest.raises(ValueError, match="angles"):
    rotations.euler_to_matrix(jnp.zeros(2))


def test_random_euler_perturbation_range():
  r = np.asarray(_perturb_batch(jax.random.split(jax.random.key(2), 2048)), np.float64)
  angles = np.degrees(Rotation.from_matrix(r).as_euler("XYZ"))  # R = Rx @ Ry @ Rz
  assert np.all(np.abs(angles) <= 20.0 + 1e-3)
  assert np.all(np.max(np.abs(angles), axis=0) > 19.5)  # the whole range is used, per axis
  assert np.all(np.abs(angles.mean(0)) < 1.0)
  # Uniform on [-20, 20]: standard deviation 20 / sqrt(3).
  np.testing.assert_allclose(angles.std(0), 20.0 / np.sqrt(3.0), rtol=0.05)


def test_geodesic_angle_matches_numpy_arccos():
  r = Rotation.random(64, random_state=3).as_matrix()
  r1, r2 = r[:32], r[32:]
  ours = _geodesic(jnp.asarray(r1, jnp.float32), jnp.asarray(r2, jnp.float32))
  np.testing.assert_allclose(ours, [angle_np(a, b) for a, b in zip(r1, r2)], atol=1e-5)
  # Exactly known angles, including 0 and pi.
  known = np.array([0.0, 1e-5, 0.5, 2.0, np.pi])
  r2 = np.stack([r1[0] @ Rotation.from_rotvec([0, 0, t]).as_matrix() for t in known])
  ours = _geodesic(
    jnp.asarray(np.broadcast_to(r1[0], r2.shape), jnp.float32), jnp.asarray(r2, jnp.float32)
  )
  np.testing.assert_allclose(ours, known, rtol=1e-3, atol=1e-6)


def test_geodesic_and_y_angle_gradients_are_finite():
  r = rotations.random_rotation(jax.random.key(4))
  flip = r @ jnp.diag(jnp.array([-1.0, 1.0, -1.0]))  # half turn about y: both angles degenerate
  for fn in (rotations.geodesic_angle, rotations.y_axis_angle):
    for other in (r, flip):
      grad = jax.grad(fn, argnums=(0, 1))(r, other)
      assert all(np.all(np.isfinite(g)) for g in grad)
  assert float(rotations.geodesic_angle(r, flip)) == pytest.approx(np.pi, abs=1e-3)


def test_y_axis_angle_matches_numpy():
  r = Rotation.random(64, random_state=5).as_matrix()
  r1, r2 = r[:32], r[32:]
  expected = np.arccos(np.clip(np.einsum("ni,ni->n", r1[:, :, 1], r2[:, :, 1]), -1, 1))
  ours = _y_angle(jnp.asarray(r1, jnp.float32), jnp.asarray(r2, jnp.float32))
  np.testing.assert_allclose(ours, expected, atol=1e-5)
  # Invariant to rotations about the object's y axis.
  spun = np.einsum("nij,jk->nik", r2, ry_np(1.234))
  np.testing.assert_allclose(
    _y_angle(jnp.asarray(r1, jnp.float32), jnp.asarray(spun, jnp.float32)), expected, atol=1e-5
  )


def test_canonicalize_y_symmetric_is_brute_force_argmax_trace():
  r = Rotation.random(32, random_state=6).as_matrix()
  ours = np.asarray(_canon(jnp.asarray(r, jnp.float32)), np.float64)
  betas = np.linspace(0.0, 2 * np.pi, 200_001)
  cos, sin = np.cos(betas), np.sin(betas)
  for rot, canon in zip(r, ours):
    # tr(R R_y(b)) = R11 + cos b (R00 + R22) + sin b (R20 - R02), evaluated via R_y explicitly
    # at the best grid point only to keep the check independent of that identity.
    traces = rot[0, 0] * cos - rot[0, 2] * sin + rot[1, 1] + rot[2, 0] * sin + rot[2, 2] * cos
    best = betas[np.argmax(traces)]
    np.testing.assert_allclose(canon, rot @ ry_np(best), atol=1e-4)
    assert np.trace(canon) == pytest.approx(np.trace(rot @ ry_np(best)), abs=1e-6)
    # Equivalent: R^T R_c is a rotation about y.
    rel = rot.T @ canon
    np.testing.assert_allclose(rel[:, 1], [0, 1, 0], atol=1e-6)
    np.testing.assert_allclose(rel.T @ rel, np.eye(3), atol=1e-5)
  # Idempotent.
  np.testing.assert_allclose(_canon(jnp.asarray(ours, jnp.float32)), ours, atol=1e-5)


def test_canonicalize_y_symmetric_degenerate_half_turns():
  # Half turns about any axis in the xz plane: every y-equivalent has the same trace.
  axes = [[1, 0, 0], [0, 0, 1], [np.cos(0.4), 0, np.sin(0.4)]]
  r = jnp.asarray(Rotation.from_rotvec(np.pi * np.array(axes)).as_matrix(), jnp.float32)
  out = _canon(r)
  assert np.all(np.isfinite(out))
  np.testing.assert_allclose(out, r, atol=1e-6)
  grad = jax.grad(lambda x: jnp.sum(rotations.canonicalize_y_symmetric(x)))(r[0])
  assert np.all(np.isfinite(grad))
