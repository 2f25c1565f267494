"""Tests of the HouseCat6D readers on a hand-made fixture in the HouseCat6D scene layout."""

import os
import pickle

import cv2
import numpy as np
import pytest
from nocs_fixture import Box, render_boxes

from sphere_jax.data.formats import detections, housecat6d, images

HEIGHT, WIDTH = 120, 160  # small stand-in for the official 852 x 1096
SCENE_K = {
  "scene01": (150.0, 151.0, 80.5, 60.5),
  "scene02": (140.0, 139.0, 79.0, 61.0),
  "test_scene1": (145.0, 146.0, 81.0, 59.5),
}


def _write(path, array):
  os.makedirs(os.path.dirname(path), exist_ok=True)
  assert cv2.imwrite(path, array)


def _write_scene(root, scene, frames):
  """frames: list of box lists, one image each; returns the truth of every image."""
  k = SCENE_K[scene]
  folder = os.path.join(root, scene)
  os.makedirs(folder)
  np.savetxt(os.path.join(folder, "intrinsics.txt"), [[k[0], 0, k[2]], [0, k[1], k[3]], [0, 0, 1]])
  with open(os.path.join(folder, "meta.txt"), "w") as f:
    f.writelines(f"{b.instance_id} {b.class_id} x-{b.model_id}\n" for b in frames[0])
  truth = []
  for index, boxes in enumerate(frames):
    name = f"{index:06d}"
    ids, z, _, _ = render_boxes(boxes, k, HEIGHT, WIDTH)
    ids[ids == 255] = 0  # HouseCat6D background id; the reader must not rely on 255
    rgb = np.full((HEIGHT, WIDTH, 3), 70, np.uint8)
    for box in boxes:
      rgb[ids == box.instance_id] = box.color
    _write(os.path.join(folder, "rgb", name + ".png"), rgb[..., ::-1])
    depth = np.where(z > 0, np.round(z * 1000), 1300).astype(np.uint16)
    _write(os.path.join(folder, "depth", name + ".png"), depth)
    mask = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    mask[..., 0], mask[..., 2] = 200, ids
    _write(os.path.join(folder, "instance", name + ".png"), mask)
    label = {
      "instance_ids": [b.instance_id for b in boxes],
      "class_ids": [b.class_id for b in boxes],
      "bboxes": np.stack([images.bbox_of_mask(ids == b.instance_id) for b in boxes]),
      "rotations": np.stack([b.rotation for b in boxes]).astype(np.float32),
      "translations": np.array([b.translation for b in boxes], np.float32),
      "gt_scales": np.array([b.dims for b in boxes], np.float32),
    }
    os.makedirs(os.path.join(folder, "labels"), exist_ok=True)
    with open(os.path.join(folder, "labels", name + "_label.pkl"), "wb") as f:
      pickle.dump(label, f)
    truth.append({"ids": ids, "z": z, "boxes": boxes, "label": label})
  return truth


@pytest.fixture(scope="module")
def fixture(tmp_path_factory):
  root = str(tmp_path_factory.mktemp("housecat"))
  glass = Box(3, 8, "glass", (0.07, 0.12, 0.07), ([0.2, 1, 0.1], 40), (-0.1, 0, 0.7))
  teapot = Box(5, 6, "teapot", (0.15, 0.1, 0.12), ([1, -0.3, 0.2], 70), (0.1, 0.02, 0.8))
  shoe = Box(1, 9, "shoe", (0.1, 0.08, 0.25), ([0, 1, 1], 100), (0, 0.03, 0.9))
  truth = {
    "scene01": _write_scene(root, "scene01", [[glass, teapot], [teapot]]),
    "scene02": _write_scene(root, "scene02", [[shoe]]),
    "test_scene1": _write_scene(root, "test_scene1", [[teapot, glass]]),
  }
  os.makedirs(os.path.join(root, "val_scene1", "rgb"))  # not matched by 'scene*'
  return root, truth


