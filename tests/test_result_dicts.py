"""Tests for sphere_jax.eval.result_dicts: checks name the result; VI-Net no-pose RTs are marked."""

import numpy as np
import pytest
from nocs_oracle import CLASSES, make_result, rt

from sphere_jax.eval import nocs_metrics as nm
from sphere_jax.eval.result_dicts import validate_result


def test_bad_input_errors():
  good = make_result([(1, rt(), (1, 1, 1))], [(1, rt(), (1, 1, 1), 1.0)])
  bad = dict(good, pred_RTs=np.zeros((1, 4, 4)))
  with pytest.raises(ValueError, match=r"results\[0\].*bottom rows"):
    nm.compute_metrics([bad], CLASSES)
  with pytest.raises(ValueError, match="not in 0..6"):
    nm.compute_metrics([dict(good, gt_class_ids=np.array([7]))], CLASSES)
  # In memory, 0 (NOCS's background id) is a valid id: 0..C, both ends included.
  assert validate_result(dict(good, gt_class_ids=np.array([0])), "r", 6).gt_class_ids[0] == 0


def test_validate_result_marks_vinet_no_pose_rts_and_converts():
  unposed = np.eye(4)
  unposed[3, 3] = 0.0  # VI-Net's [[I, 0], [0, 0, 0, 0]] for "no valid instance"
  res = make_result(
    [(2, rt(scale=0.5), (1, 2, 3))], [(2, unposed, (1, 1, 1), 0.3), (2, rt(), (1, 1, 1), 0.9)]
  )
  r = validate_result(res, "here.pkl", num_classes=6)
  assert r.pred_posed.tolist() == [False, True]
  np.testing.assert_array_equal(r.pred_rts[0], np.eye(4))  # w = 0 never reaches a division
  assert res["pred_RTs"][0, 3, 3] == 0.0  # the caller's dict is left as it was
  assert r.gt_class_ids.dtype == np.int64 and r.gt_rts.dtype == r.pred_scales.dtype == np.float64
  np.testing.assert_array_equal(r.gt_handle_visibility, [1])
  singular = dict(res, gt_RTs=np.zeros((1, 4, 4)) + np.diag([0.0, 0, 0, 1]))
  with pytest.raises(ValueError, match=r"here\.pkl: a gt_RT has a singular 3x3 block"):
    validate_result(singular, "here.pkl", num_classes=6)
