"""sphere_jax.testing.so3 against SciPy's rotations (an independent implementation) and moments."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sphere_jax.testing import so3


def test_quaternion_to_matrix_matches_scipy():
  q = np.random.default_rng(0).standard_normal((50, 4))  # (w, x, y, z), unnormalised
  want = Rotation.from_quat(np.roll(q, -1, axis=1)).as_matrix()  # scipy: (x, y, z, w)
  np.testing.assert_allclose(so3.quaternion_to_matrix(q), want, atol=1e-14)
  with pytest.raises(ValueError, match="non-zero"):
    so3.quaternion_to_matrix(np.zeros(4))


def test_haar_rotations_have_the_haar_moments():
  """Under the Haar measure E[tr R] = 0 and E[(tr R)^2] = 1 (the trace of the defining
  representation: <chi, 1> = 0, <chi, chi> = 1); a fixed seed is repeatable."""
  r = so3.haar_rotations(40_000, seed=1)
  np.testing.assert_allclose(
    r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12
  )
  assert np.all(np.linalg.det(r) > 0)
  trace = np.trace(r, axis1=1, axis2=2)
  assert abs(trace.mean()) < 0.02 and abs((trace**2).mean() - 1) < 0.03
  np.testing.assert_array_equal(so3.haar_rotations(3, seed=5), so3.haar_rotations(3, seed=5))


@pytest.mark.parametrize("radians", [1e-12, 1e-7, 0.3, 2.0, np.pi - 1e-9, np.pi])
def test_rotation_angle_is_accurate_down_to_tiny_angles(radians):
  axis = np.array([0.3, -0.5, 0.8])
  a = so3.haar_rotations(1, seed=2)[0]
  b = a @ Rotation.from_rotvec(axis / np.linalg.norm(axis) * radians).as_matrix()
  np.testing.assert_allclose(so3.rotation_angle(a, b), np.rad2deg(radians), rtol=1e-6, atol=1e-12)


def test_axis_angle_and_axis_direction_angle():
  rz = so3.axis_angle("z", 90)
  np.testing.assert_allclose(rz @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-15)
  np.testing.assert_allclose(
    so3.axis_angle([0, 0, 2], 30),
    Rotation.from_euler("z", 30, degrees=True).as_matrix(),
    atol=1e-15,
  )
  # A rotation about y moves no y axis: the symmetric error is 0, the full one is not.
  ry = so3.axis_angle("y", 70)
  assert so3.axis_direction_angle(ry, np.eye(3)) < 1e-12
  np.testing.assert_allclose(so3.rotation_angle(ry), 70)
  np.testing.assert_allclose(so3.axis_direction_angle(so3.axis_angle("x", 25), np.eye(3)), 25)


def test_exact_quarter_turns_are_the_24_signed_permutations():
  turns = so3.exact_quarter_turns()
  assert turns.shape == (24, 3, 3) and len({t.tobytes() for t in turns}) == 24
  assert set(np.unique(turns)) == {-1.0, 0.0, 1.0}
  np.testing.assert_allclose(np.linalg.det(turns), 1.0)


def test_describe():
  assert so3.describe(np.eye(3)) == "identity"
  assert so3.describe(so3.axis_angle("z", 90)) == "90 deg about (0, 0, 1)"
  assert so3.describe(so3.axis_angle("x", 180)) == "180 deg about (1, 0, 0)"
  assert so3.describe(so3.axis_angle([0, 1, -2], 180)) == "180 deg about (0, -0.447, 0.894)"