def test_train_records_match_the_encoded_scene(fixture):
  root, truth = fixture
  source = housecat6d.HouseCat6DTrainSource(root, fill_holes=False)
  assert len(source) == 4 and not source.skips
  frames = [(s, f) for s in ("scene01", "scene02") for f in truth[s]]
  index = 0
  for scene, frame in frames:
    for box in frame["boxes"]:
      record = source[index]
      index += 1
      mask = frame["ids"] == box.instance_id
      np.testing.assert_array_equal(record.mask, mask)
      assert (record.rgb[mask] == box.color).all()
      np.testing.assert_array_equal(record.intrinsics, np.float32(SCENE_K[scene]))
      np.testing.assert_allclose(record.depth[mask], frame["z"][mask], atol=5.1e-4)
      np.testing.assert_allclose(record.rotation, box.rotation, atol=1e-6)
      np.testing.assert_allclose(record.translation, box.translation, atol=1e-6)
      np.testing.assert_allclose(record.size, box.dims, atol=1e-6)  # gt_scales: metric dims
      assert record.category == box.class_id - 1
      assert record.symmetric == (box.model_id == "glass")


def test_filled_depth_takes_the_nearest_surface_nearby(fixture):
  root, _ = fixture
  filled = housecat6d.HouseCat6DTrainSource(root)[0]  # fill_holes defaults on, as AG-Pose
  raw = housecat6d.HouseCat6DTrainSource(root, fill_holes=False)[0]
  # The completion dilates inverted depth (cross 7, then 5x5 closing), so on a slanted face
  # each pixel moves towards the nearest depth within 3 pixels, never farther away.
  inner = cv2.erode(raw.mask.astype(np.uint8), np.ones((7, 7))).astype(bool)
  nearest = cv2.erode(raw.depth, np.ones((7, 7), np.uint8))
  assert (filled.depth[inner] <= raw.depth[inner] + 1e-4).all()
  assert (filled.depth[inner] >= nearest[inner] - 1e-4).all()
  assert (filled.depth[inner] < raw.depth[inner] - 1e-3).any()  # the slant is visible


def test_test_source_uses_gt_masks_as_detections(fixture):
  root, truth = fixture
  source = housecat6d.HouseCat6DTestSource(root, fill_holes=False)
  assert len(source) == 1
  image = source[0]
  frame = truth["test_scene1"][0]
  assert image.name == "test_scene1/000000.pkl"
  np.testing.assert_array_equal(image.intrinsics, np.float32(SCENE_K["test_scene1"]))
  np.testing.assert_array_equal(image.class_ids, [5, 7])
  np.testing.assert_array_equal(image.symmetric, [False, True])
  np.testing.assert_array_equal(image.masks[1], frame["ids"] == 3)
  np.testing.assert_array_equal(image.scores, [1, 1])
  assert image.valid.all()
  dims = frame["label"]["gt_scales"]
  s = np.linalg.norm(dims, axis=1)
  np.testing.assert_allclose(image.gt_scales, dims / s[:, None], rtol=1e-6)
  np.testing.assert_allclose(image.gt_RTs[0, :3, :3], s[0] * frame["boxes"][0].rotation, atol=1e-6)
  np.testing.assert_allclose(image.gt_RTs[0, :3, 3], frame["boxes"][0].translation, atol=1e-6)
  record = detections.detection_record(image, 1)
  assert record.category == 7 and record.symmetric


def test_missing_label_is_a_counted_skip(fixture, tmp_path):
  import shutil

  root = str(tmp_path / "copy")
  shutil.copytree(fixture[0], root)
  label = os.path.join(root, "scene01", "labels", "000001_label.pkl")
  os.remove(label)
  source = housecat6d.HouseCat6DTrainSource(root, fill_holes=False)
  assert len(source) == 3
  assert source.skips.files() == {"no label file": [label]}
  np.savetxt(os.path.join(root, "scene02", "intrinsics.txt"), np.eye(2))
  with pytest.raises(ValueError, match="scene02/intrinsics.txt"):
    housecat6d.HouseCat6DTrainSource(root)


def _edit_label(root, scene, image, change):
  path = os.path.join(root, scene, "labels", f"{image}_label.pkl")
  with open(path, "rb") as f:
    raw = pickle.load(f)
  change(raw)
  with open(path, "wb") as f:
    pickle.dump(raw, f)
  return path


