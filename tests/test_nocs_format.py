"""Tests of the NOCS readers on a hand-made fixture in the official layout.

The fixture renders boxes of known pose by ray casting and writes every file the way the
official release encodes it (BGR colour, 3-channel or uint16 depth, 3-channel mask with
255 background, BGR NOCS map with z flipped, meta, label pickle, list files,
segmentation-results pickles), so reader outputs are checked against the encoded truth.
`build_nocs_fixture` and `render_boxes` are reused by test_prepare and test_housecat6d.
"""

import importlib.util
import os
import pickle
import shutil
import subprocess
import sys
from typing import NamedTuple

import cv2
import numpy as np
import pytest

from sphere_jax.data.formats import images, nocs

CAMERA_K = (577.5, 577.5, 319.5, 239.5)
REAL_K = (591.0125, 590.16775, 322.525, 244.11084)
H, W = 480, 640
COMPOSED_BACKGROUND_MM = 1500
REAL_BACKGROUND_MM = 1200


# ShapeNet synset of each NOCS class id (0: a distractor).
SYNSETS = ("00000000", "02876657", "02880940", "02942699", "02946921", "03642806", "03797390")


class Box(NamedTuple):
  """A box-shaped object: its pose, metric dims and (derived) colour and synset."""

  instance_id: int
  class_id: int  # 1-based, 0 = distractor
  model_id: str
  dims: tuple  # metric (metres)
  axis_angle: tuple  # (axis, degrees) of the object -> camera rotation
  translation: tuple  # metres

  @property
  def rotation(self):
    axis = np.asarray(self.axis_angle[0], np.float64)
    return cv2.Rodrigues(axis / np.linalg.norm(axis) * np.deg2rad(self.axis_angle[1]))[0]

  @property
  def scale(self):
    return float(np.linalg.norm(self.dims))

  @property
  def color(self):  # RGB, no two channels equal, so a BGR swap shows
    c, i = self.class_id, self.instance_id
    return ((40 * c + 10) % 256, (200 - 30 * i) % 256, (17 * c + 3) % 256)

  @property
  def synset(self):
    return SYNSETS[self.class_id]


def render_boxes(boxes, intrinsics, height=H, width=W):
  """Ray casts boxes: instance ids (255 bg), depth z (0 bg), NOCS, camera-frame hit points."""
  fx, fy, cx, cy = intrinsics
  v, u = np.mgrid[0:height, 0:width].astype(np.float64)
  rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1)
  ids = np.full((height, width), 255, np.int32)
  z = np.full((height, width), np.inf)
  nocs_map = np.zeros((height, width, 3))
  for box in boxes:
    r, t, half = box.rotation, np.asarray(box.translation), np.asarray(box.dims) / 2
    origin = -r.T @ t
    direction = rays @ r  # R^T d per pixel
    direction = np.where(np.abs(direction) < 1e-12, 1e-12, direction)
    t1, t2 = (-half - origin) / direction, (half - origin) / direction
    near = np.minimum(t1, t2).max(-1)
    far = np.maximum(t1, t2).min(-1)
    hit = (near <= far) & (near > 0) & (near < z)
    z[hit] = near[hit]  # rays have unit z, so the ray parameter is the camera depth
    ids[hit] = box.instance_id
    local = origin + near[..., None] * direction
    nocs_map[hit] = local[hit] / box.scale + 0.5
  z[~np.isfinite(z)] = 0.0
  return ids, z, nocs_map, rays * z[..., None]


def _write_png(path, array):
  os.makedirs(os.path.dirname(path), exist_ok=True)
  assert cv2.imwrite(path, array), path


