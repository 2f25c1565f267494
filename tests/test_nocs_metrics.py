"""Tests for sphere_jax.eval.nocs_metrics: each protocol rule end to end, and the loop oracle.

The oracle (tests/nocs_oracle.py) transcribes the reference NOCS / VI-Net evaluation in plain
Python loops; `compute_metrics` must agree with it exactly.
"""

import numpy as np
import pytest
from nocs_oracle import (
  CLASSES,
  NOCS,
  SMALL,
  make_result,
  oracle_iou,
  oracle_metrics,
  random_results,
  rot,
  rt,
)

from sphere_jax.eval import nocs_metrics as nm

pytestmark = pytest.mark.filterwarnings("ignore:classes .* have no GT instance")


def _single_pair_metrics(name, pred_rt, gt_rt, visibility=1, **kw):
  cid = CLASSES.index(name) + 1
  res = make_result([(cid, gt_rt, (1, 1, 1))], [(cid, pred_rt, (1, 1, 1), 0.9)], [visibility])
  return nm.compute_metrics([res], CLASSES, NOCS.symmetric_names, **SMALL, **kw)


@pytest.mark.parametrize(
  "name, visibility, matched",
  [("bottle", 1, True), ("mug", 0, True), ("mug", 1, False), ("camera", 1, False)],
)
def test_y_rotated_prediction_pose_per_class(name, visibility, matched):
  # Rotated 30 degrees about its own y axis: 0 error for bottle and handle-less mug only.
  gt = rt(t=(0.0, 0.0, 1.0), scale=0.2)
  pred = rt(rot("y", 30), t=(0.0, 0.0, 1.0), scale=0.2)
  m = _single_pair_metrics(name, pred, gt, visibility)
  c = CLASSES.index(name)
  assert m.num_pose_gt[c] == 1  # the pair is IoU-matched in every case
  assert m.pose_ap_at(5, 5)[c] == (1.0 if matched else 0.0)
  assert m.pose_ap_at(360, 5)[c] == 1.0  # translation alone always matches


def test_handle_visibility_controls_mug_sweep_end_to_end():
  gt = rt(t=(0.02, 0.0, 0.8), scale=0.2)
  pred = rt(rot("y", 54), t=(0.02, 0.0, 0.8), scale=0.2)
  hidden = _single_pair_metrics("mug", pred, gt, visibility=0)
  shown = _single_pair_metrics("mug", pred, gt, visibility=1)
  k = CLASSES.index("mug")
  assert hidden.iou_ap_at(0.75)[k] == 1.0
  assert shown.iou_ap_at(0.75)[k] == 0.0
  # handle_mug=False (the HouseCat6D protocol) ignores the flag.
  assert _single_pair_metrics("mug", pred, gt, 0, handle_mug=False).iou_ap_at(0.75)[k] == 0.0


def test_score_order_changes_ap_end_to_end():
  # Two cans; predictions are copies of the GT boxes with controlled overlaps via sizes.
  cid = CLASSES.index("can") + 1
  g0, g1 = rt(t=(0, 0, 1.0), scale=0.1), rt(t=(0.5, 0, 1.0), scale=0.1)
  gts = [(cid, g0, (1, 1, 1)), (cid, g1, (1, 1, 1))]
  exact, fp = (cid, g0, (1, 1, 1)), (cid, rt(t=(3, 3, 3), scale=0.1), (1, 1, 1))
  good_first = nm.compute_metrics(
    [make_result(gts, [exact + (0.9,), fp + (0.1,)])], CLASSES, **SMALL
  )
  fp_first = nm.compute_metrics([make_result(gts, [exact + (0.1,), fp + (0.9,)])], CLASSES, **SMALL)
  k = CLASSES.index("can")
  assert good_first.iou_ap_at(0.5)[k] == 0.5  # TP at rank 1: recall 0.5 at precision 1
  assert fp_first.iou_ap_at(0.5)[k] == 0.25  # TP at rank 2: recall 0.5 at precision 0.5


