"""The instance masks `predict.py` reads, in the three forms detections come in.

* An id PNG, the official NOCS `*_mask.png` (HouseCat6D's `instance/*.png` alike): each pixel
  holds an instance id, 255 where there is no object (`images.load_mask` reads channel 2, as the
  dataset readers). A PNG whose only values are {0, 1} or {0, 255}, with no class file beside
  it, is a single binary mask: one object, the non-zero pixels, its class from `--classes`. An
  image with more than `MAX_INSTANCE_IDS` values (or values above 255) is refused: a depth or
  colour image, not a mask. Each instance's class comes from the NOCS `*_meta.txt` (`inst class ...`
  lines, 1-based classes, 0 marking distractors) or HouseCat6D's `labels/*_label.pkl`
  (instance_ids, class_ids); their instances absent from the PNG are skipped, as fully
  occluded, but a file none of whose objects is in the PNG is an error; or from
  `--classes` (one per instance in increasing id order, or one for all), which wins where both
  exist.
* A folder of binary mask PNGs: one instance per image file (any non-zero pixel), in file name
  order; classes from `--classes`. A file with more than `MAX_BINARY_VALUES` values is refused.
* A segmentation-results pickle (the NOCS / DPDN `results_*.pkl`): `pred_class_ids` (1-based),
  `pred_masks` (H, W, K) (DPDN's `pred_mask` accepted), `pred_scores`, `pred_bboxes`; read only
  through the restricted unpickler (`labels.load_dict`). Its `gt_*` keys, where present, are
  copied to the result pickle so the output can be scored as `evaluate.py --results` does.
"""

import os
from typing import NamedTuple

import cv2
import numpy as np

from sphere_jax.data.formats import housecat6d, images, labels
from sphere_jax.predict.inputs import IMAGE_EXTENSIONS, mask_kind

_GT_KEYS = ("gt_class_ids", "gt_bboxes", "gt_RTs", "gt_scales")


class Instances(NamedTuple):
  """The detections of one image, in the order of their source."""

  masks: np.ndarray  # (K, H, W) bool
  class_ids: np.ndarray  # (K,) int32, 0-based
  scores: np.ndarray  # (K,) float32 detection scores (1 where the masks carry none)
  bboxes: np.ndarray  # (K, 4) int32 (y1, x1, y2, x2), x2/y2 exclusive; zeros for an empty mask
  sources: tuple[str, ...]  # what each came from: 'instance 3', 'mug.png', 'detection 2'
  ground_truth: dict | None  # gt_* arrays of a results pickle, None where there are none


def read_instances(
  path: str,
  image_shape: tuple[int, int],
  num_classes: int,
  *,
  classes: np.ndarray | None = None,
  meta: str | None = None,
  rgb_path: str = "the colour image",
) -> Instances:
  """The instances of the masks at `path` for an image of `image_shape` (H, W).

  Args:
    classes: 0-based ids from `--classes`; one per instance or one for all.
    meta: a NOCS `*_meta.txt` for an id PNG (ignored where `classes` is given).
  Raises:
    ValueError / FileNotFoundError naming the file (or `--classes`) at fault.
  """
  kind = mask_kind(path)
  if kind == "pickle":
    if classes is not None:
      raise ValueError(
        f"--classes: the results pickle {path} carries its own pred_class_ids; leave --classes out"
      )
    return _read_results(path, image_shape, num_classes, rgb_path)
  if kind == "folder":
    masks, sources = _read_binary_folder(path, image_shape, rgb_path)
    if classes is None:
      raise ValueError(
        f"--masks {path} is a folder of binary masks: pass --classes (one per file, in name "
        f"order: {', '.join(sources)}; or one for all)"
      )
    ids = _broadcast(classes, len(masks), f"folder {path} holds {len(masks)} masks")
    return _instances(masks, ids, None, sources, None)
  instance_ids = images.load_mask(path)
  images.check_size(path, instance_ids, image_shape, rgb_path)
  values = np.unique(instance_ids)
  _check_id_mask(path, values)
  if meta is None and is_binary_mask(values):  # one object: the non-zero pixels
    if classes is None:
      raise ValueError(
        f"--masks {path} is a single binary mask (values {values.tolist()}): pass --classes "
        "NAME for its object (or a folder of binary masks, one per object, with --classes a,b)"
      )
    ids = _broadcast(classes, 1, f"binary mask {path} holds 1 object")
    return _instances((instance_ids != 0)[None], ids, None, ("binary mask",), None)
  present = [int(i) for i in values if i != images.MASK_BACKGROUND]
  if classes is not None:
    ids = _broadcast(classes, len(present), f"mask {path} holds instance ids {present}")
    chosen = present
  elif meta is not None:
    objects = _classes_by_instance(meta, num_classes)
    chosen = [i for i in objects if i in present]
    if objects and present and not chosen:
      # Some listed objects may be occluded (skipped); none of them visible is another image's
      # class file.
      raise ValueError(
        f"meta {meta} names instance ids {list(objects)} but mask {path} holds {present}: "
        "none is found (files of different images?)"
      )
    ids = np.asarray([objects[i] - 1 for i in chosen], np.int32)
  else:
    raise ValueError(
      f"--masks {path} holds instance ids {present} but no classes: pass --classes (one per id, "
      f"or one for all) or a class file (--meta: NOCS's {_meta_name(path)}, HouseCat6D's "
      "labels/*_label.pkl)"
    )
  masks = np.stack([instance_ids == i for i in chosen]) if chosen else _no_masks(image_shape)
  return _instances(masks, ids, None, tuple(f"instance {i}" for i in chosen), None)