def write_image(root, source, entry, boxes, label_boxes, *, encoded_depth, composed=False):
  """Writes one image in the official layout; returns the ground truth of `label_boxes`."""
  intrinsics = CAMERA_K if source == "camera" else REAL_K
  ids, z, nocs_map, points = render_boxes(boxes, intrinsics)
  prefix = os.path.join(root, source, entry)
  rgb = np.zeros((H, W, 3), np.uint8)
  rgb[..., 0], rgb[..., 1], rgb[..., 2] = 30, 90, 150
  for box in boxes:
    rgb[ids == box.instance_id] = box.color
  _write_png(prefix + "_color.png", rgb[..., ::-1])
  mm = np.round(z * 1000).astype(np.int64)
  if encoded_depth:  # CAMERA: G * 256 + R, background 32001
    coded = np.where(mm > 0, mm, images.ENCODED_DEPTH_BACKGROUND)
    depth = np.zeros((H, W, 3), np.uint8)
    depth[..., 1], depth[..., 2] = coded // 256, coded % 256
  else:  # REAL: uint16 millimetres, a background plane with a hole
    depth = np.where(mm > 0, mm, REAL_BACKGROUND_MM).astype(np.uint16)
    depth[200:220, 20:40] = 0
  _write_png(prefix + "_depth.png", depth)
  if composed:
    full = np.where(mm > 0, mm, COMPOSED_BACKGROUND_MM).astype(np.uint16)
    _write_png(os.path.join(root, "camera_full_depths", entry + "_composed.png"), full)
  mask = np.zeros((H, W, 3), np.uint8)
  mask[..., 0], mask[..., 1], mask[..., 2] = 7, 128, ids  # only channel 2 is the id
  _write_png(prefix + "_mask.png", mask)
  coord = np.round(np.clip(nocs_map, 0, 1) * 255).astype(np.uint8)
  coord_bgr = np.stack([255 - coord[..., 2], coord[..., 1], coord[..., 0]], -1)
  coord_bgr[ids == 255] = 0
  _write_png(prefix + "_coord.png", coord_bgr)
  with open(prefix + "_meta.txt", "w") as f:
    for box in boxes:
      if source == "camera":
        f.write(f"{box.instance_id} {box.class_id} {box.synset} {box.model_id}\n")
      else:
        f.write(f"{box.instance_id} {box.class_id} {box.model_id}\n")
  if not label_boxes:
    return {"label": None, "ids": ids, "z": z, "points": points, "boxes": boxes}
  truth = nocs.NocsLabel(
    class_ids=np.array([b.class_id for b in label_boxes], np.int32),
    bboxes=np.stack([images.bbox_of_mask(ids == b.instance_id) for b in label_boxes]),
    scales=np.array([b.scale for b in label_boxes], np.float32),
    sizes=np.array([np.asarray(b.dims) / b.scale for b in label_boxes], np.float32),
    rotations=np.stack([b.rotation for b in label_boxes]).astype(np.float32),
    translations=np.array([b.translation for b in label_boxes], np.float32),
    instance_ids=np.array([b.instance_id for b in label_boxes], np.int32),
    model_list=[b.model_id for b in label_boxes],
    handle_visibility=np.ones(len(label_boxes), bool),
  )
  nocs.write_label(prefix + "_label.pkl", truth)
  return {"label": truth, "ids": ids, "z": z, "points": points, "boxes": boxes}


def _box_points(dims, scale):
  """(1024, 3) NOCS-centred points on a box surface, corners included (so the box is tight)."""
  half = np.asarray(dims) / scale / 2
  rng = np.random.default_rng(0)
  pts = rng.uniform(-1, 1, (1024, 3))
  axis = rng.integers(3, size=1024)
  pts[np.arange(1024), axis] = np.sign(pts[np.arange(1024), axis])
  pts[:8] = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, 8).T
  return (pts * half).astype(np.float32)


