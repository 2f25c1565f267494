"""sphere_jax.testing.strategies: each strategy draws what it says; without hypothesis the
package still imports and the strategies module says how to install it."""

import os
import subprocess
import sys

import numpy as np
from hypothesis import given, settings

from sphere_jax.testing import so3
from sphere_jax.testing import strategies as so3st

FEW = settings(so3st.CI, max_examples=15)
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def assert_rotation(r):
  assert r.shape == (3, 3) and r.dtype == np.float64
  np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
  assert np.linalg.det(r) > 0


@FEW
@given(so3st.rotations())
def test_rotations_are_rotations(r):
  assert_rotation(r)


@FEW
@given(so3st.near_identity(2.0), so3st.near_half_turn(3.0), so3st.axis_aligned())
def test_near_identity_near_half_turn_and_axis_aligned(small, half, aligned):
  assert so3.rotation_angle(small) <= 2.0 + 1e-9
  assert 177.0 - 1e-9 <= so3.rotation_angle(half) <= 180.0
  assert set(np.unique(aligned)) <= {-1.0, 0.0, 1.0}
  for r in (small, half, aligned):
    assert_rotation(r)


def rank(points, tol=1e-9):
  s = np.linalg.svd(points - points[:1], compute_uv=False)
  return int(np.sum(s > tol * max(1.0, s[0])))


@FEW
@given(
  so3st.point_clouds(16, kinds=("planar",)),
  so3st.point_clouds(16, kinds=("collinear",)),
  so3st.point_clouds(16, kinds=("duplicates",)),
  so3st.point_clouds(16, kinds=("near_origin",)),
  so3st.point_clouds(16, kinds=("outliers",)),
)
def test_each_cloud_kind_has_its_structure(planar, line, dupes, tiny, outliers):
  for cloud in (planar, line, dupes, tiny, outliers):
    assert cloud.shape == (16, 3) and np.all(np.isfinite(cloud))
  assert rank(planar) <= 2 and rank(line) <= 1
  assert len(np.unique(dupes, axis=0)) <= 6  # (16 + 2) // 3 distinct points at most
  assert np.any(np.all(tiny == 0, axis=1)) and np.abs(tiny).max() < 1e-4
  radii = np.linalg.norm(outliers, axis=1)
  assert radii.max() > 10 * np.median(radii)


def test_outliers_are_far_for_every_seed():
  """The seed a CI run drew (898939154: gauss * 100 of a point near 0 was not far), and more."""
  for seed in (898939154, *range(300)):
    radii = np.linalg.norm(so3st._cloud("outliers", 16, seed, 0.5), axis=1)
    assert radii.max() >= 25.0 and np.median(radii) < 2.5, seed  # 50 x scale; near points


@FEW
@given(so3st.point_clouds(), so3st.coloured_clouds(8))
def test_any_size_clouds_and_coloured_clouds(cloud, coloured):
  assert 1 <= len(cloud) <= 64
  points, rgb, mask = coloured
  assert points.shape == rgb.shape == (8, 3) and mask.shape == (8,) and mask.any()
  assert rgb.min() >= 0 and rgb.max() <= 1


def test_profiles_are_registered():
  assert so3st.settings.get_profile("sphere-jax-ci").max_examples == 10
  assert so3st.settings.get_profile("sphere-jax-thorough").max_examples == 300


def test_without_hypothesis_the_package_imports_and_strategies_name_the_install():
  code = (
    "import sys; sys.modules['hypothesis'] = None\n"
    "import numpy as np\n"
    "import sphere_jax.testing as t\n"
    "t.assert_invariant(lambda p: np.linalg.norm(p, axis=-1), np.ones((4, 3)))\n"
    "try:\n  t.strategies\nexcept ImportError as e:\n  print('ImportError:', e)\n"
  )
  env = dict(os.environ, PYTHONPATH=REPO, JAX_PLATFORMS="cpu")
  out = subprocess.run(
    [sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=REPO, check=True
  )
  assert "ImportError: sphere_jax.testing.strategies needs hypothesis: pip install hypothesis" in (
    out.stdout
  )
