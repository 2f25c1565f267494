"""Tests of the label preparation command: it must rebuild the labels a fixture encodes."""

import os

import numpy as np
import pytest
from nocs_fixture import GENERATOR_MISSING, build_nocs_fixture, run_synthetic_generator

from sphere_jax.cli import prepare as prepare_cli
from sphere_jax.data import prepare
from sphere_jax.data.formats import nocs


def _rotation_error_degrees(r1, r2):
  cos = (np.trace(r1.T @ r2) - 1) / 2
  return np.degrees(np.arccos(np.clip(cos, -1, 1)))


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
  main_rc = prepare_cli.main(["--root", root, "--splits=camera_train", "--quiet"])
  assert main_rc == 0
  with open(os.path.join(root, "camera/train_list.txt")) as f:
    assert f.read() == ""  # 0000: no model sizes, 0001: corrupt, 0002: too large
  summary = prepare.prepare_split(root, "camera_train", progress=False)
  reasons = summary.skips.files()
  assert reasons["unreadable or missing file"] == [
    f"cannot decode image (corrupt or not an image): {bad}"
  ]
  assert len(reasons["no object model size"]) == 2
  # Each names the files it looked in (the model's bbox.txt, then the points pickle).
  models = os.path.join(root, "obj_models")
  for message in reasons["no object model size"]:
    assert f": looked for {models}/train/" in message and "/bbox.txt, and model " in message
    assert message.endswith(f" in {models}/camera_train.pkl")


def test_command_line_names_a_bad_split_in_one_line_and_writes_nothing(tmp_path, capsys):
  root = str(tmp_path)
  build_nocs_fixture(root)
  before = sorted(os.listdir(os.path.join(root, "camera")))
  assert prepare_cli.main(["--root", root, "--splits=camera_train,camera_tset"]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and err[0].startswith("error: flag --splits=")
  assert "camera_train|camera_val|real_train|real_test" in err[0]
  # The old sub-command form is refused with a pointer to the flags, not silently run.
  assert prepare_cli.main(["nocs", "--root", root]) == 2
  assert "unexpected arguments ['nocs']" in capsys.readouterr().err
  assert sorted(os.listdir(os.path.join(root, "camera"))) == before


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


def test_the_command_line_lists_the_libraries_splits():
  assert prepare_cli.SPLITS == tuple(prepare.SPLITS)  # repeated so --help imports no OpenCV
  assert prepare_cli.DEFAULT_SPLITS == prepare.DEFAULT_SPLITS
