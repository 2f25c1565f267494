"""Readers of the NOCS datasets (CAMERA25 / REAL275) in their official on-disk layout.

Layout, keys and encodings: docs/conventions.md#nocs. `NocsTrainSource` yields one
`InstanceRecord` per annotated instance of the `*_label.pkl` files (written by
`python -m sphere_jax.cli.prepare`); `NocsTestSource` yields one `detections.TestImage` (the
type HouseCat6D's reader shares) per segmentation-results pickle, with the detections to
estimate and the ground truth block the result pickles carry. Both are random access and
picklable, for grain `MapDataset` workers: they hold paths and small index arrays and open
image files only in `__getitem__`.
"""

import glob
import logging
import os

import numpy as np

from sphere_jax import config
from sphere_jax.data import sample as sample_lib
from sphere_jax.data.formats import images, labels
from sphere_jax.data.formats.detections import TestImage, valid_detections
from sphere_jax.data.formats.instance_table import InstanceTable, TableSource
from sphere_jax.data.formats.labels import NocsLabel as NocsLabel
from sphere_jax.data.formats.labels import write_label as write_label
from sphere_jax.data.skips import SkipLog
from sphere_jax.data.types import InstanceRecord, WindowInstance

# (fx, fy, cx, cy) of the two NOCS cameras.
CAMERA_INTRINSICS = np.array([577.5, 577.5, 319.5, 239.5], np.float32)
REAL_INTRINSICS = np.array([591.0125, 590.16775, 322.525, 244.11084], np.float32)
CATEGORIES = config.NOCS_CATEGORIES  # 0-based here; the files store class_id = index + 1
SYMMETRIC_IDS = frozenset(CATEGORIES.index(name) for name in config.NOCS_SYMMETRIC)
# CAMERA train mug whose model is broken; every predecessor drops it.
BAD_MODEL_ID = "b9be7cfe653740eb7633a2dd89cec754"
# GT instances of a results pickle match `_mask.png` instances of the same class whose box
# differs by at most this many pixels in total (SPD's `annotate_test_data` rule).
BBOX_MATCH_TOLERANCE = 5


def intrinsics_for(source: str) -> np.ndarray:
  """(4,) float32 (fx, fy, cx, cy) of 'camera' or 'real'."""
  if source not in ("camera", "real"):
    raise ValueError(f"source must be 'camera' or 'real', got {source!r}")
  return (CAMERA_INTRINSICS if source == "camera" else REAL_INTRINSICS).copy()


def read_label(path: str) -> NocsLabel:
  """Reads and checks a `*_label.pkl` (`labels.read_label`); errors name the file and field."""
  return labels.read_label(path, len(CATEGORIES))


def read_list(path: str) -> list[str]:
  """Lines of an image list file (e.g. 'train/00000/0000')."""
  if not os.path.isfile(path):
    raise FileNotFoundError(
      f"missing list file {path}; run `python -m sphere_jax.cli.prepare --root ROOT`"
    )
  with open(path) as f:
    return [line.strip() for line in f if line.strip()]


