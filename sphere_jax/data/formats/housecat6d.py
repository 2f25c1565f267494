"""Readers of HouseCat6D scene folders (docs/conventions.md#housecat6d; AG-Pose's loaders).

Each scene folder holds rgb/NNNNNN.png (1096x852), depth/NNNNNN.png (uint16 mm),
instance/NNNNNN.png (instance id in channel 2), labels/NNNNNN_label.pkl, a per-scene
intrinsics.txt (3x3) and meta.txt. Training scenes are `scene*`, test scenes
`test_scene*`. Labels carry `gt_scales`, the absolute metric box dims; there is no separate
NOCS scale. At test time AG-Pose uses the GT masks and classes as detections with score 1,
and so does `HouseCat6DTestSource`. The same `InstanceRecord` / `TestImage` types as the
NOCS readers.
"""

import glob
import logging
import os

import numpy as np

from sphere_jax import config
from sphere_jax.data.formats import images, labels
from sphere_jax.data.formats.detections import TestImage, valid_detections
from sphere_jax.data.formats.instance_table import InstanceTable, TableSource
from sphere_jax.data.formats.nocs import NocsLabel
from sphere_jax.data.skips import SkipLog
from sphere_jax.data.types import InstanceRecord

CATEGORIES = config.HOUSECAT6D_CATEGORIES  # 0-based; files store class_id = index + 1
SYMMETRIC_IDS = frozenset(CATEGORIES.index(name) for name in config.HOUSECAT6D_SYMMETRIC)
IMAGE_SIZE = (852, 1096)  # (H, W) of the official images; the readers accept any one size
_KEYS = ("instance_ids", "class_ids", "bboxes", "rotations", "translations", "gt_scales")


def read_intrinsics(path: str) -> np.ndarray:
  """(4,) float32 (fx, fy, cx, cy) from a scene's 3x3 intrinsics.txt; finite, fx, fy > 0."""
  if not os.path.isfile(path):
    raise FileNotFoundError(f"missing file: {path}")
  try:
    k = np.loadtxt(path).reshape(3, 3)
  except ValueError as e:
    raise ValueError(f"intrinsics {path} is not a 3x3 matrix: {e}") from e
  return labels.check_intrinsics(path, [k[0, 0], k[1, 1], k[0, 2], k[1, 2]])


def read_label(path: str, repairs: list[str] | None = None) -> NocsLabel:
  """Reads a HouseCat6D `_label.pkl` as a `NocsLabel`: scale = ||gt_scales||, size = dims/scale.

  So scale * size is the metric box and [scale R | t] is the gt_RTs AG-Pose evaluates. A
  rotation within `labels.REPAIR_ATOL` of orthonormal is re-orthonormalised, noted in `repairs`.
  """
  raw = labels.load_dict(path, "label file", _KEYS)
  try:
    n = len(raw["instance_ids"])
  except TypeError:
    raise ValueError(f"{path}: field 'instance_ids' is not a sequence") from None
  dims = labels.field(raw, "gt_scales", path, np.float32, (n, 3))
  labels.check_finite(path, gt_scales=dims)
  scales = np.linalg.norm(dims, axis=1)
  if np.any(scales <= 0):
    i = int(np.flatnonzero(scales <= 0)[0])
    raise ValueError(f"{path}: gt_scales of instance {i} is zero")
  label = NocsLabel(
    class_ids=labels.field(raw, "class_ids", path, np.int32, (n,)),
    bboxes=labels.field(raw, "bboxes", path, np.int32, (n, 4)),
    scales=scales,
    sizes=dims / scales[:, None],
    rotations=labels.field(raw, "rotations", path, np.float32, (n, 3, 3)),
    translations=labels.field(raw, "translations", path, np.float32, (n, 3)),
    instance_ids=labels.field(raw, "instance_ids", path, np.int32, (n,)),
    model_list=[""] * n,
    handle_visibility=np.ones(n, bool),
  )
  label = labels.repaired(path, label, repairs)
  labels.check_label(path, label, len(CATEGORIES))
  return label


