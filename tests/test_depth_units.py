"""Tests of sphere_jax/data/depth_units.py: the depth-unit plausibility rule, hand-computed."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sphere_jax.data import depth_units


def _scene(z_metres: float) -> tuple[np.ndarray, np.ndarray]:
  depth = np.full((6, 8), 3.0, np.float32)  # the background (not under the mask) never counts
  mask = np.zeros((6, 8), bool)
  mask[1:4, 2:6] = True
  depth[mask] = z_metres
  depth[1, 2] = np.nan  # no measurement: ignored
  depth[1, 3] = 0.0
  return depth, mask


@pytest.mark.parametrize(
  "z, problem",
  [
    (0.6, None),
    (0.1, None),  # the bounds themselves are plausible
    (10.0, None),
    (0.0006, "the masked objects lie 0.0006 m away (median), nearer than 0.1 m"),  # m as mm
    (600.0, "the masked objects lie 600 m away (median), farther than 10.0 m"),  # mm as m
    (-0.6, "10 of the 11 depth values under the masks are negative (the objects would be "
     "behind the camera: a -z depth?)"),
  ],
)  # fmt: skip
def test_the_median_under_the_masks_must_lie_within_the_bounds(z, problem):
  depth, mask = _scene(z)
  assert depth_units.object_depth_problem(depth, mask) == problem


def test_nothing_measured_is_no_verdict_and_a_few_negatives_are_holes():
  depth, mask = _scene(0.0)
  assert depth_units.object_depth_problem(depth, mask) is None  # the sampler skips it
  depth, mask = _scene(0.7)
  depth[2, 2:6] = -1.0  # 4 of 11 negative: invalid pixels, not a sign convention
  assert depth_units.object_depth_problem(depth, mask) is None


@settings(max_examples=50, deadline=None)
@given(z=st.floats(0.3, 5.0), wrong=st.sampled_from([1e-3, 1e-4, 1e3, 1e4]))
def test_a_thousandfold_or_larger_unit_error_of_any_real_scene_is_caught(z, wrong):
  """NOCS / HouseCat6D objects lie 0.3-5 m away: metres read as millimetres (x 1e-3) and raw
  millimetres read as metres (x 1e3) always leave 0.1..10 m."""
  depth, mask = _scene(z)
  assert depth_units.object_depth_problem(depth, mask) is None
  assert depth_units.object_depth_problem(depth * np.float32(wrong), mask) is not None