class NocsTrainSource(TableSource):
  """Annotated instances of CAMERA or REAL images, one `InstanceRecord` per instance.

  The constructor reads the list file and every listed `*_label.pkl` (never an image), so
  indexing costs one small pickle per image. `__getitem__` returns None, and logs the file
  in `skips`, for an instance whose mask is empty or has no valid depth; grain's
  `MapDataset.filter(lambda r: r is not None)` drops those.

  Args:
    root: dataset root holding camera/, real/, camera_full_depths/, obj_models/...
    source: 'camera' or 'real'.
    list_file: image list, absolute or relative to root/<source>; default 'train_list.txt'
      (the valid images `prepare` wrote).
    use_composed_depth: CAMERA only: read camera_full_depths/<split>/..._composed.png (object
      depth composed onto a real background) when that folder exists for every listed
      split; `depth_source` says which depth is used. A listed composed file that is then
      missing is an error, never a silent fall back (VI-Net's fall-back: docs/conventions.md#nocs).
    fill_holes: run `images.fill_missing` on every depth image (REAL275 in the predecessors).
    min_valid_pixels: an instance needs this many mask pixels with depth.
    windows: items are `WindowInstance`s (the training pipeline's, and the record writer's,
      fast path: only the crop window is converted, the same samples bit for bit), not
      whole-image `InstanceRecord`s. Consecutive instances of one image decode it once.
    skip_bad_labels: train on the other images when label files cannot train (`bad_labels`
      lists them); default: labels.BadLabels naming every one of them.
  """

  def __init__(
    self,
    root: str,
    source: str = "camera",
    list_file: str | None = None,
    use_composed_depth: bool = True,
    fill_holes: bool = False,
    min_valid_pixels: int = 1,
    windows: bool = False,
    skip_bad_labels: bool = False,
  ):
    self.windows = windows
    self._last = None  # (image position, RawFrame, filled depth or None, index): last decoded
    self.root = os.path.abspath(root)
    self.source = source
    self.intrinsics = intrinsics_for(source)
    self.fill_holes = fill_holes
    self.min_valid_pixels = min_valid_pixels
    self.skips = SkipLog()
    list_path = os.path.join(self.root, source, list_file or "train_list.txt")
    entries = read_list(list_path)
    splits = sorted({entry.split("/")[0] for entry in entries})
    composed_dirs = [os.path.join(self.root, "camera_full_depths", s) for s in splits]
    self.depth_source = (
      "composed"
      if source == "camera" and use_composed_depth and all(map(os.path.isdir, composed_dirs))
      else "raw"
    )
    self.entries: list[str] = []
    self.bad_labels: list[str] = []  # every label file that cannot train, with the reason
    self.repaired: list[str] = []  # rotations re-orthonormalised ('path (instance i)')
    rows = []
    for entry in entries:
      prefix = os.path.join(self.root, source, entry)
      label_path = prefix + "_label.pkl"
      if not os.path.isfile(label_path):
        self.skips.add("no label file", label_path)
        continue
      if not os.path.isfile(prefix + "_color.png"):
        raise FileNotFoundError(f"label {label_path} has no image {prefix}_color.png")
      try:  # every label is checked before training: all bad files reported at once
        label = labels.read_label(label_path, len(CATEGORIES), self.repaired)
      except ValueError as e:
        self.bad_labels.append(str(e))
        self.skips.add("bad label file (--skip_bad_labels)", label_path)
        continue
      if len(label.instance_ids) == 0:
        self.skips.add("label without instances", label_path)
        continue
      rows.append(label)
      self.entries.append(entry)
    labels.check_all(self.bad_labels, list_path, skip=skip_bad_labels)
    if self.skips:
      logging.warning("NocsTrainSource(%s): skipped\n%s", list_path, self.skips.summary())
    if not rows:
      raise ValueError(f"no annotated instances in the images of {list_path}")
    self._table = InstanceTable.from_labels(rows)

  def prefix(self, index: int) -> str:
    """File prefix (without '_color.png') of instance `index`'s image."""
    return os.path.join(self.root, self.source, self.entries[self._table.image[index]])

  def depth_path(self, index: int) -> str:
    entry = self.entries[self._table.image[index]]
    if self.depth_source == "composed":
      return os.path.join(self.root, "camera_full_depths", entry + "_composed.png")
    return os.path.join(self.root, self.source, entry + "_depth.png")

  def __getstate__(self):
    return {**self.__dict__, "_last": None}  # a worker decodes its own images

  def _raw(self, index: int) -> tuple[images.RawFrame, np.ndarray | None]:
    """The decoded files of instance `index`'s image (and its filled depth), decoded once for
    consecutive other instances of one image (the record writer visits them in order); the
    same instance asked again is read again (its files may have changed)."""
    image = int(self._table.image[index])
    if self._last is None or self._last[0] != image or self._last[3] == index:
      prefix = self.prefix(index)
      depth_path = self.depth_path(index)
      raw = images.read_frame(prefix + "_color.png", depth_path, prefix + "_mask.png")
      filled = None
      if self.fill_holes:
        filled = images.fill_missing(images.depth_metres(raw.depth, depth_path))
      self._last = (image, raw, filled, index)
    self._last = (*self._last[:3], index)
    return self._last[1], self._last[2]

  def __getitem__(self, index: int) -> InstanceRecord | WindowInstance | None:
    index = self._checked(index)
    if self.windows:
      window = self._window(index)
      if window is not None:
        return window
    prefix = self.prefix(index)
    raw, filled = self._raw(index)
    if filled is None:
      depth = images.depth_metres(raw.depth, self.depth_path(index))
    else:
      depth = filled.copy()  # every record owns its arrays
    ids = images.mask_ids(raw.mask, prefix + "_mask.png")
    frame = images.Frame(np.ascontiguousarray(raw.bgr[:, :, ::-1]), depth, ids)
    mask = images.instance_mask(
      frame,
      int(self._table.instance_id[index]),
      prefix + "_mask.png",
      self.skips,
      self.min_valid_pixels,
    )
    if mask is None:
      return None
    images.check_object_depth(frame.depth, mask, self.depth_path(index))
    return self._table.record(
      index,
      source=prefix,
      rgb=frame.rgb,
      depth=frame.depth,
      mask=mask,
      intrinsics=self.intrinsics,
      symmetric_ids=SYMMETRIC_IDS,
    )

  def _window(self, index: int) -> WindowInstance | None:
    """Instance `index` from its crop window alone, or None to let the whole image decide.

    The window's pixels are converted exactly as `__getitem__` converts the whole image (each
    conversion is per pixel, the hole filling runs on the whole depth), so `sample_window` of
    this equals `sample_instance` of the whole image's record. When fewer than
    `min_valid_pixels` (at least one) mask pixels inside the window have depth, pixels outside
    it may still keep the instance: None, and `__getitem__` reads the whole image.
    """
    raw, filled = self._raw(index)
    height, width = raw.bgr.shape[:2]
    bbox = self._table.bbox[index]
    rmin, rmax, cmin, cmax = sample_lib.crop_window(bbox, height, width)
    rows, cols = slice(rmin, rmax), slice(cmin, cmax)
    if filled is None:
      depth = images.depth_metres(raw.depth[rows, cols], self.depth_path(index))
    else:
      depth = filled[rows, cols]
    prefix = self.prefix(index)
    mask = images.mask_ids(raw.mask[rows, cols], prefix + "_mask.png") == int(
      self._table.instance_id[index]
    )
    if np.count_nonzero(mask & (depth > 0)) < max(self.min_valid_pixels, 1):
      return None
    mask_index = np.flatnonzero(mask)
    fx, fy, cx, cy = (float(c) for c in self.intrinsics)
    category = int(self._table.category[index])
    return WindowInstance(
      source=prefix,
      rgb=np.ascontiguousarray(raw.bgr[rows, cols, ::-1]),
      mask_index=mask_index,
      mask_depth=np.ascontiguousarray(depth).reshape(-1)[mask_index],
      crop=None,
      intrinsics=np.array([fx, fy, cx - cmin, cy - rmin]),  # float64, exact: records' rule
      bbox=(bbox - np.array([rmin, cmin, rmin, cmin])).astype(np.int32),
      category=category,
      rotation=self._table.rotation[index].copy(),
      translation=self._table.translation[index].copy(),
      size=self._table.size[index].copy(),
      symmetric=category in SYMMETRIC_IDS,
      handle_visible=bool(self._table.handle_visible[index]),
    )


