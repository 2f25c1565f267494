"""Tests of the NOCS readers on a hand-made fixture in the official layout.

The fixture renders boxes of known pose by ray casting and writes every file the way the
official release encodes it (BGR colour, 3-channel or uint16 depth, 3-channel mask with
255 background, BGR NOCS map with z flipped, meta, label pickle, list files,
segmentation-results pickles), so reader outputs are checked against the encoded truth.
The fixture itself is tests/nocs_fixture.py.
"""

import os
import pickle
import re
import shutil

import cv2
import numpy as np
import pytest
from nocs_fixture import (
  CAMERA_K,
  COMPOSED_BACKGROUND_MM,
  GENERATOR_MISSING,
  REAL_BACKGROUND_MM,
  REAL_K,
  H,
  W,
  build_nocs_fixture,
  run_synthetic_generator,
  write_png,
)

from sphere_jax.data.formats import detections, images, nocs


@pytest.fixture(scope="module")
def fixture(tmp_path_factory):
  root = str(tmp_path_factory.mktemp("nocs"))
  return root, build_nocs_fixture(root)


@pytest.fixture
def broken(fixture, tmp_path):
  """A fresh copy of the fixture tree to damage."""
  root = str(tmp_path / "copy")
  shutil.copytree(fixture[0], root)
  return root


def test_camera_train_records_match_the_encoded_scene(fixture):
  root, truth = fixture
  source = nocs.NocsTrainSource(root, "camera")
  assert len(source) == 3 and source.depth_source == "composed" and not source.skips
  seen = 0
  for entry in ("train/00000/0000", "train/00000/0001"):
    gt = truth[("camera", entry)]
    for box in gt["label"].instance_ids:
      record = source[seen]
      seen += 1
      spec = next(b for b in gt["boxes"] if b.instance_id == box)
      mask = gt["ids"] == box
      assert record.source.endswith(entry)
      np.testing.assert_array_equal(record.mask, mask)  # channel 2, not channel 0/1
      assert (record.rgb[mask] == spec.color).all()  # RGB, not BGR
      np.testing.assert_array_equal(record.intrinsics, CAMERA_K)
      # 3-channel depth decoded to metres: within the 0.5 mm rounding of the encoded depth.
      np.testing.assert_allclose(record.depth[mask], gt["z"][mask], atol=5.1e-4)
      np.testing.assert_allclose(record.depth[gt["ids"] == 255], COMPOSED_BACKGROUND_MM / 1e3)
      # Back-projection with the record's intrinsics lands on the rendered surface points.
      fx, fy, cx, cy = record.intrinsics
      v, u = np.nonzero(mask)
      zz = record.depth[mask]
      pts = np.stack([(u - cx) * zz / fx, (v - cy) * zz / fy, zz], -1)
      np.testing.assert_allclose(pts, gt["points"][mask], atol=6e-4)
      np.testing.assert_allclose(record.rotation, spec.rotation, atol=1e-6)
      np.testing.assert_allclose(record.translation, spec.translation, atol=1e-6)
      np.testing.assert_allclose(record.size, spec.dims, atol=1e-6)
      assert record.category == spec.class_id - 1
      assert record.symmetric == (spec.class_id in (1, 2, 4))
      np.testing.assert_array_equal(record.bbox, images.bbox_of_mask(mask))


def test_raw_depth_without_composed_and_real_intrinsics(fixture):
  root, truth = fixture
  raw = nocs.NocsTrainSource(root, "camera", use_composed_depth=False)
  assert raw.depth_source == "raw"
  record = raw[0]
  assert (record.depth[truth[("camera", "train/00000/0000")]["ids"] == 255] == 0).all()
  real = nocs.NocsTrainSource(root, "real")
  assert real.depth_source == "raw" and len(real) == 1
  record = real[0]
  gt = truth[("real", "train/scene_1/0000")]
  np.testing.assert_array_equal(record.intrinsics, np.float32(REAL_K))
  mask = gt["ids"] == 1
  np.testing.assert_allclose(record.depth[mask], gt["z"][mask], atol=5.1e-4)  # uint16 mm
  assert (record.depth[200:220, 20:40] == 0).all()  # the hole
  filled = nocs.NocsTrainSource(root, "real", fill_holes=True)[0]
  np.testing.assert_allclose(filled.depth[200:220, 20:40], REAL_BACKGROUND_MM / 1e3, atol=1e-4)


