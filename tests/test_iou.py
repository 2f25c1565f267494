"""Tests for sphere_jax.eval.iou: quirk and corrected IoUs by hand, the y sweep, a loop oracle."""

import math

import numpy as np
import pytest
from nocs_oracle import oracle_iou, random_results, rot, rt

from sphere_jax.eval.iou import box_corners, pairwise_iou


def test_box_corners_layout():
  got = box_corners(np.array([2.0, 4.0, 6.0]))
  assert got.shape == (3, 8)
  assert got[:, 0].tolist() == [1, 2, 3] and got[:, 3].tolist() == [-1, 2, -3]
  assert got[:, 5].tolist() == [1, -2, -3] and got[:, 7].tolist() == [-1, -2, -3]


def test_iou_quirk_hand_computed_axis_aligned_shift():
  # Unit cubes at z=2 and z=2.5, no rotation. Per corner k the quirk interval is
  # [min(x, y), z] (z dominates): GT widths {3,3,3,2, 2,2,2,1}, pred widths +0.5, GT inside.
  gt, pred = rt(t=(0, 0, 2.0)), rt(t=(0, 0, 2.5))
  quirk = pairwise_iou(pred[None], np.ones((1, 3)), gt[None], np.ones((1, 3)), np.array([False]))
  fixed = pairwise_iou(
    pred[None], np.ones((1, 3)), gt[None], np.ones((1, 3)), np.array([False]), corrected=True
  )
  expected = 432 / (3.5**3 * 2.5 * 2.5**3 * 1.5)  # = 0.17196...
  np.testing.assert_allclose(quirk[0, 0], expected, rtol=1e-6)
  np.testing.assert_allclose(fixed[0, 0], 1 / 3, rtol=1e-6)  # exact 3D IoU: 0.5 / 1.5
  assert quirk.dtype == np.float32


def test_iou_quirk_hand_computed_rotated_and_identical():
  # A unit cube rotated 90 degrees about z is the same box: corrected IoU 1. The quirk pairs
  # corner k with corner k, which moved: intersection widths {2,2,3,3,1,1,2,2} = 144,
  # both volumes 432, so 144 / (432 + 432 - 144) = 0.2.
  gt, pred = rt(t=(0, 0, 2.0)), rt(rot("z", 90), t=(0, 0, 2.0))
  args = (np.ones((1, 3)), gt[None], np.ones((1, 3)), np.array([False]))
  np.testing.assert_allclose(pairwise_iou(pred[None], *args)[0, 0], 0.2, rtol=1e-6)
  np.testing.assert_allclose(pairwise_iou(pred[None], *args, corrected=True)[0, 0], 1.0, 1e-6)
  # Identical boxes: both are 1.
  np.testing.assert_allclose(pairwise_iou(gt[None], *args)[0, 0], 1.0, rtol=1e-6)


def test_corrected_iou_is_enclosing_box_iou_when_rotated():
  # Box (a, b, c) rotated by phi about y: enclosing box a|cos|+c|sin| by b by a|sin|+c|cos|.
  a, b, c, phi = 0.3, 0.2, 0.1, math.radians(30)
  gt, pred = rt(t=(0.05, 0, 1.0)), rt(rot("y", 30), t=(0.05, 0, 1.0))
  sx, sz = a * math.cos(phi) + c * math.sin(phi), a * math.sin(phi) + c * math.cos(phi)
  inter = min(a, sx) * b * min(c, sz)
  expected = inter / (a * b * c + sx * b * sz - inter)
  s = np.array([[a, b, c]])
  got = pairwise_iou(pred[None], s, gt[None], s, np.array([False]), corrected=True)
  np.testing.assert_allclose(got[0, 0], expected, rtol=1e-6)


@pytest.mark.parametrize("corrected", [False, True])
def test_symmetry_sweep(corrected):
  # The sweep turns the prediction by multiples of 18 degrees: 54 + 306 = 360 restores it
  # exactly; 45 degrees cannot be undone (the nearest sweep angle leaves 9 degrees).
  s = np.array([[0.3, 0.5, 0.1]])
  gt = rt(t=(0.02, 0.01, 0.8))
  p54, p45 = (rt(rot("y", d), t=(0.02, 0.01, 0.8)) for d in (54, 45))
  swept45 = [rt(rot("y", 45 + 18 * k), t=(0.02, 0.01, 0.8)) for k in range(20)]

  def iou(pred, sym):
    return pairwise_iou(pred[None], s, gt[None], s, np.array([sym]), corrected=corrected)[0, 0]

  np.testing.assert_allclose(iou(p54, True), 1.0, rtol=1e-6)
  assert iou(p54, False) < 0.9
  assert iou(p45, False) < iou(p45, True) < 0.999
  np.testing.assert_allclose(iou(p45, True), max(iou(p, False) for p in swept45), rtol=1e-6)


def test_corrected_iou_pairs_match_oracle():
  results = random_results(np.random.default_rng(1), 3)
  r = results[0]
  sym = np.array([True, False] * 5)[: len(r["gt_RTs"])]
  got = pairwise_iou(
    r["pred_RTs"], r["pred_scales"], r["gt_RTs"], r["gt_scales"], sym, corrected=True
  )
  for i in range(got.shape[0]):
    for j in range(got.shape[1]):
      want = np.float32(
        oracle_iou(
          r["pred_RTs"][i], r["gt_RTs"][j], r["pred_scales"][i], r["gt_scales"][j], sym[j], True
        )
      )
      assert got[i, j] == want


def test_the_symmetry_sweep_rotations_and_homogeneous_division_by_hand():
  """The y-rotations of the symmetric-IoU sweep (NOCS: 2 pi k / n about y) and the reference's
  transform_coordinates, which divides by w (tested with w = 2)."""
  from sphere_jax.eval import iou as iou_lib

  rots = iou_lib._y_rotations(4)  # 0, 90, 180, 270 degrees about y
  assert rots.shape == (4, 4, 4)
  quarter = np.array([[0.0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1]])
  np.testing.assert_allclose(rots[0], np.eye(4), atol=1e-12)
  np.testing.assert_allclose(rots[1], quarter, atol=1e-12)  # x -> -z, z -> x
  np.testing.assert_allclose(rots[2], quarter @ quarter, atol=1e-12)
  points = np.array([[1.0, 2.0], [0.0, -4.0], [3.0, 6.0]])  # (3, P)
  rt = np.diag([1.0, 1.0, 1.0, 2.0])
  np.testing.assert_allclose(iou_lib.transform_points(points, rt), points / 2)
