"""Tests of the label preparation command: it must rebuild the labels a fixture encodes."""

import os

import cv2
import numpy as np
import pytest
from test_nocs_format import GENERATOR_MISSING, build_nocs_fixture, run_synthetic_generator

from sphere_jax.data import prepare
from sphere_jax.data.formats import nocs


def _rotation_error_degrees(r1, r2):
  cos = (np.trace(r1.T @ r2) - 1) / 2
  return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def _random_similarity(rng):
  rotation = cv2.Rodrigues(rng.normal(size=3))[0]
  return rng.uniform(0.1, 0.3), rotation, rng.normal(size=3)


def test_umeyama_recovers_a_known_similarity():
  rng = np.random.default_rng(1)
  src = rng.uniform(-0.5, 0.5, (50, 3))
  s, r, t = _random_similarity(rng)
  scale, rotation, translation = prepare.umeyama(src, s * src @ r.T + t)
  np.testing.assert_allclose([scale], [s], rtol=1e-10)
  np.testing.assert_allclose(rotation, r, atol=1e-10)
  np.testing.assert_allclose(translation, t, atol=1e-10)
  # A mirrored target still yields a proper rotation (the reflection guard).
  _, rotation, _ = prepare.umeyama(src, src * np.array([1, 1, -1]))
  np.testing.assert_allclose(np.linalg.det(rotation), 1.0)


def test_ransac_umeyama_ignores_outliers():
  rng = np.random.default_rng(2)
  src = rng.uniform(-0.5, 0.5, (400, 3))
  s, r, t = _random_similarity(rng)
  dst = s * src @ r.T + t
  dst[:120] += rng.normal(scale=0.2, size=(120, 3))  # 30% gross outliers
  scale, rotation, translation, ratio = prepare.ransac_umeyama(src, dst, rng)
  assert 0.69 <= ratio <= 0.72
  np.testing.assert_allclose(scale, s, rtol=1e-6)
  np.testing.assert_allclose(rotation, r, atol=1e-6)
  np.testing.assert_allclose(translation, t, atol=1e-6)
  with pytest.raises(ValueError, match="inliers"):
    prepare.ransac_umeyama(src, rng.normal(size=(400, 3)), rng)


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
  """The fixture with labels and train lists deleted, then rebuilt by the command."""
  root = str(tmp_path_factory.mktemp("prepare"))
  truth = build_nocs_fixture(root)
  for (source, entry), gt in truth.items():
    if gt["label"] is not None:
      os.remove(os.path.join(root, source, entry + "_label.pkl"))
  os.remove(os.path.join(root, "camera/train_list.txt"))
  os.remove(os.path.join(root, "real/train_list.txt"))
  os.remove(os.path.join(root, "real/train_list_all.txt"))  # regenerated from the folders
  summaries = [prepare.prepare_split(root, name, progress=False) for name in prepare.DEFAULT_SPLITS]
  return root, truth, summaries


def test_rebuilt_labels_match_the_encoded_poses(prepared):
  root, truth, _ = prepared
  for source in ("camera", "real"):
    with open(os.path.join(root, source, "train_list.txt")) as f:
      listed = f.read().split()
    expected = sorted(
      e for (s, e), gt in truth.items() if s == source and "train" in e and gt["label"] is not None
    )
    assert listed == expected
    for entry in listed:
      gt = truth[(source, entry)]["label"]
      label = nocs.read_label(os.path.join(root, source, entry + "_label.pkl"))
      np.testing.assert_array_equal(label.instance_ids, gt.instance_ids)
      np.testing.assert_array_equal(label.class_ids, gt.class_ids)
      np.testing.assert_array_equal(label.bboxes, gt.bboxes)
      assert label.model_list == gt.model_list
      for i in range(len(gt.instance_ids)):
        assert _rotation_error_degrees(label.rotations[i], gt.rotations[i]) < 0.5
        np.testing.assert_allclose(label.translations[i], gt.translations[i], atol=2e-3)
        np.testing.assert_allclose(label.sizes[i], gt.sizes[i], atol=1e-5)
        metric = label.scales[i] * label.sizes[i]
        np.testing.assert_allclose(metric, gt.scales[i] * gt.sizes[i], atol=2e-3)