def build_nocs_fixture(root):
  """Writes the whole fixture under `root`; returns {(source, entry): ground truth}."""
  y = [0, 1, 0]
  a = Box(1, 1, "bottleA", (0.06, 0.16, 0.06), ([0.3, 1, 0.2], 35), (-0.12, 0.02, 0.75))
  b = Box(2, 3, "cameraB", (0.10, 0.07, 0.08), ([1, 0.2, -0.5], 60), (0.10, -0.03, 0.65))
  distractor = Box(3, 0, "distractorC", (0.05, 0.05, 0.05), (y, 0), (0.0, 0.15, 0.8))
  bad_mug = Box(4, 6, nocs.BAD_MODEL_ID, (0.08, 0.08, 0.08), (y, 20), (0.02, -0.15, 0.9))
  tiny = Box(5, 4, "canTiny", (0.01, 0.01, 0.01), (y, 0), (0.2, 0.15, 1.0))  # < 64 pixels
  can = Box(1, 4, "canD", (0.07, 0.12, 0.07), ([-0.4, 1, 0.9], 110), (0.0, 0.0, 0.7))
  huge = Box(1, 5, "laptopHuge", (0.7, 0.1, 0.1), (y, 0), (0.0, 0.0, 0.6))  # > 600 px wide
  laptop = Box(1, 5, "laptop_norm", (0.25, 0.02, 0.18), ([1, 0.1, 0], -50), (0.03, 0.05, 0.8))
  mug = Box(1, 6, "mug_norm", (0.12, 0.09, 0.09), ([0.2, 1, -0.3], 75), (0.1, 0.0, 0.7))
  bowl = Box(2, 2, "bowl_norm", (0.14, 0.06, 0.14), ([1, 0, 0.3], 25), (-0.1, 0.03, 0.65))
  truth = {
    ("camera", "train/00000/0000"): write_image(
      root,
      "camera",
      "train/00000/0000",
      [a, b, distractor, bad_mug, tiny],
      [a, b],
      encoded_depth=True,
      composed=True,
    ),
    ("camera", "train/00000/0001"): write_image(
      root, "camera", "train/00000/0001", [can], [can], encoded_depth=True, composed=True
    ),
    ("camera", "train/00000/0002"): write_image(
      root, "camera", "train/00000/0002", [huge], [], encoded_depth=True, composed=True
    ),
    ("camera", "val/00000/0000"): write_image(
      root, "camera", "val/00000/0000", [can], [can], encoded_depth=True
    ),
    ("real", "train/scene_1/0000"): write_image(
      root, "real", "train/scene_1/0000", [laptop], [laptop], encoded_depth=False
    ),
    ("real", "test/scene_1/0000"): write_image(
      root, "real", "test/scene_1/0000", [mug, bowl], [mug, bowl], encoded_depth=False
    ),
  }
  lists = {
    "camera/train_list_all.txt": ["train/00000/0000", "train/00000/0001", "train/00000/0002"],
    "camera/train_list.txt": ["train/00000/0000", "train/00000/0001"],
    "real/train_list_all.txt": ["train/scene_1/0000"],
    "real/train_list.txt": ["train/scene_1/0000"],
  }
  for name, lines in lists.items():
    with open(os.path.join(root, name), "w") as f:
      f.writelines(line + "\n" for line in lines)
  models = os.path.join(root, "obj_models")
  os.makedirs(os.path.join(models, "real_train"), exist_ok=True)
  camera_models = {box.model_id: _box_points(box.dims, box.scale) for box in (a, b, can, tiny)}
  with open(os.path.join(models, "camera_train.pkl"), "wb") as f:
    pickle.dump(camera_models, f)
  np.savetxt(os.path.join(models, "real_train", laptop.model_id + ".txt"), laptop.dims)
  _write_results(root, truth)
  return truth


