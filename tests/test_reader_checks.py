"""Tests of the label and result checks (sphere_jax/data/formats/labels.py) through the readers
that use them: NOCS and HouseCat6D labels, HouseCat6D intrinsics, `--results` folders.

Each bad file is a fault that used to read silently (or failed without naming the file).
"""

import pickle

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sphere_jax.data.formats import housecat6d, labels, nocs
from sphere_jax.eval import results_io


def _label(n: int = 3) -> dict:
  """A valid NOCS label dict of n instances (DPDN's keys and dtypes)."""
  rotations = Rotation.random(n, random_state=0).as_matrix().astype(np.float32)
  return {
    "class_ids": [1 + i % 6 for i in range(n)],
    "bboxes": np.array(
      [[200 - 30 * i, 20 * i, 240 - 20 * i, 60 + 25 * i] for i in range(n)], np.int32
    ),
    "scales": np.linspace(0.2, 0.4, n).astype(np.float32),
    "sizes": np.tile(np.float32([0.5, 0.6, 0.7]), (n, 1)),
    "rotations": rotations,
    "translations": np.tile(np.float32([0.0, 0.1, 1.0]), (n, 1)),
    "instance_ids": list(range(1, n + 1)),
    "model_list": [f"m{i}" for i in range(n)],
  }


def _write(path, obj) -> str:
  with open(path, "wb") as f:
    pickle.dump(obj, f)
  return str(path)


def test_a_valid_label_reads_back(tmp_path):
  raw = _label(4)
  label = nocs.read_label(_write(tmp_path / "ok_label.pkl", raw))
  np.testing.assert_array_equal(label.bboxes, raw["bboxes"])
  np.testing.assert_array_equal(label.rotations, raw["rotations"])
  assert label.handle_visibility.all() and label.model_list == raw["model_list"]


@pytest.mark.parametrize(
  "key, value, message",
  [
    ("scales", np.float32([0.2, 0.3]), r"field 'scales' has shape \(2,\), expected \(3,\)"),
    ("class_ids", [1, 2], r"field 'class_ids' has shape \(2,\), expected \(3,\)"),
    ("sizes", np.ones((3, 2), np.float32), r"field 'sizes' has shape \(3, 2\), expected \(3, 3\)"),
    # (4, n) boxes for n = 3: the reshape to (3, 4) used to succeed, silently scrambled.
    ("bboxes", _label(3)["bboxes"].T, r"field 'bboxes' has shape \(4, 3\), expected \(3, 4\)"),
    ("scales", np.array(["a", "b", "c"]), r"field 'scales' is not numeric"),
    ("model_list", ["a", "b"], r"field 'model_list' has 2 entries, expected 3"),
    # Non-numeric fields are typed too: names are strings, not arrays or dicts.
    ("model_list", ["a", np.zeros(3), "c"], r"field 'model_list' entry 1 is a ndarray"),
    ("model_list", {"a": 1}, r"field 'model_list' is a dict, expected a list of names"),
  ],
)
def test_label_fields_of_the_wrong_shape_name_file_and_field(tmp_path, key, value, message):
  raw = {**_label(3), key: value}
  with pytest.raises(ValueError, match=rf"bad_label\.pkl: {message}"):
    nocs.read_label(_write(tmp_path / "bad_label.pkl", raw))


def test_transposed_boxes_and_poses_are_refused(tmp_path):
  # n = 4: a transposed (4, 4) box array has the right shape; its rows are not ordered boxes
  # (row 0 holds the four y1: 200, 170, 140, 110, so y2 = 140 < y1 = 200).
  raw = _label(4)
  raw["bboxes"] = raw["bboxes"].T.copy()
  with pytest.raises(ValueError, match=r"t_label\.pkl: bboxes of instance 0 is \[200, 170, 140,"):
    nocs.read_label(_write(tmp_path / "t_label.pkl", raw))
  raw = _label(4)
  raw["rotations"][2] *= 0.5  # s R stored where R belongs: not orthonormal
  with pytest.raises(ValueError, match=r"r_label\.pkl: rotations of instance 2 is not a rotation"):
    nocs.read_label(_write(tmp_path / "r_label.pkl", raw))
  raw["rotations"][2] = -raw["rotations"][2] / 0.5  # a reflection (det -1)
  with pytest.raises(ValueError, match=r"rotations of instance 2 is not a rotation.*det -1"):
    nocs.read_label(_write(tmp_path / "r_label.pkl", raw))


@pytest.mark.parametrize(
  "key, index, bad",
  [
    ("rotations", (1, 0, 2), np.nan),
    ("translations", (2, 1), np.inf),
    ("scales", (0,), np.nan),
    ("sizes", (1, 2), -np.inf),
  ],
)
def test_non_finite_labels_are_refused_naming_file_and_instance(tmp_path, key, index, bad):
  raw = _label(3)
  raw[key] = np.array(raw[key], np.float32)
  raw[key][index] = bad
  with pytest.raises(ValueError, match=rf"nan_label\.pkl: non-finite {key} of instance {index[0]}"):
    nocs.read_label(_write(tmp_path / "nan_label.pkl", raw))


def _housecat_label(n: int = 2) -> dict:
  raw = _label(n)
  return {
    "instance_ids": raw["instance_ids"],
    "class_ids": raw["class_ids"],
    "bboxes": raw["bboxes"],
    "rotations": raw["rotations"],
    "translations": raw["translations"],
    "gt_scales": np.float32([[0.1, 0.2, 0.3]] * n),
  }