def test_filtering_follows_dpdn(prepared):
  root, _, (camera, real) = prepared
  assert (camera.images, camera.labelled, camera.instances) == (3, 2, 3)
  assert (real.images, real.labelled, real.instances) == (1, 1, 1)
  files = camera.skips.files()
  prefix = os.path.join(root, "camera/train/00000/")
  assert files == {
    "broken mug model b9be7cfe": [prefix + "0000_meta.txt (instance 4)"],
    "< 64 pixels with depth": [prefix + "0000_meta.txt (instance 5)"],
    "box larger than 600x440 (rendering error)": [prefix + "0002_meta.txt (instance 1)"],
  }
  with open(os.path.join(root, "real/train_list_all.txt")) as f:
    assert f.read() == "train/scene_1/0000\n"
  # The rebuilt labels feed the reader.
  assert len(nocs.NocsTrainSource(root, "camera")) == 3


def test_labels_do_not_depend_on_the_worker_count(prepared):
  root = prepared[0]
  path = os.path.join(root, "real/train/scene_1/0000_label.pkl")
  before = nocs.read_label(path)
  summary = prepare.prepare_split(root, "real_train", workers=2, progress=False)
  assert summary.labelled == 1
  for x, y in zip(before, nocs.read_label(path)):
    np.testing.assert_array_equal(x, y)


def test_unreadable_image_is_a_named_skip(tmp_path):
  root = str(tmp_path)
  build_nocs_fixture(root)
  bad = os.path.join(root, "camera/train/00000/0001_coord.png")
  with open(bad, "wb") as f:
    f.write(b"\x89PNG broken")
  os.remove(os.path.join(root, "obj_models/camera_train.pkl"))  # sizes now unknown
  main_rc = prepare.main(["nocs", "--root", root, "--splits", "camera_train", "--quiet"])
  assert main_rc == 0
  with open(os.path.join(root, "camera/train_list.txt")) as f:
    assert f.read() == ""  # 0000: no model sizes, 0001: corrupt, 0002: too large
  summary = prepare.prepare_split(root, "camera_train", progress=False)
  reasons = summary.skips.files()
  assert reasons["unreadable or missing file"] == [
    f"cannot decode image (corrupt or not an image): {bad}"
  ]
  assert len(reasons["no object model size"]) == 2


@pytest.mark.skipif(bool(GENERATOR_MISSING), reason=GENERATOR_MISSING)
def test_prepare_rebuilds_synthetic_labels(tmp_path):
  root = str(tmp_path / "synthetic")
  run_synthetic_generator(root)
  entries = nocs.read_list(os.path.join(root, "camera/train_list.txt"))
  originals = {}
  for entry in entries:
    path = os.path.join(root, "camera", entry + "_label.pkl")
    originals[entry] = nocs.read_label(path)
    os.remove(path)
  os.remove(os.path.join(root, "camera/train_list.txt"))
  summary = prepare.prepare_split(root, "camera_train", progress=False)
  assert nocs.read_list(os.path.join(root, "camera/train_list.txt")) == entries
  assert summary.instances == sum(len(gt.instance_ids) for gt in originals.values())
  for entry in entries:
    gt = originals[entry]
    label = nocs.read_label(os.path.join(root, "camera", entry + "_label.pkl"))
    np.testing.assert_array_equal(label.instance_ids, gt.instance_ids)
    np.testing.assert_array_equal(label.class_ids, gt.class_ids)
    np.testing.assert_array_equal(label.bboxes, gt.bboxes)
    for i in range(len(gt.instance_ids)):
      assert _rotation_error_degrees(label.rotations[i], gt.rotations[i]) < 0.5
      np.testing.assert_allclose(label.translations[i], gt.translations[i], atol=2e-3)
      np.testing.assert_allclose(label.scales[i], gt.scales[i], rtol=5e-3)