def _write_results(root, truth):
  """segmentation_results pickles: GT (in reversed order) and Mask R-CNN style detections."""
  real = truth[("real", "test/scene_1/0000")]
  label = real["label"]
  order = [1, 0]  # GT listed in the opposite order of the meta file: matching must cope
  rts = np.tile(np.eye(4), (2, 1, 1))
  rts[:, :3, :3] = label.scales[:, None, None] * label.rotations
  rts[:, :3, 3] = label.translations
  masks = [cv2.erode((real["ids"] == i).astype(np.uint8), np.ones((3, 3))) for i in (1, 2)]
  spurious = np.zeros((H, W), np.uint8)
  spurious[0:2, 100:105] = 1  # 10 pixels: not a usable detection
  results = {
    "image_path": "data/real/test/scene_1/0000",
    "gt_class_ids": label.class_ids[order],
    "gt_bboxes": label.bboxes[order],
    "gt_RTs": rts[order],
    "gt_scales": label.sizes[order],
    "gt_handle_visibility": np.array([1, 0])[order],
    "pred_class_ids": np.array([6, 2, 1]),
    "pred_bboxes": np.stack([*label.bboxes, [0, 100, 2, 105]]),
    "pred_scores": np.array([0.9, 0.8, 0.3], np.float32),
    "pred_masks": np.stack([*masks, spurious], -1).astype(bool),
  }
  camera = truth[("camera", "val/00000/0000")]["label"]
  camera_results = {
    "image_path": "data/camera/val/00000/0000",
    "gt_class_ids": camera.class_ids,
    "gt_bboxes": camera.bboxes,
    "gt_RTs": np.eye(4)[None],
    "gt_scales": camera.sizes,
    "gt_handle_visibility": np.ones(1),
  }
  for name, data in (
    ("REAL275/results_test_scene_1_0000.pkl", results),
    ("CAMERA25/results_val_00000_0000.pkl", camera_results),
  ):
    path = os.path.join(root, "segmentation_results", name)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as f:
      pickle.dump(data, f)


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
  record = nocs.detection_record(image, 1)
  np.testing.assert_array_equal(record.rotation, np.eye(3))
  assert record.category == 1 and record.symmetric and record.depth is image.depth
  with pytest.raises(ValueError, match="scene_1/0000"):
    nocs.detection_record(image, 2)
  assert source.skips.counts() == {"detection without enough depth pixels": 1}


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
    _write_png(prefix + "_depth.png", np.zeros((H, W), np.uint8))
    expected = "unsupported depth image .*0000_depth.png"
  elif damage == "size":
    _write_png(prefix + "_depth.png", np.zeros((H // 2, W), np.uint16))
    expected = "0000_depth.png is 640x240"
  else:
    _write_png(prefix + "_mask.png", np.zeros((H, W + 1, 3), np.uint8))
    expected = "0000_mask.png is 641x480"
  with pytest.raises(ValueError, match=expected):
    nocs.NocsTrainSource(broken, "real")[0]


def test_empty_and_depthless_masks_are_counted_skips(broken):
  prefix = os.path.join(broken, "real/train/scene_1/0000")
  depth = cv2.imread(prefix + "_depth.png", cv2.IMREAD_UNCHANGED)
  mask = cv2.imread(prefix + "_mask.png")
  depth[mask[..., 2] == 1] = 0
  _write_png(prefix + "_depth.png", depth)
  source = nocs.NocsTrainSource(broken, "real")
  assert source[0] is None
  mask[..., 2] = 255
  _write_png(prefix + "_mask.png", mask)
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
  assert source.skips.counts() == {"no label file": 2, "label without instances": 1}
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
  _write_png(str(tmp_path / "d.png"), coded)
  np.testing.assert_allclose(
    images.load_depth(str(tmp_path / "d.png")), [[0, 1e-3, 0.255], [0.256, 4.0, 0]], rtol=1e-6
  )


def _generator_missing():
  """Why the synthetic generator cannot run ('' if it can)."""
  try:
    if importlib.util.find_spec("sphere_jax.data.synthetic.__main__") is None:
      return "synthetic generator not written yet"
  except Exception as e:  # the package exists but does not import (yet)
    return f"synthetic generator does not import: {e!r}"
  return ""


GENERATOR_MISSING = _generator_missing()


def run_synthetic_generator(root):
  """Two train images and one test image from the synthetic generator's command line."""
  command = [sys.executable, "-m", "sphere_jax.data.synthetic", "--out", root, "--train", "2"]
  command += ["--test", "1", "--workers", "1", "--train-models", "1", "--val-models", "1"]
  run = subprocess.run(command, capture_output=True, text=True)
  assert run.returncode == 0, run.stderr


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
