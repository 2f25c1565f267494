"""Typed containers that cross module boundaries: one instance, and a batch of them.

`Sample` holds NumPy arrays for one object instance (what `data.sample` produces and
`data.pipeline` batches); `Batch` is the same fields with a leading batch axis, as NumPy or
jax arrays; both are NamedTuples, so they are pytrees that `jax.jit` and `jax.device_put` take
as they are. A training source yields `InstanceRecord`s (a whole image and one instance's mask)
or `WindowInstance`s (only the instance's crop window and its mask pixels: record shards).
"""

from typing import NamedTuple

import numpy as np


class Sample(NamedTuple):
  """One object instance, camera frame, metres. N = number of points, S = crop size."""

  points: np.ndarray  # (N, 3) float32: back-projected masked depth, camera frame, metres
  rgb: np.ndarray  # (N, 3) float32 in [0, 1]: colour of each point's pixel
  pixel_index: np.ndarray  # (N,) int32: flat index row * S + col into the S x S crop
  image: np.ndarray  # (S, S, 3) uint8 RGB: the square crop resized to S x S
  category: np.ndarray  # () int32, 0-based class id
  rotation: np.ndarray  # (3, 3) float32: object -> camera (ground truth, or identity at test)
  translation: np.ndarray  # (3,) float32 metres
  size: np.ndarray  # (3,) float32: metric box dimensions (metres)
  symmetric: np.ndarray  # () bool: y-axis symmetric category
  handle_visible: np.ndarray  # () bool: mug handle visible (True for other classes)


class Batch(NamedTuple):
  """A batch of instances: every field of `Sample` with a leading batch axis B."""

  points: np.ndarray  # (B, N, 3)
  rgb: np.ndarray  # (B, N, 3)
  pixel_index: np.ndarray  # (B, N)
  image: np.ndarray  # (B, S, S, 3) uint8
  category: np.ndarray  # (B,)
  rotation: np.ndarray  # (B, 3, 3)
  translation: np.ndarray  # (B, 3)
  size: np.ndarray  # (B, 3)
  symmetric: np.ndarray  # (B,)
  handle_visible: np.ndarray  # (B,)


def stack(samples: list[Sample]) -> Batch:
  """Stacks samples along a new leading axis."""
  return Batch(*(np.stack(field) for field in zip(*samples)))


class InstanceRecord(NamedTuple):
  """One annotated instance in one image, as a format reader yields it, before sampling.

  Readers (`data.formats.*`) produce these; `data.sample.sample_instance` turns one into a
  `Sample`. Ground truth fields are identity/zero for test instances without annotation.
  """

  source: str  # file prefix of the image (e.g. '<root>/camera/train/00000/0000'), for messages
  rgb: np.ndarray  # (H, W, 3) uint8 RGB (already flipped from OpenCV's BGR)
  depth: np.ndarray  # (H, W) float32 metres, 0 where invalid
  mask: np.ndarray  # (H, W) bool: this instance's pixels
  intrinsics: np.ndarray  # (4,) float32 fx, fy, cx, cy
  bbox: np.ndarray  # (4,) int32 y1, x1, y2, x2 (x2/y2 exclusive), as the NOCS files store boxes
  category: int  # 0-based class id
  rotation: np.ndarray  # (3, 3) float32 object -> camera
  translation: np.ndarray  # (3,) float32 metres
  size: np.ndarray  # (3,) float32 metric box dimensions (metres)
  symmetric: bool  # y-axis symmetric category (bottle/bowl/can; HouseCat6D bottle/can/glass)
  handle_visible: bool  # mug handle visible (True for every other class)


class WindowInstance(NamedTuple):
  """One instance as its square crop window (`sample.crop_window`) and its mask pixels.

  What record shards store and `sample.sample_window` reads: the same `Sample` from the same
  generator as `sample.sample_instance` on the whole image's `InstanceRecord`, without building
  the window's full mask and depth images. Coordinates (intrinsics, box) are the window's.
  """

  source: str  # file prefix of the image, for messages
  rgb: np.ndarray  # (w, w, 3) uint8 RGB: the window
  mask_index: np.ndarray  # (P,) int64 row-major flat indices of the mask pixels, ascending
  mask_depth: np.ndarray  # (P,) float32 their depth, metres (0 where invalid)
  crop: np.ndarray | None  # (S, S, 3) uint8: the window resized to S x S when it was stored
  intrinsics: np.ndarray  # (4,) float64 fx, fy, cx, cy of the window
  bbox: np.ndarray  # (4,) int32 y1, x1, y2, x2 in the window
  category: int
  rotation: np.ndarray  # (3, 3) float32
  translation: np.ndarray  # (3,) float32
  size: np.ndarray  # (3,) float32
  symmetric: bool
  handle_visible: bool

  def to_instance_record(self) -> InstanceRecord:
    """The window as an image of its own (depth 0 off the mask): what `sample_instance` reads."""
    side = self.rgb.shape[0]
    mask = np.zeros(side * side, bool)
    mask[self.mask_index] = True
    depth = np.zeros(side * side, np.float32)
    depth[self.mask_index] = self.mask_depth
    return InstanceRecord(
      source=self.source,
      rgb=self.rgb,
      depth=depth.reshape(side, side),
      mask=mask.reshape(side, side),
      intrinsics=self.intrinsics,
      bbox=self.bbox,
      category=self.category,
      rotation=self.rotation,
      translation=self.translation,
      size=self.size,
      symmetric=self.symmetric,
      handle_visible=self.handle_visible,
    )