def scene_folders(root: str, pattern: str) -> list[str]:
  """The scene folders (holding rgb/) matching `pattern` under root, sorted, one level deeper
  too: third-party scripts group the scenes as `scene1-10/scene01`. A matching folder that is
  neither a scene nor holds scenes is an error naming it (it used to be skipped silently)."""
  scenes = []
  for folder in sorted(d for d in glob.glob(os.path.join(root, pattern)) if os.path.isdir(d)):
    if os.path.isdir(os.path.join(folder, "rgb")):
      scenes.append(folder)
      continue
    nested = sorted(glob.glob(os.path.join(folder, pattern)))
    nested = [d for d in nested if os.path.isdir(os.path.join(d, "rgb"))]
    if not nested:
      raise FileNotFoundError(
        f"{folder} matches the scene pattern {pattern!r} but is no scene folder (no rgb/) and "
        f"holds none one level deeper ({folder}/{pattern}/rgb/); move it, or point data.root "
        "at the folder of the scenes"
      )
    scenes += nested
  return scenes


def _scene_images(root: str, pattern: str) -> list[tuple[str, str]]:
  """Sorted (scene dir, image id) pairs of the scenes matching `pattern` under root."""
  scenes = scene_folders(root, pattern)
  pairs = []
  for scene in scenes:
    for path in sorted(glob.glob(os.path.join(scene, "rgb", "*.png"))):
      pairs.append((scene, os.path.splitext(os.path.basename(path))[0]))
  if not pairs:
    raise FileNotFoundError(f"no {pattern}/rgb/*.png images under {root}")
  return pairs


def _paths(scene: str, image: str) -> tuple[str, str, str, str]:
  return (
    os.path.join(scene, "rgb", image + ".png"),
    os.path.join(scene, "depth", image + ".png"),
    os.path.join(scene, "instance", image + ".png"),
    os.path.join(scene, "labels", image + "_label.pkl"),
  )


class HouseCat6DTrainSource(TableSource):
  """Annotated instances of the HouseCat6D training scenes, one `InstanceRecord` each.

  Args:
    root: folder holding the scene folders.
    scenes: glob of the scene folder names ('scene*': training scenes, sorted).
    fill_holes: `images.fill_missing` on the depth (AG-Pose always fills HouseCat6D depth).
    min_valid_pixels: an instance needs this many mask pixels with depth, else
      `__getitem__` returns None and logs the file in `skips`.
    skip_bad_labels: train on the other images when label files cannot train (`bad_labels`
      lists them); default: labels.BadLabels naming every one of them.
  """

  def __init__(
    self,
    root: str,
    scenes: str = "scene*",
    fill_holes: bool = True,
    min_valid_pixels: int = 1,
    skip_bad_labels: bool = False,
  ):
    self.root = os.path.abspath(root)
    self.fill_holes = fill_holes
    self.min_valid_pixels = min_valid_pixels
    self.skips = SkipLog()
    self.images: list[tuple[str, str]] = []
    self.bad_labels: list[str] = []  # every label file that cannot train, with the reason
    self.repaired: list[str] = []  # rotations re-orthonormalised ('path (instance i)')
    scene_intrinsics: dict[str, np.ndarray] = {}
    rows = []
    for scene, image in _scene_images(self.root, scenes):
      color_path, _, _, label_path = _paths(scene, image)
      if not os.path.isfile(label_path):
        self.skips.add("no label file", label_path)
        continue
      try:  # every label is checked before training: all bad files reported at once
        label = read_label(label_path, self.repaired)
      except ValueError as e:
        self.bad_labels.append(str(e))
        self.skips.add("bad label file (--skip_bad_labels)", label_path)
        continue
      if len(label.instance_ids) == 0:
        self.skips.add("label without instances", label_path)
        continue
      if scene not in scene_intrinsics:
        scene_intrinsics[scene] = read_intrinsics(os.path.join(scene, "intrinsics.txt"))
      rows.append(label)
      self.images.append((scene, image))
    labels.check_all(self.bad_labels, f"{root}/{scenes}", skip=skip_bad_labels)
    if self.skips:
      logging.warning("HouseCat6DTrainSource(%s): skipped\n%s", root, self.skips.summary())
    if not rows:
      raise ValueError(f"no annotated instances in {root}/{scenes}")
    self._intrinsics = np.stack([scene_intrinsics[scene] for scene, _ in self.images])
    # HouseCat6D has no handle flag (its labels read as all visible; cup is simply asymmetric).
    self._table = InstanceTable.from_labels(rows)

  def __getitem__(self, index: int) -> InstanceRecord | None:
    index = self._checked(index)
    image_index = self._table.image[index]
    color_path, depth_path, mask_path, _ = _paths(*self.images[image_index])
    frame = images.load_frame(color_path, depth_path, mask_path, self.fill_holes)
    mask = images.instance_mask(
      frame, int(self._table.instance_id[index]), mask_path, self.skips, self.min_valid_pixels
    )
    if mask is None:
      return None
    images.check_object_depth(frame.depth, mask, depth_path)
    return self._table.record(
      index,
      source=color_path,
      rgb=frame.rgb,
      depth=frame.depth,
      mask=mask,
      intrinsics=self._intrinsics[image_index],
      symmetric_ids=SYMMETRIC_IDS,
    )


