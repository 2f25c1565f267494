"""A hand-made NOCS dataset in the official layout, for the reader, prepare and eval tests.

`build_nocs_fixture` renders boxes of known pose by ray casting and writes every file the way
the official release encodes it (BGR colour, 3-channel or uint16 depth, 3-channel mask with
255 background, BGR NOCS map with z flipped, meta, label pickle, list files,
segmentation-results pickles), and returns the encoded truth to check reader outputs against.
`render_boxes` is reused by the HouseCat6D tests, `run_synthetic_generator` by the prepare tests.
"""

import importlib.util
import os
import pickle
import subprocess
import sys
from typing import NamedTuple

import cv2
import numpy as np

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


def write_png(path, array):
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
  write_png(prefix + "_color.png", rgb[..., ::-1])
  mm = np.round(z * 1000).astype(np.int64)
  if encoded_depth:  # CAMERA: G * 256 + R, background 32001
    coded = np.where(mm > 0, mm, images.ENCODED_DEPTH_BACKGROUND)
    depth = np.zeros((H, W, 3), np.uint8)
    depth[..., 1], depth[..., 2] = coded // 256, coded % 256
  else:  # REAL: uint16 millimetres, a background plane with a hole
    depth = np.where(mm > 0, mm, REAL_BACKGROUND_MM).astype(np.uint16)
    depth[200:220, 20:40] = 0
  write_png(prefix + "_depth.png", depth)
  if composed:
    full = np.where(mm > 0, mm, COMPOSED_BACKGROUND_MM).astype(np.uint16)
    write_png(os.path.join(root, "camera_full_depths", entry + "_composed.png"), full)
  mask = np.zeros((H, W, 3), np.uint8)
  mask[..., 0], mask[..., 1], mask[..., 2] = 7, 128, ids  # only channel 2 is the id
  write_png(prefix + "_mask.png", mask)
  coord = np.round(np.clip(nocs_map, 0, 1) * 255).astype(np.uint8)
  coord_bgr = np.stack([255 - coord[..., 2], coord[..., 1], coord[..., 0]], -1)
  coord_bgr[ids == 255] = 0
  write_png(prefix + "_coord.png", coord_bgr)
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


def _generator_missing():
  """Why the synthetic generator cannot run ('' if it can)."""
  try:
    if importlib.util.find_spec("sphere_jax.cli.synthetic") is None:
      return "synthetic generator not written yet"
  except Exception as e:  # the package exists but does not import (yet)
    return f"synthetic generator does not import: {e!r}"
  return ""


GENERATOR_MISSING = _generator_missing()


def run_synthetic_generator(root):
  """Two train images and one test image from the synthetic generator's command line."""
  command = [sys.executable, "-m", "sphere_jax.cli.synthetic", "--out", root, "--train", "2"]
  command += ["--test", "1", "--workers", "1", "--train_models", "1", "--val_models", "1"]
  run = subprocess.run(command, capture_output=True, text=True)
  assert run.returncode == 0, run.stderr