def test_housecat6d_label_checks(tmp_path):
  label = housecat6d.read_label(_write(tmp_path / "000000_label.pkl", _housecat_label()))
  np.testing.assert_allclose(label.scales[:, None] * label.sizes, [[0.1, 0.2, 0.3]] * 2, 1e-6)
  raw = _housecat_label()
  raw["gt_scales"][1, 0] = np.nan
  with pytest.raises(ValueError, match=r"000001_label\.pkl: non-finite gt_scales of instance 1"):
    housecat6d.read_label(_write(tmp_path / "000001_label.pkl", raw))
  raw = {**_housecat_label(), "translations": np.float32([[0, 0, 1]] * 3)}
  with pytest.raises(ValueError, match=r"000002_label\.pkl: field 'translations' has shape"):
    housecat6d.read_label(_write(tmp_path / "000002_label.pkl", raw))
  raw = _housecat_label()
  raw["rotations"][0] = raw["rotations"][0] @ np.diag([1, 1, 1.5]).astype(np.float32)
  with pytest.raises(ValueError, match=r"000003_label\.pkl: rotations of instance 0 is not"):
    housecat6d.read_label(_write(tmp_path / "000003_label.pkl", raw))


@pytest.mark.parametrize("k", [np.zeros((3, 3)), np.full((3, 3), np.nan), -np.eye(3)])
def test_housecat6d_intrinsics_of_zeros_nan_or_negative_focal_are_refused(tmp_path, k):
  path = tmp_path / "intrinsics.txt"
  np.savetxt(path, k)
  with pytest.raises(ValueError, match=r"intrinsics\.txt: intrinsics .* must be finite"):
    housecat6d.read_intrinsics(str(path))
  np.savetxt(path, [[600.0, 0, 320], [0, 601.0, 240], [0, 0, 1]])
  np.testing.assert_array_equal(housecat6d.read_intrinsics(str(path)), [600, 601, 320, 240])


def _result(n: int = 2) -> dict:
  rts = np.tile(np.eye(4), (n, 1, 1))
  rts[:, :3, :3] = 0.3 * Rotation.random(n, random_state=1).as_matrix()
  rts[:, :3, 3] = [0.1, -0.1, 1.0]
  return {
    "gt_class_ids": np.arange(1, n + 1),
    "gt_RTs": rts,
    "gt_scales": np.full((n, 3), 0.5),
    "gt_handle_visibility": np.ones(n, np.int64),
    "pred_class_ids": np.arange(1, n + 1),
    "pred_scores": np.linspace(0.9, 0.5, n),
    "pred_RTs": rts.copy(),
    "pred_scales": np.full((n, 3), 0.5),
  }


@pytest.mark.parametrize(
  "change, message",
  [
    (lambda r: r.update(pred_class_ids=np.array([0, 1])), r"pred_class_ids holds 0 at index 0"),
    (lambda r: r.update(gt_class_ids=np.array([2, 0])), r"gt_class_ids holds 0 at index 1"),
    (lambda r: r.update(pred_scores=np.array(["0.9", "0.5"])), r"pred_scores must be numbers"),
    (lambda r: r.update(gt_RTs=np.swapaxes(r["gt_RTs"], 1, 2)), r"gt_RTs of instance 0 has bottom"),
    (lambda r: r["pred_RTs"][1, :3, 0].__imul__(1.5), r"pred_RTs \(3x3 block.* instance 1"),
    (lambda r: r.update(image_path=[1, 2]), r"field 'image_path' is a list, expected a path"),
    (lambda r: r.update(gt_scales=np.array([["a"] * 3] * 2)), r"gt_scales must be numbers"),
    (lambda r: r.update(pred_bboxes=np.array([["a"] * 4] * 2)), r"pred_bboxes must be numbers"),
    (lambda r: r.update(pred_RTs=np.full((2, 4, 4), "a")), r"pred_RTs must be numbers"),
  ],
)
def test_results_files_with_shifted_ids_string_scores_or_bad_poses_name_file_and_field(
  tmp_path, change, message
):
  result = _result()
  assert results_io.load_results(str(_folder(tmp_path / "ok", result)))  # valid as built
  change(result)
  with pytest.raises(ValueError, match=rf"results_0\.pkl: {message}"):
    results_io.load_results(str(_folder(tmp_path / "bad", result)))


def test_vinet_no_pose_placeholder_still_loads(tmp_path):
  result = _result()
  result["pred_RTs"][1] = np.eye(4)
  result["pred_RTs"][1, 3, 3] = 0.0  # VI-Net's [[I, 0], [0, 0, 0, 0]] for "no pose"
  (loaded,) = results_io.load_results(str(_folder(tmp_path / "r", result)))
  assert loaded["pred_RTs"][1, 3, 3] == 0.0


def _folder(path, result):
  path.mkdir()
  _write(path / "results_0.pkl", result)
  return path


def test_check_poses_accepts_similarities_and_names_the_instance():
  good = _result(3)["gt_RTs"]
  labels.check_poses("f.pkl", "gt_RTs", good)
  bad = good.copy()
  bad[2, :3, :3] = np.diag([0.1, 0.2, 0.3])  # a non-uniform scale: no s R
  with pytest.raises(ValueError, match=r"f\.pkl: gt_RTs .*instance 2 is not a rotation"):
    labels.check_poses("f.pkl", "gt_RTs", bad)
