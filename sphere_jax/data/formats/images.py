"""Loading and checking of the per-image files the dataset readers share.

Colour, depth, instance mask and NOCS map loaders decode the official encodings exactly
(docs/conventions.md#nocs) and raise an error that names the file for anything they cannot
read: a missing file, an undecodable one, a depth of the wrong dtype, or images of one
frame whose sizes disagree. `fill_missing` is the predecessors' multiscale depth
completion. `instance_mask` logs the instances it skips in a `skips.SkipLog`.
"""

import logging
import os
from typing import NamedTuple

import cv2
import numpy as np

from sphere_jax.data.depth_units import object_depth_problem
from sphere_jax.data.skips import SkipLog

# 3-channel NOCS depth PNGs encode depth = G * 256 + R (OpenCV channels 1 and 2) and mark
# pixels without an object by this value.
ENCODED_DEPTH_BACKGROUND = 32001
# The NOCS and HouseCat6D masks store this id where there is no object.
MASK_BACKGROUND = 255
# The largest G channel of a NOCS-encoded depth PNG (G * 256 + R millimetres, at most the
# background code 32001): a file with larger G values is a colour image, not encoded depth.
_MAX_ENCODED_G = ENCODED_DEPTH_BACKGROUND // 256


def _imread(path: str, flags: int) -> np.ndarray:
  if not os.path.isfile(path):
    raise FileNotFoundError(f"missing file: {path}")
  image = cv2.imread(path, flags)
  if image is None:
    raise ValueError(f"cannot decode image (corrupt or not an image): {path}")
  return image


def load_color(path: str) -> np.ndarray:
  """Reads a colour image: (H, W, 3) uint8 RGB (the files are BGR, as OpenCV writes them)."""
  # IMREAD_COLOR as the predecessors: 8-bit, 3 channels, alpha dropped.
  return np.ascontiguousarray(_imread(path, cv2.IMREAD_COLOR)[:, :, ::-1])


def load_depth(path: str) -> np.ndarray:
  """Reads a depth PNG: (H, W) float32 metres, 0 where there is no measurement.

  uint16 single-channel files hold millimetres. 3-channel uint8 files (CAMERA) encode
  millimetres as channel 1 * 256 + channel 2 in OpenCV's BGR order, 32001 marking the
  background; those pixels become 0.
  """
  return depth_metres(_imread(path, cv2.IMREAD_UNCHANGED), path)


def depth_metres(raw: np.ndarray, path: str) -> np.ndarray:
  """`load_depth`'s decoding of a depth file's pixels (any window of them) as read by OpenCV."""
  if raw.ndim == 3 and raw.shape[2] in (3, 4) and raw.dtype == np.uint8:
    mm = decode_encoded_depth(raw, path)
  elif raw.ndim == 2 and raw.dtype == np.uint16:
    mm = raw
  else:
    raise ValueError(
      f"unsupported depth image {path}: dtype {raw.dtype}, shape {raw.shape}; expected uint16 "
      "(H, W) millimetres or 3-channel uint8 encoded depth"
    )
  return mm.astype(np.float32) / 1000.0


def decode_encoded_depth(raw: np.ndarray, path: str) -> np.ndarray:
  """(H, W) int32 millimetres of a NOCS 3-channel encoded depth PNG (0 where 32001).

  A colour image is never read as depth: encoded depth keeps G <= 125 (G * 256 + R <= 32001),
  which an ordinary photo breaks; such a file is refused naming it.
  """
  largest = int(raw[:, :, 1].max(initial=0))
  if largest > _MAX_ENCODED_G:
    raise ValueError(
      f"{path} is a {raw.shape[2]}-channel 8-bit image whose G channel reaches {largest}: a "
      f"colour image, not depth (NOCS-encoded depth stores G * 256 + R <= "
      f"{ENCODED_DEPTH_BACKGROUND} mm, so G <= {_MAX_ENCODED_G}); give the uint16 depth PNG"
    )
  # int32 first: uint8 * 256 would overflow under NumPy 2's casting rules.
  mm = raw[:, :, 1].astype(np.int32) * 256 + raw[:, :, 2]
  mm[mm == ENCODED_DEPTH_BACKGROUND] = 0
  return mm


def check_object_depth(depth: np.ndarray, mask: np.ndarray, depth_path: str) -> None:
  """A dataset reader's depth check: ValueError naming the depth file when
  `object_depth_problem` finds one (the readers read millimetre PNGs)."""
  problem = object_depth_problem(depth, mask)  # bounds: data/depth_units.py
  if problem:
    raise ValueError(
      f"{depth_path}: {problem}: the readers take uint16 millimetre depth PNGs; is this file "
      "in another unit?"
    )


def load_mask(path: str) -> np.ndarray:
  """Reads an instance mask: (H, W) int32 instance ids (channel 2 of a colour PNG)."""
  return mask_ids(_imread(path, cv2.IMREAD_UNCHANGED), path)