def match_gt_instances(
  meta: list[images.MetaLine],
  instance_ids: np.ndarray,
  gt_class_ids: np.ndarray,
  gt_bboxes: np.ndarray,
) -> list[np.ndarray | None]:
  """Masks (H, W) bool of the `_mask.png` instance matching each GT entry, None if none.

  Matching as SPD's `annotate_test_data`: same class, box within BBOX_MATCH_TOLERANCE.
  """
  candidates = []
  present = set(np.unique(instance_ids).tolist())
  for line in meta:
    if line.class_id > 0 and line.instance_id in present:
      mask = instance_ids == line.instance_id
      candidates.append((line.class_id, images.bbox_of_mask(mask), mask))
  used: set[int] = set()
  matches = []
  for cls, box in zip(gt_class_ids, gt_bboxes):
    found = None
    for i, (cand_cls, cand_box, mask) in enumerate(candidates):
      close = np.abs(cand_box.astype(np.int64) - box).sum() <= BBOX_MATCH_TOLERANCE
      if i not in used and cand_cls == cls and close:
        used.add(i)
        found = mask
        break
    matches.append(found)
  return matches


class NocsTestSource:
  """CAMERA25 / REAL275 test images, one `TestImage` per segmentation-results pickle.

  Args:
    root: dataset root (the image paths in the pickles, minus their 'data/' prefix, are
      resolved under it).
    dataset: 'CAMERA25' (camera intrinsics) or 'REAL275' (real intrinsics).
    masks: 'mrcnn': the pickles' Mask R-CNN detections (pred_* keys; 'pred_mask' as DPDN's
      unsupervised files accepted); 'gt': the ground truth instances, masks from `_mask.png`
      matched to gt_class_ids/gt_bboxes, scores 1; detection j is GT instance j, and one
      without a matching mask gets an empty mask (not `valid`, a counted skip).
    results_dir: folder of results_*.pkl, absolute or relative to root/segmentation_results
      (e.g. DPDN's 'test_trainedwithMask'); default root/segmentation_results/<dataset>.
    fill_holes: run `images.fill_missing` on the depth.
    use_composed_depth: CAMERA25 only: read camera_full_depths/<path>_composed.png for each
      camera/<path> image, when root/camera_full_depths/val exists (Leeiieeo/AG-Pose
      `provider/nocs_dataset.py` `TestDataset`: `load_composed_depth`); a composed file that is
      then missing is an error. `depth_source` says which depth is used.
  """

  def __init__(
    self,
    root: str,
    dataset: str = "REAL275",
    masks: str = "gt",
    results_dir: str | None = None,
    fill_holes: bool = False,
    use_composed_depth: bool = False,
  ):
    if dataset not in ("CAMERA25", "REAL275"):
      raise ValueError(f"dataset must be 'CAMERA25' or 'REAL275', got {dataset!r}")
    if masks not in ("gt", "mrcnn"):
      raise ValueError(f"masks must be 'gt' or 'mrcnn', got {masks!r}")
    self.root = os.path.abspath(root)
    self.masks = masks
    self.fill_holes = fill_holes
    self.intrinsics = intrinsics_for("camera" if dataset == "CAMERA25" else "real")
    self.results_dir = os.path.join(self.root, "segmentation_results", results_dir or dataset)
    self.files = sorted(glob.glob(os.path.join(self.results_dir, "results_*.pkl")))
    if not self.files:
      raise FileNotFoundError(f"no results_*.pkl in {self.results_dir}")
    self.skips = SkipLog()
    composed = os.path.isdir(os.path.join(self.root, "camera_full_depths", "val"))
    use = use_composed_depth and dataset == "CAMERA25" and composed
    self.depth_source = "composed" if use else "raw"

  def __len__(self) -> int:
    return len(self.files)

  def depth_path(self, image_path: str) -> str:
    """The depth file of a results pickle's image path (without 'data/')."""
    if self.depth_source == "composed" and image_path.startswith("camera/"):
      rest = image_path[len("camera/") :]
      return os.path.join(self.root, "camera_full_depths", rest + "_composed.png")
    return os.path.join(self.root, image_path + "_depth.png")

  def _read_results(self, path: str) -> dict:
    needed = ["image_path", "gt_class_ids", "gt_bboxes", "gt_RTs", "gt_scales"]
    if self.masks == "mrcnn":
      needed += ["pred_class_ids", "pred_bboxes", "pred_scores"]
    return labels.load_dict(path, "results file", tuple(needed))

  def __getitem__(self, index: int) -> TestImage:
    path = self.files[int(index)]
    data = self._read_results(path)
    image_path = labels.text(data, "image_path", path)
    image_path = image_path[5:] if image_path.startswith("data/") else image_path
    prefix = os.path.join(self.root, image_path)
    mask_path = prefix + "_mask.png" if self.masks == "gt" else None  # mrcnn: not needed
    frame = images.load_frame(
      prefix + "_color.png", self.depth_path(image_path), mask_path, self.fill_holes
    )
    height, width = frame.depth.shape
    m = np.size(data["gt_class_ids"])
    gt_class_ids = labels.field(data, "gt_class_ids", path, np.int32, (m,))
    gt_bboxes = labels.field(data, "gt_bboxes", path, np.int32, (m, 4))
    gt_rts = labels.field(data, "gt_RTs", path, np.float32, (m, 4, 4))
    gt_scales = labels.field(data, "gt_scales", path, np.float32, (m, 3))
    labels.check_class_ids(path, "gt_class_ids", gt_class_ids, len(CATEGORIES))
    labels.check_boxes(path, "gt_bboxes", gt_bboxes)
    labels.check_poses(path, "gt_RTs", gt_rts)
    labels.check_finite(path, gt_scales=gt_scales)
    if self.masks == "gt":
      matched = match_gt_instances(
        images.read_meta(prefix + "_meta.txt"), frame.instance_ids, gt_class_ids, gt_bboxes
      )
      # Detection j stays GT instance j: an unmatched one gets an empty (invalid) mask.
      det_masks = np.zeros((m, height, width), bool)
      unmatched = np.array([mask is None for mask in matched], bool)
      for j, mask in enumerate(matched):
        if mask is None:
          self.skips.add("GT instance without a matching mask", f"{prefix}_mask.png (gt {j})")
        else:
          det_masks[j] = mask
      class_ids = gt_class_ids - 1
      bboxes = gt_bboxes
      scores = np.ones(m, np.float32)
    else:
      k = np.size(data["pred_class_ids"])
      class_ids = labels.field(data, "pred_class_ids", path, np.int32, (k,))
      labels.check_class_ids(path, "pred_class_ids", class_ids, len(CATEGORIES))
      class_ids = class_ids - 1
      unmatched = np.zeros(k, bool)
      raw_masks = data.get("pred_masks", data.get("pred_mask"))
      if raw_masks is None:
        raise ValueError(f"results file {path} has neither pred_masks nor pred_mask")
      raw_masks = np.asarray(raw_masks, bool)
      if raw_masks.ndim == 2 and k == 1:
        raw_masks = raw_masks[:, :, None]
      if raw_masks.size == 0 and k == 0:
        raw_masks = np.zeros((height, width, 0), bool)
      if raw_masks.shape != (height, width, k):
        raise ValueError(
          f"pred masks of {path} are {raw_masks.shape}; expected (H, W, K) = "
          f"{(height, width, k)} for image {prefix}_color.png"
        )
      det_masks = np.moveaxis(raw_masks, -1, 0)
      bboxes = labels.field(data, "pred_bboxes", path, np.int32, (k, 4))
      scores = labels.field(data, "pred_scores", path, np.float32, (k,))
      labels.check_finite(path, pred_scores=scores)
    valid = valid_detections(det_masks, class_ids, frame.depth, len(CATEGORIES))
    images.check_object_depth(frame.depth, det_masks[valid].any(0), self.depth_path(image_path))
    for j in np.flatnonzero(~valid & ~unmatched):
      self.skips.add("detection without enough depth pixels", f"{path} (detection {j})")
    return TestImage(
      name=os.path.basename(path),
      prefix=prefix,
      rgb=frame.rgb,
      depth=frame.depth,
      intrinsics=self.intrinsics.copy(),
      class_ids=class_ids.astype(np.int32),
      masks=det_masks,
      bboxes=bboxes,
      scores=scores,
      valid=valid,
      symmetric=np.isin(class_ids, list(SYMMETRIC_IDS)),
      gt_class_ids=gt_class_ids,
      gt_bboxes=gt_bboxes,
      gt_RTs=gt_rts,
      gt_scales=gt_scales,
      gt_handle_visibility=labels.field(
        data, "gt_handle_visibility", path, np.int32, (m,), np.ones(m)
      ),
    )
