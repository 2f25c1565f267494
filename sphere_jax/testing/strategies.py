"""hypothesis strategies for SO(3) tests: rotations, point clouds, coloured clouds with masks.

Needs hypothesis (`pip install hypothesis`, or `pip install 'sphere-jax[testing]'`); the rest of
`sphere_jax.testing` does not. Every strategy draws NumPy float64 arrays (cast them to your
dtype); bulk values come from a NumPy generator seeded by a drawn integer, so a distribution
stays what it says (Haar is Haar whatever seeds hypothesis prefers) while the structural choices
(which kind of cloud, how many points, how far from the identity) are drawn and shrunk by
hypothesis itself.

Settings: `CI` (10 examples, no deadline: a jitted function compiles on its first example) and
`THOROUGH` (300 examples) are hypothesis settings objects, usable as decorators, and registered
as the profiles 'sphere-jax-ci' and 'sphere-jax-thorough' (`--hypothesis-profile=NAME`; the
pytest plugin, `pytest -p sphere_jax.testing`, loads 'sphere-jax-ci' unless told otherwise).
"""

from typing import NamedTuple

try:
  from hypothesis import HealthCheck, settings
  from hypothesis import strategies as st
except ImportError as e:  # pragma: no cover - exercised in a subprocess without hypothesis
  raise ImportError(
    "sphere_jax.testing.strategies needs hypothesis: pip install hypothesis "
    "(or pip install 'sphere-jax[testing]'); the checks and grid_symmetries work without it"
  ) from e

import numpy as np

from sphere_jax.testing import so3

_SLOW_OK = [HealthCheck.too_slow, HealthCheck.data_too_large]
CI = settings(max_examples=10, deadline=None, suppress_health_check=_SLOW_OK)
THOROUGH = settings(max_examples=300, deadline=None, suppress_health_check=_SLOW_OK)
settings.register_profile("sphere-jax-ci", CI)
settings.register_profile("sphere-jax-thorough", THOROUGH)

_SEEDS = st.integers(0, 2**63 - 1)
ANY_SIZE = st.integers(1, 64)  # the default number of points: any N from 1 to 64


def _unit(rng: np.random.Generator) -> np.ndarray:
  v = rng.standard_normal(3)
  return v / np.linalg.norm(v)


def haar_rotations() -> st.SearchStrategy[np.ndarray]:
  """(3, 3) Haar-uniform rotations (normalised Gaussian quaternions, `so3.haar_rotations`)."""
  return _SEEDS.map(lambda seed: so3.haar_rotations(1, seed)[0])


def near_identity(max_degrees: float = 1.0) -> st.SearchStrategy[np.ndarray]:
  """Rotations within `max_degrees` of the identity (0 included: shrinks to the identity)."""
  angles = st.floats(0.0, max_degrees, allow_nan=False)
  return st.builds(lambda s, a: so3.axis_angle(_unit(np.random.default_rng(s)), a), _SEEDS, angles)


def near_half_turn(max_degrees: float = 1.0) -> st.SearchStrategy[np.ndarray]:
  """Rotations within `max_degrees` of a half turn (180 deg: where the axis-angle and
  quaternion charts are singular) about a random axis."""
  offsets = st.floats(0.0, max_degrees, allow_nan=False)
  return st.builds(
    lambda s, a: so3.axis_angle(_unit(np.random.default_rng(s)), 180.0 - a), _SEEDS, offsets
  )


def axis_aligned() -> st.SearchStrategy[np.ndarray]:
  """The 24 rotations mapping the coordinate axes onto themselves (exact signed permutations)."""
  return st.sampled_from(list(so3.exact_quarter_turns()))


def rotations() -> st.SearchStrategy[np.ndarray]:
  """Any of the above: Haar-uniform, near the identity, near a half turn, axis-aligned."""
  return st.one_of(haar_rotations(), near_identity(), near_half_turn(), axis_aligned())


CLOUD_KINDS = ("gaussian", "ball", "duplicates", "planar", "collinear", "near_origin", "outliers")


