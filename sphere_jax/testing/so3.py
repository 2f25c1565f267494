"""Rotations for tests and measurements: Haar-uniform draws, angles, readable descriptions.

NumPy float64 on the host (a test's rotations are data, not traced values). (3, 3) matrices act
on column vectors, x' = R @ x, so a cloud P (..., N, 3) rotates as P @ R.T.

Haar-uniform rotations come from normalised Gaussian quaternions: the 4-d standard normal is
rotationally symmetric, so its direction is uniform on S^3, and the double cover S^3 -> SO(3)
carries the uniform measure to the Haar measure (Shoemake 1992; scipy's Rotation.random draws
the same way).

Angles use the chord: ||A - B||_F = 2 sqrt(2) sin(theta / 2) for rotations A, B at geodesic
angle theta, so theta = 2 arcsin(||A - B||_F / (2 sqrt 2)). Unlike arccos((tr(A^T B) - 1) / 2),
whose resolution near 0 is sqrt(eps) (1e-8 rad in float64), it resolves angles down to eps,
which is what a float64 equivariance check needs.
"""

import itertools

import numpy as np


def quaternion_to_matrix(q) -> np.ndarray:
  """Unit quaternions (..., 4) as (w, x, y, z), normalised here, -> rotations (..., 3, 3)."""
  q = np.asarray(q, np.float64)
  if q.shape[-1:] != (4,):
    raise ValueError(f"quaternion_to_matrix: need (..., 4) quaternions, got shape {q.shape}")
  norm = np.linalg.norm(q, axis=-1, keepdims=True)
  if np.any(~(norm > 0)) or not np.all(np.isfinite(q)):
    raise ValueError("quaternion_to_matrix: quaternions must be finite and non-zero")
  w, x, y, z = np.moveaxis(q / norm, -1, 0)
  rows = [
    [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
  ]
  return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def haar_rotations(count: int, seed: int = 0) -> np.ndarray:
  """(count, 3, 3) Haar-uniform rotations from `default_rng(seed)`'s Gaussian quaternions."""
  if count < 0:
    raise ValueError(f"haar_rotations: count must be >= 0, got {count}")
  return quaternion_to_matrix(np.random.default_rng(seed).standard_normal((count, 4)))


def axis_angle(axis, degrees: float) -> np.ndarray:
  """The rotation by `degrees` about `axis` ((3,), any length > 0, or 'x' / 'y' / 'z')."""
  if isinstance(axis, str):
    axis = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}[axis]
  axis = np.asarray(axis, np.float64)
  norm = np.linalg.norm(axis)
  if axis.shape != (3,) or not norm > 0:
    raise ValueError(f"axis_angle: axis must be a non-zero (3,) vector, got {axis}")
  half = np.deg2rad(degrees) / 2
  return quaternion_to_matrix(np.concatenate([[np.cos(half)], np.sin(half) * axis / norm]))


def exact_quarter_turns() -> np.ndarray:
  """(24, 3, 3) the rotations that map the coordinate axes onto themselves (signed
  permutation matrices with determinant +1): exact in any float dtype."""
  out = []
  for perm in itertools.permutations(range(3)):
    for signs in itertools.product((1.0, -1.0), repeat=3):
      m = np.zeros((3, 3))
      m[range(3), perm] = signs
      if np.linalg.det(m) > 0:
        out.append(m)
  return np.stack(out)


def rotation_angle(a, b=None) -> np.ndarray:
  """Geodesic angle in degrees between rotations a and b (..., 3, 3) (b None: the identity)."""
  a = np.asarray(a, np.float64)
  b = np.broadcast_to(np.eye(3), a.shape) if b is None else np.asarray(b, np.float64)
  chord = np.linalg.norm(a - b, axis=(-2, -1)) / (2 * np.sqrt(2))
  return np.rad2deg(2 * np.arcsin(np.clip(chord, 0.0, 1.0)))


def axis_direction_angle(a, b, axis: int = 1) -> np.ndarray:
  """Angle in degrees between column `axis` of rotations a and b (..., 3, 3): the rotation
  error of a y-symmetric object (NOCS: bottle, bowl, can), for which only R's y axis counts."""
  u = np.asarray(a, np.float64)[..., :, axis]
  v = np.asarray(b, np.float64)[..., :, axis]
  cross = np.linalg.norm(np.cross(u, v), axis=-1)
  return np.rad2deg(np.arctan2(cross, np.sum(u * v, axis=-1)))


def describe(rotation) -> str:
  """'123.4 deg about (0.12, -0.80, 0.58)' for a (3, 3) rotation; 'identity' for I."""
  r = np.asarray(rotation, np.float64)
  angle = float(rotation_angle(r))
  if angle < 1e-12:
    return "identity"
  skew = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
  if np.linalg.norm(skew) > 1e-6:
    axis = skew / np.linalg.norm(skew)
  else:  # a half turn: the axis is the eigenvector of eigenvalue +1, R + I's largest column
    plus = r + np.eye(3)
    axis = plus[:, np.argmax(np.linalg.norm(plus, axis=0))]
    axis /= np.linalg.norm(axis)
    axis *= np.sign(axis[np.argmax(np.abs(axis))])
  coords = ", ".join(f"{c:.3g}" for c in np.where(np.abs(axis) < 5e-13, 0.0, axis))
  return f"{angle:.6g} deg about ({coords})"
