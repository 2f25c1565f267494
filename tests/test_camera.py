"""Tests of sphere_jax/geometry/camera.py: the one back-projection, against K^-1 [u, v, 1] z.

The cameras have fx != fy and a principal point off the image centre (REAL275's 591.01 /
590.17, HouseCat6D's per-scene intrinsics): a swap of fx and fy, or of rows and columns, fails.
"""

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from sphere_jax.data import prepare, sample
from sphere_jax.data.formats import nocs
from sphere_jax.geometry import camera

CAMERAS = {
  "real275": tuple(nocs.REAL_INTRINSICS.tolist()),  # 591.0125, 590.16775, 322.525, 244.11084
  "skewed": (600.0, 450.0, 100.5, 370.25),  # fx/fy = 4/3, principal point far off-centre
}


def _oracle(rows, cols, z, k):
  """z K^-1 [u, v, 1]^T per pixel, by a linear solve (no formula shared with the code)."""
  fx, fy, cx, cy = k
  matrix = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
  homogeneous = np.stack([cols, rows, np.ones_like(rows)], -1).astype(np.float64)
  return np.linalg.solve(matrix, homogeneous.T).T * np.asarray(z, np.float64)[..., None]


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_backprojection_is_the_inverse_camera_matrix_times_depth(name):
  k = CAMERAS[name]
  rng = np.random.default_rng(0)
  rows, cols = rng.integers(0, 480, 50), rng.integers(0, 640, 50)
  z = rng.uniform(0.3, 3.0, 50)
  got = camera.backproject(rows, cols, z.astype(np.float32), k)
  assert got.dtype == np.float64  # float32 depth (the readers') is back-projected in float64
  np.testing.assert_allclose(got, _oracle(rows, cols, z.astype(np.float32), k), rtol=1e-12)
  # And back: each point projects onto its own pixel.
  fx, fy, cx, cy = k
  np.testing.assert_allclose(fx * got[:, 0] / got[:, 2] + cx, cols, atol=1e-9)
  np.testing.assert_allclose(fy * got[:, 1] / got[:, 2] + cy, rows, atol=1e-9)
  # A pixel right of the principal point is at +x, one below it at +y (x right, y down).
  assert camera.backproject(int(cy), int(cx) + 50, 1.0, k)[0] > 0
  assert camera.backproject(int(cy) + 50, int(cx), 1.0, k)[1] > 0


@settings(max_examples=40, deadline=None)
@example(fx=50.0, fy=50.0, cx=0.0, cy=2.2250738585e-313, z=2.0)  # a subnormal y (CI found it)
@given(
  fx=st.floats(50, 2000), fy=st.floats(50, 2000), cx=st.floats(-100, 1200),
  cy=st.floats(-100, 900), z=st.floats(0.05, 20),
)  # fmt: skip
def test_backprojection_for_any_pinhole_camera(fx, fy, cx, cy, z):
  rows, cols = np.array([0, 17, 851]), np.array([1095, 3, 640])
  k = (fx, fy, cx, cy)
  # atol: hypothesis draws subnormal principal points (cy = 2e-313), which make a coordinate
  # subnormal, and a subnormal carries too few bits for any rtol; 1e-12 m is far below a swap.
  np.testing.assert_allclose(
    camera.backproject(rows, cols, z, k), _oracle(rows, cols, np.full(3, z), k), rtol=1e-10,
    atol=1e-12,
  )


def test_the_sampler_and_the_label_tool_call_it():
  """One function: the sampler's and prepare's points are `backproject`'s (a module that
  inlines its own formula again would drop this import)."""
  assert sample.camera is camera and prepare.camera is camera
