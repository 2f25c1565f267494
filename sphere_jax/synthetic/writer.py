"""Writes frames in the NOCS CAMERA25 on-disk layout (docs/conventions.md#nocs).

Per image, under `<root>/camera/<split>/<scene:05d>/<image:04d>`:
  _color.png  8-bit BGR;  _depth.png  uint16 millimetres, 0 invalid;
  _mask.png   8-bit, 3 equal channels, instance id, 255 background;
  _coord.png  8-bit BGR NOCS: B = round(255 (1 - z)), G = round(255 y), R = round(255 x),
              0 off the instances;
  _meta.txt   "inst_id cls_id synset model_id" for every rendered instance;
  _label.pkl  Self-DPDN annotate_camera_train keys (plus `handle_visibility`).
Test images also get `<root>/segmentation_results/CAMERA25/results_val_<scene>_<image>.pkl`
with GT masks as the "detections".
"""

import os
import pickle

import cv2
import numpy as np

from sphere_jax.synthetic import labels, render, scene, shapes

PICKLE_PROTOCOL = 4  # readable by every Python 3 the predecessors ran on


def image_key(split: str, index: int) -> str:
  """'train/00000/0000'-style key of image `index` (the *_list.txt line), CAMERA25 naming."""
  n = scene.IMAGES_PER_SCENE
  return f"{split}/{index // n:05d}/{index % n:04d}"


def encode_coord(nocs: np.ndarray, foreground: np.ndarray) -> np.ndarray:
  """(H, W, 3) uint8 BGR NOCS image from float NOCS in [0, 1] (the official encoding)."""
  out = np.zeros(nocs.shape, np.uint8)
  x, y, z = np.clip(nocs[foreground], 0.0, 1.0).T
  out[foreground] = np.round(np.stack([1.0 - z, y, x], -1) * 255.0)
  return out


def _imwrite(path: str, image: np.ndarray) -> None:
  if not cv2.imwrite(path, image):
    raise OSError(f"could not write {path}")


def label_dict(annotation: labels.Annotation) -> dict:
  """The `_label.pkl` contents."""
  return {
    "class_ids": list(annotation.class_ids),
    "bboxes": annotation.bboxes,
    "scales": annotation.scales,
    "sizes": annotation.sizes,
    "rotations": annotation.rotations,
    "translations": annotation.translations,
    "instance_ids": list(annotation.instance_ids),
    "model_list": list(annotation.model_list),
    "handle_visibility": list(annotation.handle_visibility),
  }


def segmentation_dict(
  annotation: labels.Annotation, key: str, detections: np.ndarray | None = None
) -> dict:
  """The standard per-image segmentation-results pickle.

  Detections are the ground truth, or, given (H, W, n) `detections` masks (the hard split's
  imperfect ones), those masks with their own boxes; classes and scores stay the GT's.
  """
  n = len(annotation.instance_ids)
  rts = np.zeros((n, 4, 4))
  rts[:, :3, :3] = annotation.scales[:, None, None].astype(np.float64) * annotation.rotations
  rts[:, :3, 3] = annotation.translations
  rts[:, 3, 3] = 1.0
  class_ids = np.array(annotation.class_ids, np.int64)
  return {
    "image_path": f"data/camera/{key}",
    "gt_class_ids": class_ids,
    "gt_bboxes": annotation.bboxes.copy(),
    "gt_RTs": rts,
    "gt_scales": annotation.sizes.astype(np.float64),
    "gt_handle_visibility": np.array(annotation.handle_visibility, np.int64),
    "pred_class_ids": class_ids.copy(),
    "pred_bboxes": annotation.bboxes.copy() if detections is None else _boxes(detections),
    "pred_scores": np.ones(n, np.float32),
    "pred_masks": annotation.masks if detections is None else detections,
  }


def _boxes(masks: np.ndarray) -> np.ndarray:
  """(n, 4) int32 y1, x1, y2, x2 (exclusive ends) of (H, W, n) non-empty masks."""
  boxes = []
  for k in range(masks.shape[-1]):
    rows = np.nonzero(masks[..., k].any(1))[0]
    cols = np.nonzero(masks[..., k].any(0))[0]
    boxes.append([rows[0], cols[0], rows[-1] + 1, cols[-1] + 1])
  return np.array(boxes, np.int32).reshape(-1, 4)


def write_frame(
  root: str,
  split: str,
  index: int,
  frame: render.Frame,
  annotation: labels.Annotation,
  detections: np.ndarray | None = None,
) -> None:
  """Writes one image's files (and, for the test split, its segmentation-results pickle,
  with `detections` masks instead of the GT ones when given)."""
  key = image_key(split, index)
  prefix = os.path.join(root, "camera", key)
  os.makedirs(os.path.dirname(prefix), exist_ok=True)
  _imwrite(prefix + "_color.png", np.ascontiguousarray(frame.rgb[..., ::-1]))
  _imwrite(prefix + "_depth.png", frame.depth)
  _imwrite(prefix + "_mask.png", np.repeat(frame.mask[..., None], 3, axis=-1))
  _imwrite(prefix + "_coord.png", encode_coord(frame.nocs, frame.mask != 255))
  with open(prefix + "_meta.txt", "w") as f:
    for inst in frame.instances:
      cat = inst.model.category
      f.write(f"{inst.inst_id} {cat + 1} {shapes.SYNSETS[cat]} {inst.model.name}\n")
  with open(prefix + "_label.pkl", "wb") as f:
    pickle.dump(label_dict(annotation), f, protocol=PICKLE_PROTOCOL)
  if split == "val":
    seg_dir = os.path.join(root, "segmentation_results", "CAMERA25")
    os.makedirs(seg_dir, exist_ok=True)
    scene_id, image_id = key.split("/")[1:]
    path = os.path.join(seg_dir, f"results_val_{scene_id}_{image_id}.pkl")
    with open(path, "wb") as f:
      pickle.dump(segmentation_dict(annotation, key, detections), f, protocol=PICKLE_PROTOCOL)