def test_sources_pickle_and_bounds(fixture):
  source = nocs.NocsTrainSource(fixture[0], "camera")
  clone = pickle.loads(pickle.dumps(source))
  np.testing.assert_array_equal(clone[2].mask, source[2].mask)
  with pytest.raises(IndexError):
    source[3]


def test_real275_mrcnn_detections_and_gt_block(fixture):
  root, truth = fixture
  gt = truth[("real", "test/scene_1/0000")]
  source = nocs.NocsTestSource(root, "REAL275", masks="mrcnn")
  assert len(source) == 1
  image = source[0]
  assert image.name == "results_test_scene_1_0000.pkl"
  assert image.prefix == os.path.join(root, "real/test/scene_1/0000")  # 'data/' stripped
  np.testing.assert_array_equal(image.intrinsics, np.float32(REAL_K))
  np.testing.assert_array_equal(image.class_ids, [5, 1, 0])
  np.testing.assert_array_equal(image.valid, [True, True, False])
  np.testing.assert_array_equal(image.symmetric, [False, True, True])
  np.testing.assert_allclose(image.scores, [0.9, 0.8, 0.3])
  eroded = cv2.erode((gt["ids"] == 1).astype(np.uint8), np.ones((3, 3))).astype(bool)
  np.testing.assert_array_equal(image.masks[0], eroded)
  np.testing.assert_array_equal(image.gt_class_ids, [2, 6])
  np.testing.assert_array_equal(image.gt_handle_visibility, [0, 1])
  s, r = gt["label"].scales[1], gt["label"].rotations[1]
  np.testing.assert_allclose(image.gt_RTs[0, :3, :3], s * r, atol=1e-6)
  record = detections.detection_record(image, 1)
  np.testing.assert_array_equal(record.rotation, np.eye(3))
  assert record.category == 1 and record.symmetric and record.depth is image.depth
  with pytest.raises(ValueError, match="scene_1/0000"):
    detections.detection_record(image, 2)
  assert source.skips.counts == {"detection without enough depth pixels": 1}


def test_gt_masks_as_detections(fixture):
  root, truth = fixture
  gt = truth[("real", "test/scene_1/0000")]
  image = nocs.NocsTestSource(root, "REAL275", masks="gt")[0]
  # Detections follow the GT order of the pickle (bowl first), masks from _mask.png.
  np.testing.assert_array_equal(image.class_ids, [1, 5])
  np.testing.assert_array_equal(image.masks[0], gt["ids"] == 2)
  np.testing.assert_array_equal(image.masks[1], gt["ids"] == 1)
  np.testing.assert_array_equal(image.scores, [1, 1])
  assert image.valid.all()
  camera = nocs.NocsTestSource(root, "CAMERA25", masks="gt")[0]
  np.testing.assert_array_equal(camera.intrinsics, CAMERA_K)
  np.testing.assert_array_equal(camera.masks[0], truth[("camera", "val/00000/0000")]["ids"] == 1)


def test_gt_instance_without_mask_keeps_its_slot(broken):
  path = os.path.join(broken, "segmentation_results/REAL275/results_test_scene_1_0000.pkl")
  with open(path, "rb") as f:
    data = pickle.load(f)
  data["gt_bboxes"][0] += 10  # no mask instance has this box any more
  with open(path, "wb") as f:
    pickle.dump(data, f)
  source = nocs.NocsTestSource(broken, "REAL275", masks="gt")
  image = source[0]
  np.testing.assert_array_equal(image.valid, [False, True])
  assert not image.masks[0].any() and image.masks[1].any()
  prefix = os.path.join(broken, "real/test/scene_1/0000")
  assert source.skips.files() == {
    "GT instance without a matching mask": [f"{prefix}_mask.png (gt 0)"]
  }