def mask_ids(raw: np.ndarray, path: str) -> np.ndarray:
  """`load_mask`'s decoding of a mask file's pixels (any window of them) as read by OpenCV."""
  if raw.ndim == 3:
    if raw.shape[2] < 3:
      raise ValueError(f"mask {path} has {raw.shape[2]} channels; expected 1, 3 or 4")
    raw = raw[:, :, 2]  # OpenCV channel 2 (R) holds the instance id
  return raw.astype(np.int32)


def load_coord(path: str) -> np.ndarray:
  """Reads a NOCS map: (H, W, 3) float32 NOCS coordinates in [0, 1].

  The file stores (x, y, 1 - z) as RGB (so BGR on disk) in 8 bits; this undoes both.
  """
  coord = _imread(path, cv2.IMREAD_COLOR)[:, :, ::-1].astype(np.float32) / 255.0
  coord[:, :, 2] = 1.0 - coord[:, :, 2]
  return coord


def check_size(path: str, array: np.ndarray, shape: tuple[int, int], reference: str) -> None:
  """Raises ValueError naming both files when `array`'s (H, W) differs from `shape`."""
  if tuple(array.shape[:2]) != tuple(shape):
    raise ValueError(
      f"{path} is {array.shape[1]}x{array.shape[0]} (WxH) but {reference} is {shape[1]}x{shape[0]}"
    )


class RawFrame(NamedTuple):
  """The files of one view as OpenCV decodes them, before any conversion (`read_frame`)."""

  bgr: np.ndarray  # (H, W, 3) uint8 BGR
  depth: np.ndarray  # (H, W) uint16 or (H, W, 3|4) uint8 encoded depth (`depth_metres`)
  mask: np.ndarray  # (H, W) or (H, W, C) instance ids (`mask_ids`)


def read_frame(color_path: str, depth_path: str, mask_path: str) -> RawFrame:
  """Decodes the three files of one view, checking their sizes as `load_frame` does.

  The conversions (`depth_metres`, `mask_ids`, BGR -> RGB) are elementwise, so a reader that
  needs only a window of the view converts only that window.
  """
  bgr = _imread(color_path, cv2.IMREAD_COLOR)
  depth = _imread(depth_path, cv2.IMREAD_UNCHANGED)
  check_size(depth_path, depth, bgr.shape[:2], color_path)
  mask = _imread(mask_path, cv2.IMREAD_UNCHANGED)
  check_size(mask_path, mask, bgr.shape[:2], color_path)
  return RawFrame(bgr, depth, mask)


class Frame(NamedTuple):
  """The images of one view: colour, depth (metres) and instance ids, all the same size."""

  rgb: np.ndarray  # (H, W, 3) uint8 RGB
  depth: np.ndarray  # (H, W) float32 metres, 0 where invalid
  instance_ids: np.ndarray | None  # (H, W) int32, None when no mask file was asked for


def load_frame(
  color_path: str, depth_path: str, mask_path: str | None, fill: bool = False
) -> Frame:
  """Loads and cross-checks the colour, depth and (optional) mask files of one view."""
  rgb = load_color(color_path)
  depth = load_depth(depth_path)
  check_size(depth_path, depth, rgb.shape[:2], color_path)
  instance_ids = None
  if mask_path is not None:
    instance_ids = load_mask(mask_path)
    check_size(mask_path, instance_ids, rgb.shape[:2], color_path)
  if fill:
    depth = fill_missing(depth)
  return Frame(rgb, depth, instance_ids)


def instance_mask(
  frame: Frame, instance_id: int, mask_path: str, skips: SkipLog, min_valid_pixels: int = 1
) -> np.ndarray | None:
  """(H, W) bool pixels of one instance, or None (logged in `skips`) if too few have depth."""
  mask = frame.instance_ids == instance_id
  with_depth = np.count_nonzero(mask & (frame.depth > 0))
  if not mask.any():
    reason = "empty mask"
  elif with_depth == 0:
    reason = "no depth under the mask"
  elif with_depth < min_valid_pixels:
    reason = f"< {min_valid_pixels} mask pixels with depth"
  else:
    return mask
  skips.add(reason, f"{mask_path} (instance {instance_id})")
  logging.warning("skipping instance %d of %s: %s", instance_id, mask_path, reason)
  return None


def bbox_of_mask(mask: np.ndarray) -> np.ndarray:
  """(4,) int32 (y1, x1, y2, x2) of a non-empty (H, W) mask, x2/y2 exclusive (NOCS style)."""
  rows = np.flatnonzero(mask.any(axis=1))
  cols = np.flatnonzero(mask.any(axis=0))
  return np.array([rows[0], cols[0], rows[-1] + 1, cols[-1] + 1], np.int32)