# An id mask holds one value per object: NOCS and HouseCat6D scenes have a few dozen at most.
# More distinct values (or values above 255, which 8-bit id PNGs cannot hold) are another kind
# of image given as --masks: a colour photo, a depth PNG (one used to read as 301 instances).
MAX_INSTANCE_IDS = 100
# A binary mask file has 2 values; a few more are an anti-aliased edge. A photo has thousands.
MAX_BINARY_VALUES = 16


def is_binary_mask(values: np.ndarray) -> bool:
  """Whether an id PNG's distinct values are those of a single binary mask: {0, 1} or {0, 255}
  (NOCS ids start at 1 with 255 the background; a binary mask's 255 is the object)."""
  found = set(np.asarray(values).tolist())
  return len(found) == 2 and (found == {0, 1} or found == {0, 255})


def _check_id_mask(path: str, values: np.ndarray) -> None:
  if values.size and (values.max() > 255 or values.size > MAX_INSTANCE_IDS):
    raise ValueError(
      f"--masks {path} is not an instance mask: {values.size} distinct values up to "
      f"{int(values.max())} (a depth or colour image?); an id mask holds one value per object "
      f"({images.MASK_BACKGROUND} or 0 for none)"
    )


def _classes_by_instance(meta: str, num_classes: int) -> dict[int, int]:
  """{instance id: 1-based class} of a NOCS `_meta.txt` (distractors left out) or a
  HouseCat6D `_label.pkl` (read by the restricted unpickler, checked as the dataset reader)."""
  if meta.endswith(".pkl"):
    label = housecat6d.read_label(meta)
    pairs = zip(label.instance_ids.tolist(), label.class_ids.tolist())
  else:
    pairs = [(m.instance_id, m.class_id) for m in images.read_meta(meta) if m.class_id > 0]
  pairs = list(pairs)
  objects = dict(pairs)
  if len(objects) != len(pairs):
    raise ValueError(f"meta {meta} lists an instance id twice: {[i for i, _ in pairs]}")
  ids = np.asarray(list(objects.values()), np.int32)
  labels.check_class_ids(meta, "class id", ids, num_classes)
  return objects


def _meta_name(path: str) -> str:
  base = os.path.basename(path)
  return base[: -len("_mask.png")] + "_meta.txt" if base.endswith("_mask.png") else "X_meta.txt"


def _no_masks(image_shape: tuple[int, int]) -> np.ndarray:
  return np.zeros((0, *image_shape), bool)


def _broadcast(classes: np.ndarray, count: int, what: str) -> np.ndarray:
  """`--classes` for `count` instances: one per instance, or one class repeated."""
  if len(classes) == 1:
    return np.repeat(classes, count).astype(np.int32)
  if len(classes) != count:
    raise ValueError(
      f"--classes gives {len(classes)} classes but the {what}: give one per instance, or one "
      "for all"
    )
  return np.asarray(classes, np.int32)


def _boxes(masks: np.ndarray) -> np.ndarray:
  """(K, 4) int32 boxes of the masks; zeros for an empty one (it gets no pose)."""
  return np.array(
    [images.bbox_of_mask(m) if m.any() else np.zeros(4, np.int32) for m in masks], np.int32
  ).reshape(-1, 4)


def _instances(masks, class_ids, scores, sources, ground_truth, bboxes=None) -> Instances:
  k = len(masks)
  return Instances(
    masks=np.asarray(masks, bool),
    class_ids=np.asarray(class_ids, np.int32).reshape(k),
    scores=np.ones(k, np.float32) if scores is None else np.asarray(scores, np.float32),
    bboxes=_boxes(masks) if bboxes is None else np.asarray(bboxes, np.int32),
    sources=tuple(sources),
    ground_truth=ground_truth,
  )