@pytest.mark.parametrize(
  "damage, masks, message",
  [
    ("transpose_gt_RTs", "gt", r"gt_RTs of instance 0 has bottom row"),
    ("zero_based_pred_class_ids", "mrcnn", r"pred_class_ids of instance \d is 0, outside 1\.\.6"),
    ("nan_gt_scales", "gt", r"non-finite gt_scales of instance 1"),
  ],
)
def test_segmentation_results_with_bad_fields_name_file_and_field(broken, damage, masks, message):
  path = os.path.join(broken, "segmentation_results/REAL275/results_test_scene_1_0000.pkl")
  with open(path, "rb") as f:
    data = pickle.load(f)
  if damage == "transpose_gt_RTs":
    data["gt_RTs"] = np.swapaxes(data["gt_RTs"], 1, 2)
  elif damage == "zero_based_pred_class_ids":
    data["pred_class_ids"] = np.asarray(data["pred_class_ids"]) - 1
  else:
    data["gt_scales"] = np.array(data["gt_scales"], np.float32)
    data["gt_scales"][1, 2] = np.nan
  with open(path, "wb") as f:
    pickle.dump(data, f)
  with pytest.raises(ValueError, match=rf"results_test_scene_1_0000\.pkl: {message}"):
    nocs.NocsTestSource(broken, "REAL275", masks=masks)[0]


def test_missing_or_corrupt_image_is_named(broken):
  prefix = os.path.join(broken, "camera/train/00000/0001")
  with open(prefix + "_color.png", "wb") as f:
    f.write(b"not a png")
  source = nocs.NocsTrainSource(broken, "camera")
  with pytest.raises(ValueError, match="0001_color.png"):
    source[2]
  os.remove(prefix + "_color.png")
  with pytest.raises(FileNotFoundError, match="0001_label.pkl has no image"):
    nocs.NocsTrainSource(broken, "camera")


