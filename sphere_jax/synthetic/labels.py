"""Ground truth of a rendered frame, filtered as DPDN's annotate_camera_train filters CAMERA.

An instance is labelled when at least `MIN_PIXELS` (64) of its visible mask pixels carry valid
depth. Instances below that stay in the image as occluders: their pixels keep their instance id
in `_mask.png` and their line in `_meta.txt`, but they appear in neither `_label.pkl` nor the
segmentation results (so readers that iterate the label see only learnable instances).

A mug's handle counts as visible when at least `HANDLE_MIN_PIXELS` (16) of its visible pixels
lie on the handle and they make up at least `HANDLE_MIN_FRACTION` (3 %) of the mug's visible
pixels: the handle must be plainly discernible for the rotation to be determined.
"""

from typing import NamedTuple

import numpy as np

from sphere_jax.synthetic import render, shapes

MIN_PIXELS = 64
HANDLE_MIN_PIXELS = 16
HANDLE_MIN_FRACTION = 0.03
MAX_BOX = (440, 600)  # (height, width): DPDN drops images with a larger box ("rendering error")


class Annotation(NamedTuple):
  """Labelled instances of one frame, in instance-id order (n of them)."""

  instance_ids: list[int]
  class_ids: list[int]  # 1-based
  bboxes: np.ndarray  # (n, 4) int32 y1, x1, y2, x2 (x2/y2 exclusive) of the visible mask
  scales: np.ndarray  # (n,) float32 metric diagonal
  sizes: np.ndarray  # (n, 3) float32 NOCS box dims (norm 1)
  rotations: np.ndarray  # (n, 3, 3) float32 object -> camera
  translations: np.ndarray  # (n, 3) float32 metres
  model_list: list[str]
  handle_visibility: list[int]  # 1 unless a mug whose handle is not visible
  masks: np.ndarray  # (H, W, n) bool visible mask of each instance


def annotate(frame: render.Frame) -> Annotation:
  """Labels of the instances with at least `MIN_PIXELS` valid-depth pixels."""
  keep, boxes, handles, masks = [], [], [], []
  valid = frame.depth > 0
  for inst in frame.instances:
    m = frame.mask == inst.inst_id
    if np.count_nonzero(m & valid) < MIN_PIXELS:
      continue
    rows = np.nonzero(m.any(1))[0]
    cols = np.nonzero(m.any(0))[0]
    boxes.append([rows[0], cols[0], rows[-1] + 1, cols[-1] + 1])
    visible = 1
    if shapes.CATEGORIES[inst.model.category] == "mug":
      total = np.count_nonzero(m)
      on_handle = np.count_nonzero(m & (frame.part == shapes.MUG_HANDLE_PART))
      visible = int(on_handle >= max(HANDLE_MIN_PIXELS, HANDLE_MIN_FRACTION * total))
    handles.append(visible)
    keep.append(inst)
    masks.append(m)
  h, w = frame.mask.shape
  return Annotation(
    instance_ids=[i.inst_id for i in keep],
    class_ids=[i.model.category + 1 for i in keep],
    bboxes=np.array(boxes, np.int32).reshape(-1, 4),
    scales=np.array([i.scale for i in keep], np.float32),
    sizes=np.array([i.model.size for i in keep], np.float32).reshape(-1, 3),
    rotations=np.array([i.rotation for i in keep], np.float32).reshape(-1, 3, 3),
    translations=np.array([i.translation for i in keep], np.float32).reshape(-1, 3),
    model_list=[i.model.name for i in keep],
    handle_visibility=handles,
    masks=np.stack(masks, -1) if masks else np.zeros((h, w, 0), bool),
  )


def acceptable(annotation: Annotation) -> bool:
  """At least one labelled instance and no box beyond DPDN's rendering-error limit."""
  if not annotation.instance_ids:
    return False
  heights = annotation.bboxes[:, 2] - annotation.bboxes[:, 0]
  widths = annotation.bboxes[:, 3] - annotation.bboxes[:, 1]
  return bool(np.all(heights <= MAX_BOX[0]) and np.all(widths <= MAX_BOX[1]))