def _cross(size: int) -> np.ndarray:
  kernel = np.zeros((size, size), np.uint8)
  kernel[size // 2, :] = 1
  kernel[:, size // 2] = 1
  return kernel


def _at_or_below_first_valid(depth: np.ndarray) -> np.ndarray:
  """(H, W) bool: rows at or below each column's first valid pixel (all rows if none)."""
  first = np.argmax(depth > 0.01, axis=0)
  return np.arange(depth.shape[0])[:, None] >= first[None, :]


def fill_missing(depth: np.ndarray, max_depth: float = 3.0) -> np.ndarray:
  """Fills depth holes by multiscale dilation, as the predecessors' `fill_missing`.

  Which images: Leeiieeo/AG-Pose `provider/nocs_dataset.py` fills every depth it reads (CAMERA
  composed and REAL training depth, REAL275 and CAMERA25 composed test depth), JiehongLin/VI-Net
  `provider/dataset.py` every training image when training for REAL275 and the REAL275 test
  depth; the readers take a `fill_holes` switch (config `data.fill_holes`,
  `data.fill_holes_camera`).

  The predecessors (AG-Pose/VI-Net/DPDN `fill_missing(depth_mm, 1000, 1)`) run Ku et al.'s
  "In Defense of Classical Image Processing" multiscale completion on depth in metres with
  max_depth 3, bins near <= 1 m < med <= 2 m < far, cross kernels 7/5/3, no extrapolation
  above each column's first valid pixel, and a bilateral blur. This repeats every step with
  the same OpenCV operations, kernels and thresholds. One deliberate difference: depths the
  reference leaves negative (beyond max_depth after inversion) are set to 0 here, which the
  reference's own `depth > 0` validity test treats identically.

  Args:
    depth: (H, W) float metres, 0 where missing.
    max_depth: inversion offset (metres): nearer depths are dilated preferentially.

  Returns:
    (H, W) float32 metres, 0 where still missing. Valid input pixels are smoothed too.
  """
  depth = np.asarray(depth, np.float32)
  valid = depth > 0.01
  bins = (
    (valid & (depth <= 1.0), _cross(7)),  # near objects look larger: larger kernel
    ((depth > 1.0) & (depth <= 2.0), _cross(5)),
    (depth > 2.0, _cross(3)),
  )
  # Inverting makes dilation (a max filter) prefer the nearer surface at depth edges.
  inverted = depth.copy()
  inverted[valid] = max_depth - inverted[valid]
  out = inverted.copy()
  for in_bin, kernel in reversed(bins):  # far first, so nearer bins overwrite
    dilated = cv2.dilate(inverted * in_bin, kernel)
    out[dilated > 0.01] = dilated[dilated > 0.01]
  out = cv2.morphologyEx(out, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
  blurred = cv2.medianBlur(out, 5)
  keep = out > 0.01
  out[keep] = blurred[keep]
  # Holes below the first valid pixel of each column get a 9x9 dilation.
  empty = (out <= 0.01) & _at_or_below_first_valid(out)
  dilated = cv2.dilate(out, np.ones((9, 9), np.uint8))
  out[empty] = dilated[empty]
  # Then six rounds of 5x5 dilation fill the larger holes, still not above the top.
  top = _at_or_below_first_valid(out)
  for _ in range(6):
    empty = (out < 0.01) & top
    dilated = cv2.dilate(out, np.ones((5, 5), np.uint8))
    out[empty] = dilated[empty]
  keep = (out > 0.01) & top
  out[keep] = cv2.medianBlur(out, 5)[keep]
  out[keep] = cv2.bilateralFilter(out, 5, 0.5, 2.0)[keep]
  valid = out > 0.01
  out[valid] = max_depth - out[valid]
  return np.maximum(out, 0.0)


class MetaLine(NamedTuple):
  """One line of a NOCS `_meta.txt`: `inst cls synset model` (CAMERA) or `inst cls model`."""

  instance_id: int
  class_id: int  # 1-based; 0 marks background/distractor objects
  synset: str  # '' for REAL
  model_id: str


def read_meta(path: str) -> list[MetaLine]:
  """Parses a `_meta.txt`; raises ValueError naming the file and line for malformed lines."""
  if not os.path.isfile(path):
    raise FileNotFoundError(f"missing file: {path}")
  lines = []
  with open(path) as f:
    for number, line in enumerate(f, 1):
      fields = line.split()
      if not fields:
        continue
      try:
        if len(fields) == 4:
          lines.append(MetaLine(int(fields[0]), int(fields[1]), fields[2], fields[3]))
        elif len(fields) == 3:
          lines.append(MetaLine(int(fields[0]), int(fields[1]), "", fields[2]))
        else:
          raise ValueError(f"{len(fields)} fields")
      except ValueError as e:
        raise ValueError(f"malformed line {number} of {path}: {line.strip()!r} ({e})") from e
  return lines
