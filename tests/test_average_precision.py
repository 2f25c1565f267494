"""Tests for sphere_jax.eval.average_precision: VOC AP by hand and against the loop oracle."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from nocs_oracle import oracle_ap

from sphere_jax.eval.average_precision import average_precision, pose_grid


def test_average_precision_hand_computed():
  # Ranked TP/FP: T F T T F, 4 GT. Monotone precision at recall .25, .5, .75: 1, .75, .75.
  scores = np.array([0.1, 0.9, 0.5, 0.8, 0.7])  # ranks: 1->0.9, 2->0.8, 3->0.7, 4->0.5, 5->0.1
  matched = np.array([False, True, True, False, True])  # by rank: T F T T F
  ap = average_precision(matched, scores, 4)
  np.testing.assert_allclose(ap, 0.25 * 1 + 0.25 * 0.75 + 0.25 * 0.75, rtol=1e-12)
  assert average_precision(np.zeros((3, 0), bool), np.zeros(0), 0).tolist() == [0, 0, 0]


@settings(max_examples=60, deadline=None)
@given(
  st.lists(st.tuples(st.booleans(), st.integers(0, 5)), min_size=1, max_size=12),
  st.integers(1, 15),
)
def test_average_precision_matches_loop_oracle(ranked, num_gt):
  # Few distinct scores, so ties occur: both sides break them by reverse input order.
  matched = np.array([m for m, _ in ranked])
  scores = np.array([s / 5 for _, s in ranked])
  num_gt = max(num_gt, int(matched.sum()))  # recall <= 1, as any real matching gives
  want = oracle_ap(matched, scores, num_gt)
  assert average_precision(matched, scores, num_gt) == want
  # Leading axes are independent rows: a stack of (matched, ~matched) gives both APs.
  both = average_precision(np.stack([matched, ~matched]), scores, max(num_gt, len(ranked)))
  assert both.shape == (2,)
  assert both[1] == oracle_ap(~matched, scores, max(num_gt, len(ranked)))


def test_pose_grid_appends_the_sentinels():
  deg, cm = pose_grid((5, 10), (2,))
  assert deg.tolist() == [5.0, 10.0, 360.0] and cm.tolist() == [2.0, 100.0]
  assert deg.dtype == cm.dtype == np.float64