def test_translation_exactly_at_threshold_end_to_end():
  cid = CLASSES.index("camera") + 1
  gt, pred = rt(t=(0.0, 0.0, 1.0), scale=0.2), rt(t=(0.05, 0.0, 1.0), scale=0.2)
  assert np.linalg.norm(pred[:3, 3] - gt[:3, 3]) * 100 == 5.0  # precondition: exactly 5 cm
  m = nm.compute_metrics(
    [make_result([(cid, gt, (1, 1, 1))], [(cid, pred, (1, 1, 1), 1.0)])], CLASSES, **SMALL
  )
  k = CLASSES.index("camera")
  assert m.pose_ap_at(10, 5)[k] == 1.0 and m.pose_ap_at(10, 2)[k] == 0.0


def test_pose_is_gated_on_iou_matches():
  # Perfect rotation, 1 cm off, but a tiny box near the origin: IoU 0, so no pose match.
  cid = CLASSES.index("laptop") + 1
  gt, pred = rt(t=(0.05, 0, 0)), rt(t=(0.06, 0, 0), scale=0.01)
  res = make_result([(cid, gt, (1, 1, 1))], [(cid, pred, (1, 1, 1), 1.0)])
  assert oracle_iou(pred, gt, np.ones(3), np.ones(3), False) < 0.1
  k = CLASSES.index("laptop")
  gated = nm.compute_metrics([res], CLASSES, **SMALL)
  ungated = nm.compute_metrics([res], CLASSES, **SMALL, use_matches_for_pose=False)
  assert gated.num_pose_gt[k] == 0 and gated.pose_ap_at(5, 2)[k] == 0.0
  assert ungated.num_pose_gt[k] == 1 and ungated.pose_ap_at(5, 2)[k] == 1.0


def test_matches_loop_oracle_on_random_scenes():
  results = random_results(np.random.default_rng(0), 25)
  iou_thr = (0.05, 0.1, 0.25, 0.5, 0.75)
  m = nm.compute_metrics(
    results,
    CLASSES,
    NOCS.symmetric_names,
    iou_thresholds=iou_thr,
    degree_thresholds=(5, 10, 20),
    shift_thresholds=(1, 2, 5),
  )
  iou_ap, pose_ap = oracle_metrics(results, iou_thr, (5, 10, 20), (1, 2, 5))
  np.testing.assert_array_equal(m.iou_ap, iou_ap)
  np.testing.assert_array_equal(m.pose_ap, pose_ap)
  assert 0 < m.class_mean(m.iou_ap)[2] < 1 and 0 < m.pose_ap[:, 1, 1].mean() < 1  # non-trivial


def test_empty_and_identity_predictions():
  # An image with GT but no prediction, and one with an identity-RT, unit-scale fallback.
  cid = CLASSES.index("bowl") + 1
  gt = [(cid, rt(t=(0, 0, 1.0), scale=0.2), (1, 1, 1))]
  # VI-Net's no-pose marker [[I, 0], [0, 0, 0, 0]] (w = 0) is an unmatched prediction.
  unposed = np.eye(4)
  unposed[3, 3] = 0.0
  exact = (cid, gt[0][1], (1, 1, 1))
  results = [
    make_result(gt, []),
    make_result(gt, [(cid, np.eye(4), (1, 1, 1), 0.1)]),
    make_result(gt, [exact + (0.5,), (cid, unposed, (1, 1, 1), 0.9)]),
    make_result([], []),
  ]
  for pose_gate in (True, False):
    m = nm.compute_metrics(
      results, CLASSES, NOCS.symmetric_names, **SMALL, use_matches_for_pose=pose_gate
    )
    k = CLASSES.index("bowl")
    assert m.num_gt[k] == 3 and m.num_pred[k] == 3 and m.num_images == 4
    # Ranked: unposed (FP), exact (TP), identity (FP): recall 1/3 at precision 1/2.
    assert m.iou_ap_at(0.25)[k] == pytest.approx(1 / 6)
    assert m.pose_ap_at(5, 2)[k] == (1.0 if pose_gate else pytest.approx(1 / 6))
