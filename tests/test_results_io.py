"""Tests for sphere_jax.eval.results_io: reading result pickles and scoring a folder of them."""

import math
import pickle

import numpy as np
import pytest

from sphere_jax import config
from sphere_jax.eval import results_io

pytestmark = pytest.mark.filterwarnings("ignore:classes .* have no GT instance")

SMALL = dict(iou_thresholds=(0.25, 0.5), degree_thresholds=(5,), shift_thresholds=(2,))


def _rt(t):
  rt = np.eye(4)
  rt[:3, 3] = t
  return rt


def _result(class_id, t, pred_t=None):
  """One GT of `class_id` at translation t, one prediction at pred_t (default: exact)."""
  pred_t = t if pred_t is None else pred_t
  return {
    "gt_class_ids": np.array([class_id]),
    "gt_RTs": _rt(t)[None],
    "gt_scales": np.full((1, 3), 0.2),
    "gt_handle_visibility": np.ones(1, dtype=np.int64),
    "pred_class_ids": np.array([class_id]),
    "pred_scores": np.array([0.9]),
    "pred_RTs": _rt(pred_t)[None],
    "pred_scales": np.full((1, 3), 0.2),
  }


def _dump(path, obj):
  path.parent.mkdir(parents=True, exist_ok=True)
  with open(path, "wb") as f:
    pickle.dump(obj, f)


def test_load_results_order_sources_and_visibility(tmp_path):
  a, b, c = _result(1, (0, 0, 1.0)), _result(2, (0, 0, 1.1)), _result(3, (0, 0, 1.2))
  del b["gt_handle_visibility"]
  _dump(tmp_path / "scene_1" / "x.pkl", a)
  _dump(tmp_path / "scene_0" / "y.pkl", [b, c])  # a list: sorted by path, so it comes first
  with pytest.warns(UserWarning, match="1 results .* lack gt_handle_visibility"):
    loaded = results_io.load_results(str(tmp_path))
  assert [r["gt_class_ids"].tolist() for r in loaded] == [[2], [3], [1]]
  assert [r["result_path"] for r in loaded] == [
    str(tmp_path / "scene_0" / "y.pkl") + "[0]",
    str(tmp_path / "scene_0" / "y.pkl") + "[1]",
    str(tmp_path / "scene_1" / "x.pkl"),
  ]
  np.testing.assert_array_equal(loaded[0]["gt_handle_visibility"], [1])
  np.testing.assert_array_equal(loaded[2]["pred_RTs"], a["pred_RTs"])


def test_load_results_reads_python2_pickles(tmp_path):
  # A protocol-2 pickle with a Python 2 `str` key holding byte 0xff (SHORT_BINSTRING), which the
  # default ASCII decoding rejects; latin1 must read it, keeping the other entries intact.
  good = _result(1, (0, 0, 1.0))
  data = pickle.dumps(good, protocol=2)
  mark = data.index(b"(")  # EMPTY_DICT, BINPUT, then MARK ... SETITEMS holds the items
  data = data[: mark + 1] + b"U\x01\xffK\x07" + data[mark + 1 :]
  with pytest.raises(UnicodeDecodeError):
    pickle.loads(data)
  (tmp_path / "py2.pkl").write_bytes(data)
  (loaded,) = results_io.load_results(str(tmp_path))
  assert loaded["\xff"] == 7
  np.testing.assert_array_equal(loaded["gt_RTs"], good["gt_RTs"])


def test_load_results_errors(tmp_path):
  with pytest.raises(FileNotFoundError, match="no \\*.pkl result files"):
    results_io.load_results(str(tmp_path))
  good = _result(1, (0, 0, 1.0))
  path = tmp_path / "a" / "results_0.pkl"
  _dump(path, {k: v for k, v in good.items() if k != "pred_scores"})
  with pytest.raises(ValueError, match=r"results_0\.pkl.*pred_scores"):
    results_io.load_results(str(tmp_path))
  _dump(path, [good, "oops"])
  with pytest.raises(ValueError, match=r"results_0\.pkl\[1\]: holds str"):
    results_io.load_results(str(tmp_path))
  path.write_bytes(b"not a pickle")
  with pytest.raises(ValueError, match=r"results_0\.pkl: cannot unpickle"):
    results_io.load_results(str(tmp_path))


def test_evaluate_folder_applies_the_protocol(tmp_path):
  # bottle (id 1): exact, a true positive. bowl (id 2): 3 cm off, an IoU match but no 2 cm pose.
  _dump(tmp_path / "0.pkl", _result(1, (0, 0, 1.0)))
  _dump(tmp_path / "1.pkl", _result(2, (0, 0, 1.0), pred_t=(0, 0, 1.03)))
  m = results_io.evaluate_folder(str(tmp_path), **SMALL)
  assert m.class_names == config.NOCS_CATEGORIES and m.num_images == 2
  assert m.settings["handle_mug"] is True
  assert m.settings["symmetric_names"] == list(config.NOCS_SYMMETRIC)
  ap = m.pose_ap_at(5, 2)
  assert ap[0] == 1.0 and ap[1] == 0.0 and all(math.isnan(v) for v in ap[2:-1])
  assert ap[-1] == 0.5  # unweighted mean over the two classes with GT
  m = results_io.evaluate_folder(str(tmp_path), "housecat6d", handle_mug=True, **SMALL)
  assert m.class_names == config.HOUSECAT6D_CATEGORIES and m.settings["handle_mug"] is True
  assert m.settings["symmetric_names"] == list(config.HOUSECAT6D_SYMMETRIC)
  with pytest.raises(ValueError, match="dataset 'real275' not in"):
    results_io.evaluate_folder(str(tmp_path), "real275")
