"""Tests of sphere_jax/eval/ground_truth.py: `evaluate.py --results DIR --gt ROOT` scores pickles
without ground truth (predict.py's) against the dataset's labels or the official gts pickles.

The oracle is the NOCS fixture (tests/nocs_fixture.py): its segmentation-results pickle holds the
ground truth block the test readers use, written from the same boxes as its label files.
"""

import json
import os
import pickle

import numpy as np
import pytest
from nocs_fixture import build_nocs_fixture

from sphere_jax.cli import evaluate
from sphere_jax.eval import ground_truth, results_io


@pytest.fixture(scope="module")
def root(tmp_path_factory):
  root = str(tmp_path_factory.mktemp("nocs_gt"))
  build_nocs_fixture(root)
  return root


def _official(root, name):
  with open(os.path.join(root, "segmentation_results", name), "rb") as f:
    return pickle.load(f)


def _by_class(block):
  order = np.argsort(block["gt_class_ids"])
  return {k: np.asarray(v)[order] for k, v in block.items() if k.startswith("gt_")}


def _predicted(image_path, gt=None):
  """predict.py's result pickle of an image: its predictions, empty gt_* arrays."""
  gt = gt or {}
  return {
    "image_path": image_path,
    "gt_class_ids": np.zeros(0, np.int32),
    "gt_bboxes": np.zeros((0, 4), np.int32),
    "gt_RTs": np.zeros((0, 4, 4), np.float32),
    "gt_scales": np.zeros((0, 3), np.float32),
    "gt_handle_visibility": np.zeros(0, np.int32),
    "pred_class_ids": np.asarray(gt.get("gt_class_ids", np.zeros(0)), np.int32),
    "pred_bboxes": np.asarray(gt.get("gt_bboxes", np.zeros((0, 4))), np.int32),
    "pred_scores": np.ones(len(gt.get("gt_class_ids", [])), np.float32),
    "pred_RTs": np.asarray(gt.get("gt_RTs", np.zeros((0, 4, 4))), np.float32),
    "pred_scales": np.asarray(gt.get("gt_scales", np.zeros((0, 3))), np.float32),
  }


def test_the_labels_give_the_ground_truth_the_test_reader_uses(root):
  want = _by_class(_official(root, "REAL275/results_test_scene_1_0000.pkl"))
  # The user's copy of the images, anywhere: found under --gt by split/scene/image.
  got = ground_truth.attach(_predicted("/home/me/shots/test/scene_1/0000"), root)
  got = _by_class(got)
  np.testing.assert_array_equal(got["gt_class_ids"], want["gt_class_ids"])
  np.testing.assert_array_equal(got["gt_bboxes"], want["gt_bboxes"])
  np.testing.assert_allclose(got["gt_RTs"], want["gt_RTs"], atol=1e-6)
  np.testing.assert_allclose(got["gt_scales"], want["gt_scales"], atol=1e-6)


def test_an_official_gts_pickle_without_every_key_is_merged_with_the_label(root, tmp_path):
  """REAL's gts lack gt_class_ids, gt_bboxes and gt_scales; CAMERA's name another image path.
  Their fields win where they exist, the label gives the rest, the image_path is not used."""
  label = ground_truth.nocs_ground_truth(root, "real/test/scene_1/0000")
  rts = label["gt_RTs"].copy()
  rts[:, :3, 3] += 0.01  # the official pose differs slightly: it must be the one used
  os.makedirs(os.path.join(root, "gts", "real_test"), exist_ok=True)
  with open(
    os.path.join(root, "gts", "real_test", "results_real_test_scene_1_0000.pkl"), "wb"
  ) as f:
    pickle.dump({"image_path": "data/shapenet_toi_330K/x", "gt_RTs": rts}, f, protocol=2)
  got = ground_truth.nocs_ground_truth(root, "real/test/scene_1/0000")
  np.testing.assert_allclose(got["gt_RTs"], rts, atol=1e-6)
  np.testing.assert_array_equal(got["gt_class_ids"], label["gt_class_ids"])
  with pytest.raises(ValueError, match=r"no ground truth \['gt_class_ids', 'gt_bboxes', "
                     r"'gt_RTs', 'gt_scales'\] for x/test/scene_9/0007 under .*looked for .*"
                     r"real/test/scene_9/0007_label\.pkl"):  # fmt: skip
    ground_truth.nocs_ground_truth(root, "x/test/scene_9/0007")


def test_evaluate_results_with_gt_scores_predict_pickles_against_the_labels(root, tmp_path):
  """End to end: predictions equal to the ground truth score 100 at IoU50 and 5deg2cm for the
  classes present; without --gt the same folder has no ground truth to score against."""
  folder = tmp_path / "pred"
  os.makedirs(folder)
  truth = ground_truth.nocs_ground_truth(root, "real/test/scene_1/0000")
  with open(folder / "results_0000.pkl", "wb") as f:
    pickle.dump(_predicted(os.path.join(root, "real/test/scene_1/0000"), truth), f)
  out = tmp_path / "report"
  with pytest.warns(UserWarning):  # no manifest.json: written by hand here; 4 classes absent
    assert evaluate.main(["--results", str(folder), "--gt", root, "--out", str(out)]) == 0
  metrics = json.load(open(out / "metrics.json"))["metrics"]
  names = {1: "bottle", 2: "bowl", 3: "camera", 4: "can", 5: "laptop", 6: "mug"}
  for cls in truth["gt_class_ids"]:
    assert metrics["IoU50"][names[int(cls)]] == 100.0
    assert metrics["5deg2cm"][names[int(cls)]] == 100.0
  results = results_io.load_results(str(folder))  # no --gt: its own (empty) ground truth
  assert results[0]["gt_class_ids"].size == 0


def test_housecat6d_ground_truth_comes_from_the_scene_label(tmp_path):
  from scipy.spatial.transform import Rotation

  rotation = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix().astype(np.float32)
  label = {
    "instance_ids": [2],
    "class_ids": [4],
    "bboxes": np.array([[10, 20, 50, 60]], np.int32),
    "rotations": rotation[None],
    "translations": np.array([[0.1, 0.0, 0.8]], np.float32),
    "gt_scales": np.array([[0.3, 0.4, 0.0 + 1.2]], np.float32),
  }
  os.makedirs(tmp_path / "test_scene1-5" / "test_scene2" / "labels")
  with open(tmp_path / "test_scene1-5" / "test_scene2" / "labels" / "000007_label.pkl", "wb") as f:
    pickle.dump(label, f)
  got = ground_truth.housecat6d_ground_truth(str(tmp_path), "/x/test_scene2/rgb/000007.png")
  scale = np.linalg.norm([0.3, 0.4, 1.2])  # 1.3: the RT block is scale R, the scales dims / 1.3
  np.testing.assert_allclose(got["gt_RTs"][0, :3, :3], scale * rotation, atol=1e-6)
  np.testing.assert_allclose(got["gt_scales"][0], np.array([0.3, 0.4, 1.2]) / scale, atol=1e-6)
  np.testing.assert_array_equal(got["gt_class_ids"], [4])