def _read_binary_folder(
  folder: str, image_shape: tuple[int, int], rgb_path: str
) -> tuple[np.ndarray, tuple[str, ...]]:
  names = sorted(
    n
    for n in os.listdir(folder)
    if os.path.splitext(n)[1].lower() in IMAGE_EXTENSIONS
    and os.path.isfile(os.path.join(folder, n))
  )
  if not names:
    raise FileNotFoundError(f"--masks {folder}: no mask images ({', '.join(IMAGE_EXTENSIONS)})")
  masks = []
  for name in names:
    path = os.path.join(folder, name)
    raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if raw is None:
      raise ValueError(f"cannot decode mask image (corrupt or not an image): {path}")
    images.check_size(path, raw, image_shape, rgb_path)
    distinct = np.unique(raw.reshape(-1, raw.shape[2]) if raw.ndim == 3 else raw, axis=0)
    if len(distinct) > MAX_BINARY_VALUES:
      raise ValueError(
        f"--masks {path} is not a binary mask: {len(distinct)} distinct values (a colour or depth "
        "image?); each file of a mask folder marks one object with non-zero pixels"
      )
    masks.append(np.any(raw != 0, axis=-1) if raw.ndim == 3 else raw != 0)
  return np.stack(masks), tuple(names)


def _read_results(
  path: str, image_shape: tuple[int, int], num_classes: int, rgb_path: str
) -> Instances:
  """Detections of a NOCS / DPDN segmentation-results pickle (checked as the dataset reader)."""
  data = labels.load_dict(path, "segmentation results", ("pred_class_ids",))
  k = np.size(data["pred_class_ids"])
  class_ids = labels.field(data, "pred_class_ids", path, np.int32, (k,))
  labels.check_class_ids(path, "pred_class_ids", class_ids, num_classes)
  raw = data.get("pred_masks", data.get("pred_mask"))
  if raw is None:
    raise ValueError(f"segmentation results {path} have neither pred_masks nor pred_mask")
  try:
    raw = np.asarray(raw, bool)
  except (TypeError, ValueError) as e:
    raise ValueError(f"{path}: pred_masks is not an array of masks: {e}") from e
  if raw.ndim == 2 and k == 1:
    raw = raw[:, :, None]
  if raw.size == 0 and k == 0:
    raw = np.zeros((*image_shape, 0), bool)
  if raw.shape != (*image_shape, k):
    raise ValueError(
      f"pred masks of {path} are {raw.shape}; expected (H, W, K) = {(*image_shape, k)} for "
      f"{rgb_path}"
    )
  masks = np.moveaxis(raw, -1, 0)
  scores = labels.field(data, "pred_scores", path, np.float32, (k,), np.ones(k))
  labels.check_finite(path, pred_scores=scores)
  bboxes = _boxes(masks)
  if "pred_bboxes" in data:
    bboxes = labels.field(data, "pred_bboxes", path, np.int32, (k, 4))
    labels.check_boxes(path, "pred_bboxes", bboxes)
  sources = tuple(f"detection {j}" for j in range(k))
  return _instances(
    masks, class_ids - 1, scores, sources, _ground_truth(data, path, num_classes), bboxes
  )


def _ground_truth(data: dict, path: str, num_classes: int) -> dict | None:
  """The gt_* block of a results pickle, checked as `NocsTestSource` checks it; None without."""
  if not all(key in data for key in _GT_KEYS):
    return None
  m = np.size(data["gt_class_ids"])
  gt = {
    "gt_class_ids": labels.field(data, "gt_class_ids", path, np.int32, (m,)),
    "gt_bboxes": labels.field(data, "gt_bboxes", path, np.int32, (m, 4)),
    "gt_RTs": labels.field(data, "gt_RTs", path, np.float32, (m, 4, 4)),
    "gt_scales": labels.field(data, "gt_scales", path, np.float32, (m, 3)),
    "gt_handle_visibility": labels.field(
      data, "gt_handle_visibility", path, np.int32, (m,), np.ones(m)
    ),
  }
  labels.check_class_ids(path, "gt_class_ids", gt["gt_class_ids"], num_classes)
  labels.check_boxes(path, "gt_bboxes", gt["gt_bboxes"])
  labels.check_poses(path, "gt_RTs", gt["gt_RTs"])
  labels.check_finite(path, gt_scales=gt["gt_scales"])
  return gt
