"""Tests for sphere_jax.eval.metrics_table: the unweighted class mean, named metrics and JSON."""

import numpy as np
import pytest
from nocs_oracle import CLASSES, NOCS, SMALL, make_result, random_results, rt

from sphere_jax.eval import nocs_metrics as nm
from sphere_jax.eval.metrics_table import to_json

pytestmark = pytest.mark.filterwarnings("ignore:classes .* have no GT instance")


def test_class_mean_is_unweighted():
  bottle, bowl = CLASSES.index("bottle") + 1, CLASSES.index("bowl") + 1
  g = [rt(t=(x, 0, 1.0), scale=0.1) for x in (0.0, 0.5, 1.0)]
  gts = [(bottle, g[0], (1, 1, 1)), (bowl, g[1], (1, 1, 1)), (bowl, g[2], (1, 1, 1))]
  preds = [(bottle, g[0], (1, 1, 1), 0.9), (bowl, g[1], (1, 1, 1), 0.8)]
  with pytest.warns(UserWarning, match="no GT instance"):
    m = nm.compute_metrics([make_result(gts, preds)], CLASSES, **SMALL)
  ap = m.iou_ap_at(0.5)
  assert ap[0] == 1.0 and ap[1] == 0.5 and np.isnan(ap[2])  # camera: no GT -> NaN
  assert ap[-1] == 0.75  # (1 + 0.5) / 2, not 2 / 3 weighted by instances
  assert to_json(m)["metrics"]["IoU50"]["camera"] is None


def test_to_json_layout():
  results = random_results(np.random.default_rng(2), 4)
  m = nm.compute_metrics(results, CLASSES, NOCS.symmetric_names, **SMALL)
  assert m.num_images == 4
  js = to_json(m)
  for key in (
    "IoU25",
    "IoU50",
    "IoU75",
    "5deg2cm",
    "5deg5cm",
    "10deg2cm",
    "10deg5cm",
    "IoU50_corrected",
    "10cm",
  ):
    assert set(js["metrics"][key]) == set(CLASSES) | {"mean"}
  assert js["curves"]["rotation"]["thresholds"] == [5.0, 10.0]
  assert js["metrics"]["IoU50"]["mean"] == pytest.approx(100 * m.iou_ap_at(0.5)[-1])