def _cloud(kind: str, n: int, seed: int, scale: float) -> np.ndarray:
  """(n, 3) float64 points of one kind (see `point_clouds`)."""
  if n < 1:
    raise ValueError(f"point clouds need at least one point, got num_points={n}")
  rng = np.random.default_rng(seed)
  gauss = rng.standard_normal((n, 3)) * scale / 2
  if kind == "gaussian":
    return gauss
  if kind == "ball":
    d = rng.standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * scale * rng.uniform(0, 1, (n, 1)) ** (1 / 3)
  if kind == "duplicates":  # exact copies of a few points
    return gauss[rng.integers(0, max(1, (n + 2) // 3), n)]
  if kind == "planar":  # a random plane through a random offset
    u, v = np.linalg.qr(rng.standard_normal((3, 3)))[0][:, :2].T
    offset = rng.standard_normal(3) * scale / 4
    return offset + gauss[:, :1] * u + gauss[:, 1:2] * v
  if kind == "collinear":  # a random line, not through the origin
    return rng.standard_normal(3) * scale / 4 + gauss[:, :1] * _unit(rng)
  if kind == "near_origin":  # a tiny cloud, one point exactly at the origin
    tiny = gauss * 1e-6
    tiny[0] = 0.0
    return tiny
  if kind == "outliers":  # max(1, n // 10) points at 50-150 x scale, the rest near
    # At a drawn radius, not gauss * 100: a Gaussian point near 0 stays near when scaled.
    far = rng.choice(n, max(1, n // 10), replace=False)
    radii = scale * rng.uniform(50, 150, (len(far), 1))
    gauss[far] = np.stack([_unit(rng) for _ in far]) * radii
    return gauss
  raise ValueError(f"unknown cloud kind {kind!r}: choose from {', '.join(CLOUD_KINDS)}")


def point_clouds(
  num_points: int | st.SearchStrategy[int] = ANY_SIZE,
  *,
  scale: float = 0.5,
  kinds=CLOUD_KINDS,
) -> st.SearchStrategy[np.ndarray]:
  """(N, 3) float64 clouds of radius ~`scale` of the `kinds` (CLOUD_KINDS): Gaussian, uniform in
  a ball, exact duplicates, planar, collinear, near the origin (one point exactly 0), far
  outliers. `num_points` an int for a fixed N (one jit compile for all examples) or a
  strategy (any N: a compile per new N)."""
  sizes = st.just(num_points) if isinstance(num_points, int) else num_points
  return st.builds(_cloud, st.sampled_from(tuple(kinds)), sizes, _SEEDS, st.just(scale))


class ColouredCloud(NamedTuple):
  points: np.ndarray  # (N, 3) float64
  rgb: np.ndarray  # (N, 3) float64 in [0, 1], exact 0 and 1 included
  mask: np.ndarray  # (N,) bool, at least one True: which points are valid (padding False)


def _colours(points: np.ndarray, seed: int, valid_fraction: float) -> ColouredCloud:
  rng = np.random.default_rng(seed)
  n = len(points)
  rgb = rng.uniform(0, 1, (n, 3))
  rgb[rng.random((n, 3)) < 0.1] = 0.0
  rgb[rng.random((n, 3)) < 0.1] = 1.0
  mask = rng.random(n) < valid_fraction
  mask[rng.integers(0, n)] = True
  return ColouredCloud(points, rgb, mask)


def coloured_clouds(
  num_points: int | st.SearchStrategy[int] = ANY_SIZE,
  *,
  scale: float = 0.5,
  kinds=CLOUD_KINDS,
) -> st.SearchStrategy[ColouredCloud]:
  """`ColouredCloud`s: a `point_clouds` cloud, colours in [0, 1] with exact 0 and 1 among them,
  and a validity mask keeping a drawn fraction (at least one point) of them."""
  return st.builds(
    _colours, point_clouds(num_points, scale=scale, kinds=kinds), _SEEDS, st.floats(0.05, 1.0)
  )