@pytest.mark.parametrize("damage", ["dtype", "size", "mask_size"])
def test_bad_depth_or_mask_is_named(broken, damage):
  prefix = os.path.join(broken, "real/train/scene_1/0000")
  if damage == "dtype":
    write_png(prefix + "_depth.png", np.zeros((H, W), np.uint8))
    expected = "unsupported depth image .*0000_depth.png"
  elif damage == "size":
    write_png(prefix + "_depth.png", np.zeros((H // 2, W), np.uint16))
    expected = "0000_depth.png is 640x240"
  else:
    write_png(prefix + "_mask.png", np.zeros((H, W + 1, 3), np.uint8))
    expected = "0000_mask.png is 641x480"
  with pytest.raises(ValueError, match=expected):
    nocs.NocsTrainSource(broken, "real")[0]


def test_empty_and_depthless_masks_are_counted_skips(broken):
  prefix = os.path.join(broken, "real/train/scene_1/0000")
  depth = cv2.imread(prefix + "_depth.png", cv2.IMREAD_UNCHANGED)
  mask = cv2.imread(prefix + "_mask.png")
  depth[mask[..., 2] == 1] = 0
  write_png(prefix + "_depth.png", depth)
  source = nocs.NocsTrainSource(broken, "real")
  assert source[0] is None
  mask[..., 2] = 255
  write_png(prefix + "_mask.png", mask)
  assert source[0] is None
  files = source.skips.files()
  assert files["empty mask"] == [prefix + "_mask.png (instance 1)"]
  assert files["no depth under the mask"] == [prefix + "_mask.png (instance 1)"]


def test_missing_and_empty_labels_are_counted_skips(broken):
  camera = os.path.join(broken, "camera/train/00000")
  os.remove(os.path.join(camera, "0001_label.pkl"))
  label = nocs.read_label(os.path.join(camera, "0000_label.pkl"))
  nocs.write_label(
    os.path.join(camera, "0000_label.pkl"),
    label._replace(**{k: v[:0] for k, v in label._asdict().items()}),
  )
  with pytest.raises(ValueError, match="no annotated instances"):
    nocs.NocsTrainSource(broken, "camera")
  with open(os.path.join(broken, "camera/list.txt"), "w") as f:
    f.write("train/00000/0000\ntrain/00000/0001\ntrain/00000/0002\nval/00000/0000\n")
  source = nocs.NocsTrainSource(broken, "camera", list_file="list.txt")
  assert len(source) == 1 and source.depth_source == "raw"  # no composed depth for val
  assert source.skips.counts == {"no label file": 2, "label without instances": 1}
  assert source.skips.files()["no label file"][0].endswith("0001_label.pkl")


def test_fill_missing_fills_holes_and_keeps_the_top_empty():
  depth = np.full((60, 80), 0.8, np.float32)
  depth[:10] = 0  # nothing measured above row 10
  depth[30:36, 40:46] = 0  # a hole in a flat surface
  depth[15:35, 5:25] = 2.5  # a far patch (the 'far' dilation bin)
  out = images.fill_missing(depth)
  # Only the first (cross 7, radius 3) dilation reaches above the top: no extrapolation.
  assert (out[:7] == 0).all() and (out[7:10] > 0).all()
  np.testing.assert_allclose(out[30:36, 40:46], 0.8, atol=1e-5)
  np.testing.assert_allclose(out[40:, 30:], 0.8, atol=1e-5)  # flat areas stay put
  # The near surface's dilation wins 3 pixels into the far patch; its interior is kept.
  np.testing.assert_allclose(out[15:17, 5:25], 0.8, atol=1e-3)  # bilateral blur at the edge
  np.testing.assert_allclose(out[20:30, 10:20], 2.5, atol=1e-3)
  assert out.dtype == np.float32 and (out >= 0).all()


def test_load_depth_decodes_three_channels(tmp_path):
  mm = np.array([[0, 1, 255], [256, 4000, images.ENCODED_DEPTH_BACKGROUND]])
  coded = np.zeros((2, 3, 3), np.uint8)
  coded[..., 0] = 99  # channel 0 is ignored
  coded[..., 1], coded[..., 2] = mm // 256, mm % 256
  write_png(str(tmp_path / "d.png"), coded)
  np.testing.assert_allclose(
    images.load_depth(str(tmp_path / "d.png")), [[0, 1e-3, 0.255], [0.256, 4.0, 0]], rtol=1e-6
  )


def test_a_colour_image_is_never_read_as_encoded_depth(tmp_path):
  photo = np.random.default_rng(0).integers(0, 256, (4, 5, 4), np.uint8)  # an RGBA photo
  write_png(str(tmp_path / "photo.png"), photo)
  with pytest.raises(ValueError, match=r"photo\.png is a 4-channel 8-bit image whose G channel "
                     r"reaches \d+: a colour image, not depth"):  # fmt: skip
    images.load_depth(str(tmp_path / "photo.png"))


@pytest.mark.parametrize("unit_mm, word", [(10, "nearer"), (0.01, "farther")])
def test_depth_in_another_unit_stops_the_readers_naming_the_file(broken, unit_mm, word):
  """A REAL depth PNG in centimetres (objects at 7 cm) or hundredths of a millimetre (70 m):
  the train and test readers name the file instead of posing nonsense."""
  for entry, read in (
    ("train/scene_1/0000", lambda: nocs.NocsTrainSource(broken, "real")[0]),
    ("test/scene_1/0000", lambda: nocs.NocsTestSource(broken, "REAL275", masks="gt")[0]),
  ):
    path = os.path.join(broken, "real", entry + "_depth.png")
    mm = cv2.imread(path, cv2.IMREAD_UNCHANGED).astype(np.float64)
    write_png(path, np.clip(mm / unit_mm, 0, 65535).astype(np.uint16))
    with pytest.raises(
      ValueError,
      match=rf"{re.escape(path)}: the masked objects lie .* m away "
      rf"\(median\), {word} than .*: the readers take uint16 millimetre depth",
    ):
      read()


@pytest.mark.skipif(bool(GENERATOR_MISSING), reason=GENERATOR_MISSING)
def test_synthetic_generator_output_reads_back(tmp_path):
  root = str(tmp_path / "synthetic")
  run_synthetic_generator(root)
  source = nocs.NocsTrainSource(root, "camera")
  assert len(source) > 0 and source.depth_source == "raw"
  for index in range(len(source)):
    record = source[index]
    label = nocs.read_label(record.source + "_label.pkl")
    i = int(np.flatnonzero((label.bboxes == record.bbox).all(1))[0])
    # Depth, intrinsics and label pose agree with the NOCS map the generator wrote.
    valid = record.mask & (record.depth > 0)
    fx, fy, cx, cy = record.intrinsics
    v, u = np.nonzero(valid)
    z = record.depth[valid]
    pts = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], -1)
    local = (pts - record.translation) @ record.rotation / label.scales[i] + 0.5
    coord = images.load_coord(record.source + "_coord.png")[valid]
    assert np.median(np.abs(local - coord)) < 0.01
    np.testing.assert_allclose(record.size, label.scales[i] * label.sizes[i], rtol=1e-6)
  image = nocs.NocsTestSource(root, "CAMERA25", masks="gt")[0]
  assert image.valid.any() and len(image.gt_class_ids) == len(image.class_ids)


@pytest.mark.parametrize("source, fill", [("camera", False), ("real", False), ("real", True)])
def test_window_items_sample_what_whole_records_sample(fixture, source, fill):
  """windows=True (the training pipeline's reader): only the crop window is converted, and
  `sample_window` of it is `sample_instance` of the whole image's record, bit for bit."""
  from sphere_jax.data import sample as sample_lib
  from sphere_jax.data.types import WindowInstance

  root, _ = fixture
  whole = nocs.NocsTrainSource(root, source, fill_holes=fill)
  windows = nocs.NocsTrainSource(root, source, fill_holes=fill, windows=True)
  for i in range(len(whole)):
    record, window = whole[i], windows[i]
    assert isinstance(window, WindowInstance) and window.source == record.source
    for n, s in ((32, 16), (100_000, 24)):  # without and with replacement
      a = sample_lib.sample_instance(record, n, s, np.random.default_rng(i))
      b = sample_lib.sample_record(window, n, s, np.random.default_rng(i))
      for name, x, y in zip(a._fields, a, b):
        np.testing.assert_array_equal(x, y, err_msg=f"{name} of instance {i}")
        assert x.dtype == y.dtype


def test_window_items_skip_as_whole_records_do(broken):
  prefix = os.path.join(broken, "real/train/scene_1/0000")
  depth = cv2.imread(prefix + "_depth.png", cv2.IMREAD_UNCHANGED)
  mask = cv2.imread(prefix + "_mask.png")
  depth[mask[..., 2] == 1] = 0
  write_png(prefix + "_depth.png", depth)
  source = nocs.NocsTrainSource(broken, "real", windows=True)
  assert source[0] is None
  assert source.skips.files()["no depth under the mask"] == [prefix + "_mask.png (instance 1)"]


def test_every_bad_nocs_label_is_named_at_once(broken):
  camera = os.path.join(broken, "camera/train/00000")
  bad = []
  for name, key, value in (("0000", "scales", np.float32([0.2, -1.0])), ("0001", "class_ids", [9])):
    path = os.path.join(camera, f"{name}_label.pkl")
    with open(path, "rb") as f:
      raw = pickle.load(f)
    raw[key] = value
    with open(path, "wb") as f:
      pickle.dump(raw, f)
    bad.append(path)
  with pytest.raises(ValueError) as e:
    nocs.NocsTrainSource(broken, "camera")
  lines = str(e.value).splitlines()
  assert lines[0].startswith("2 label files of ") and "--skip_bad_labels" in lines[0]
  assert lines[1].startswith(f"  {bad[0]}: scales of instance 1 is -1.0, not positive")
  assert lines[2].startswith(f"  {bad[1]}: class_ids of instance 0 is 9, outside 1..6")
  with pytest.raises(ValueError, match="no annotated instances"):  # both images were bad
    nocs.NocsTrainSource(broken, "camera", skip_bad_labels=True)


def test_the_training_loop_lists_skipped_labels_in_the_workdir(tmp_path, capsys):
  from sphere_jax.train import loop

  loop._report_labels(
    str(tmp_path), ["a_label.pkl: scales of instance 0 is 0.0"], ["b (instance 1)"]
  )
  assert (
    tmp_path / "skipped_labels.txt"
  ).read_text() == "a_label.pkl: scales of instance 0 is 0.0\n"
  assert capsys.readouterr().out == (
    "labels: 1 rotations within 0.01 of orthonormal re-orthonormalised; 1 bad label files "
    f"skipped (listed in {tmp_path / 'skipped_labels.txt'})\n"
  )
  loop._report_labels(str(tmp_path), [], [])  # a resume with the labels fixed
  assert not (tmp_path / "skipped_labels.txt").exists() and capsys.readouterr().out == ""
