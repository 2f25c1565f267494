"""Tests for sphere_jax.eval.matching: pose errors, greedy IoU and degree/cm matching, by hand."""

import numpy as np
from nocs_oracle import rot, rt

from sphere_jax.eval.matching import greedy_iou_match, greedy_pose_match, pairwise_pose_errors


def test_rotation_error_symmetry_rules():
  gt = rt(rot("x", 20), t=(0.1, 0.0, 1.0), scale=0.3)
  about_y = rt(rot("x", 20) @ rot("y", 30), t=(0.1, 0.0, 1.0), scale=0.7)  # same y axis
  tilted = rt(rot("x", 20) @ rot("x", 10), t=(0.1, 0.03, 1.0), scale=0.3)
  err = pairwise_pose_errors(np.stack([about_y, tilted]), gt[None], np.array([True]))
  np.testing.assert_allclose(err[:, 0, 0], [0.0, 10.0], atol=1e-6)  # bottle-like: y axis only
  np.testing.assert_allclose(err[:, 0, 1], [0.0, 3.0], atol=1e-9)  # cm
  err = pairwise_pose_errors(np.stack([about_y, tilted]), gt[None], np.array([False]))
  np.testing.assert_allclose(err[:, 0, 0], [30.0, 10.0], atol=1e-6)  # full rotation, scale-free


def test_greedy_iou_match_score_order_and_strict_threshold():
  # Rows in score order. A (first) takes GT0; B then finds GT0 taken and GT1 = 0.2 < 0.5: stops.
  iou = np.array([[0.8, 0.6], [0.7, 0.2]], dtype=np.float32)
  pred, gt = greedy_iou_match(iou, [0.5])
  assert pred.tolist() == [[0, -1]] and gt.tolist() == [[0, -1]]
  # Scores swapped: B first takes GT0, A falls back to GT1 (0.6 > 0.5): both match.
  pred, _ = greedy_iou_match(iou[::-1], [0.5])
  assert pred.tolist() == [[0, 1]]
  # Strict: exactly 0.5 does not match at 0.5, matches at 0.49; nothing below stops the walk.
  pred, _ = greedy_iou_match(np.array([[0.5, 0.5]], np.float32), [0.5, 0.49])
  assert pred.tolist() == [[-1], [1]]


def test_greedy_pose_match_inclusive_thresholds_and_order():
  # Exactly 5 degrees / 5 cm count at (5, 5); GTs visited by ascending deg + cm.
  errors = np.array([[[5.0, 5.0], [1.0, 1.0]], [[5.0, 4.0], [9.0, 9.0]]])
  pred, gt = greedy_pose_match(errors, [5.0, 4.99], [5.0])
  assert pred[0, 0].tolist() == [1, 0]  # pred 0 takes its closest GT 1, pred 1 takes GT 0
  assert pred[1, 0].tolist() == [1, -1]  # 4.99 degrees: 5.0 no longer counts
  assert gt[0, 0].tolist() == [1, 0]


def test_greedy_pose_match_takes_a_gt_once_even_from_prediction_0():
  """Prediction 0 takes the only GT; prediction 1, as close, finds it taken (-1 marks a free
  GT; the first prediction's index 0 must not read as free). 17 tied errors: the lower GT
  index wins a tie, whatever the sort (a stable one: NumPy's quicksort is not, past 16)."""
  pred, gt = greedy_pose_match(np.array([[[1.0, 1.0]], [[1.0, 1.0]]]), [5.0], [5.0])
  assert pred[0, 0].tolist() == [0, -1] and gt[0, 0].tolist() == [0]
  tied = np.tile([[[3.0, 2.0]]], (2, 20, 1))
  tied[:, :3] = [4.0, 2.0]  # the first 3 GTs are worse; the 17 after them tie
  pred, gt = greedy_pose_match(tied, [5.0], [5.0])
  assert pred[0, 0].tolist() == [3, 4]  # in index order: GT 3, then the next free, GT 4