def test_every_bad_label_is_named_at_once_and_skip_bad_labels_trains_on_the_rest(fixture, tmp_path):
  """A zero size, a negative box corner, a missing key, a rotation off orthonormal beyond the
  repair tolerance: all four files named in one error (path, field, value) before training;
  --skip_bad_labels (skip_bad_labels=True) trains on the image left and lists the four."""
  import shutil

  root = str(tmp_path / "copy")
  shutil.copytree(fixture[0], root)
  os.makedirs(os.path.join(root, "scene02", "labels"), exist_ok=True)
  bad = [
    _edit_label(root, "scene01", "000000", lambda r: r["gt_scales"].__setitem__(1, 0.0)),
    _edit_label(root, "scene01", "000001", lambda r: r["bboxes"].__setitem__((0, 1), -4)),
    _edit_label(root, "scene02", "000000", lambda r: r.pop("translations")),
  ]
  with pytest.raises(ValueError) as e:
    housecat6d.HouseCat6DTrainSource(root, fill_holes=False)
  lines = str(e.value).splitlines()
  assert lines[0].startswith(f"3 label files of {root}/scene* cannot be used; fix them, or pass "
                             "--skip_bad_labels")  # fmt: skip
  assert lines[1:] == [
    f"  {bad[0]}: gt_scales of instance 1 is zero",
    f"  {bad[1]}: bboxes of instance 0 is [{', '.join(map(str, _box(bad[1])))}], not (y1, x1, "
    "y2, x2) with 0 <= y1 <= y2 and 0 <= x1 <= x2; is the array transposed?",
    f"  label file {bad[2]} lacks keys ['translations']",
  ]
  # The test images' labels are checked whole at construction too (no skipping there).
  _edit_label(root, "test_scene1", "000000", lambda r: r["rotations"].__imul__(1.05))
  with pytest.raises(ValueError, match=r"1 label files of .*test_scene\* cannot be used; fix "
                     r"them \(evaluation scores every labelled image\):\n  .*000000_label\.pkl: "
                     r"rotations of instance 0 is not a rotation"):  # fmt: skip
    housecat6d.HouseCat6DTestSource(root, fill_holes=False)
  # Skipping: nothing left but the errors' files named.
  os.remove(bad[1])
  shutil.copy(os.path.join(fixture[0], "scene01", "labels", "000001_label.pkl"), bad[1])
  source = housecat6d.HouseCat6DTrainSource(root, fill_holes=False, skip_bad_labels=True)
  assert len(source) == 1 and len(source.bad_labels) == 2
  assert source.skips.files()["bad label file (--skip_bad_labels)"] == [bad[0], bad[2]]


def _box(path):
  with open(path, "rb") as f:
    return pickle.load(f)["bboxes"][0].tolist()


def test_a_nearly_orthonormal_rotation_is_repaired_and_counted(fixture, tmp_path):
  """HouseCat6D ships rotations off orthonormal by ~1e-3 (a relative scale error of 5e-4):
  within labels.REPAIR_ATOL the nearest rotation is used and the repair counted."""
  import shutil

  from sphere_jax.data.formats import labels

  root = str(tmp_path / "copy")
  shutil.copytree(fixture[0], root)
  path = _edit_label(root, "scene02", "000000", lambda r: r["rotations"].__imul__(1.002))
  repairs = []
  label = housecat6d.read_label(path, repairs)
  assert repairs == [f"{path} (instance 0)"]
  r = label.rotations[0].astype(np.float64)
  np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-6)  # orthonormal now
  want = fixture[1]["scene02"][0]["label"]["rotations"][0]  # the unscaled rotation
  np.testing.assert_allclose(r, want, atol=1e-6)  # the nearest rotation of 1.002 R is R
  assert labels.ROTATION_ATOL < 2 * 0.002 + 0.002**2 <= labels.REPAIR_ATOL
  source = housecat6d.HouseCat6DTrainSource(root, fill_holes=False)
  assert source.repaired == [f"{path} (instance 0)"]


def test_scene_folders_one_level_deeper_are_read_and_strays_named(fixture, tmp_path):
  import shutil

  root = str(tmp_path / "nested")
  os.makedirs(os.path.join(root, "scene1-10"))
  shutil.copytree(os.path.join(fixture[0], "scene01"), os.path.join(root, "scene1-10", "scene01"))
  shutil.copytree(os.path.join(fixture[0], "scene02"), os.path.join(root, "scene02"))  # flat
  source = housecat6d.HouseCat6DTrainSource(root, fill_holes=False)
  assert len(source) == 4  # 3 instances of the nested scene01, 1 of the flat scene02
  os.makedirs(os.path.join(root, "scene_notes"))
  with pytest.raises(FileNotFoundError, match=r"scene_notes matches the scene pattern 'scene\*' "
                     r"but is no scene folder \(no rgb/\)"):  # fmt: skip
    housecat6d.HouseCat6DTrainSource(root, fill_holes=False)