class HouseCat6DTestSource:
  """HouseCat6D test images, one `TestImage` each, GT masks and classes as detections.

  Images without a label file are skipped (counted in `skips`) at construction. The
  result name of each image is '<scene>/<NNNNNN>.pkl', AG-Pose's per-scene layout.

  Args:
    root: folder holding the scene folders.
    scenes: glob of the test scene folder names.
    fill_holes: `images.fill_missing` on the depth (AG-Pose fills test depth too).
  """

  def __init__(self, root: str, scenes: str = "test_scene*", fill_holes: bool = True):
    self.root = os.path.abspath(root)
    self.fill_holes = fill_holes
    self.skips = SkipLog()
    self.images = []
    self.repaired: list[str] = []
    bad = []
    for scene, image in _scene_images(self.root, scenes):
      label_path = _paths(scene, image)[3]
      if not os.path.isfile(label_path):
        self.skips.add("no label file", label_path)
        continue
      try:  # all of them now: a bad one is named with every other, not at its image
        read_label(label_path, self.repaired)
      except ValueError as e:
        bad.append(str(e))
      self.images.append((scene, image))
    labels.check_all(bad, f"{root}/{scenes}", skip=False, skippable=False)
    if not self.images:
      raise ValueError(f"no labelled test images in {root}/{scenes}")

  def __len__(self) -> int:
    return len(self.images)

  def __getitem__(self, index: int) -> TestImage:
    scene, image = self.images[int(index)]
    color_path, depth_path, mask_path, label_path = _paths(scene, image)
    label = read_label(label_path)
    frame = images.load_frame(color_path, depth_path, mask_path, self.fill_holes)
    masks = frame.instance_ids[None] == label.instance_ids[:, None, None]
    class_ids = label.class_ids - 1
    valid = valid_detections(masks, class_ids, frame.depth, len(CATEGORIES))
    images.check_object_depth(frame.depth, masks[valid].any(0), depth_path)
    for j in np.flatnonzero(~valid):
      self.skips.add("detection without enough depth pixels", f"{mask_path} (instance {j})")
    n = len(class_ids)
    rts = np.tile(np.eye(4, dtype=np.float32), (n, 1, 1))
    rts[:, :3, :3] = label.scales[:, None, None] * label.rotations
    rts[:, :3, 3] = label.translations
    return TestImage(
      name=f"{os.path.basename(scene)}/{image}.pkl",
      prefix=color_path,
      rgb=frame.rgb,
      depth=frame.depth,
      intrinsics=read_intrinsics(os.path.join(scene, "intrinsics.txt")),
      class_ids=class_ids,
      masks=masks,
      bboxes=label.bboxes,
      scores=np.ones(n, np.float32),
      valid=valid,
      symmetric=np.isin(class_ids, list(SYMMETRIC_IDS)),
      gt_class_ids=label.class_ids,
      gt_bboxes=label.bboxes,
      gt_RTs=rts,
      gt_scales=label.sizes.astype(np.float32),
      gt_handle_visibility=np.ones(n, np.int32),
    )
