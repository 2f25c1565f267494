"""One annotated instance -> a fixed-size `Sample`: points, colours, pixel indices, crop, targets.

This is the per-instance step that training and inference share (docs/decisions.md#the-model):

1. The crop window is the square window of AG-Pose/DPDN `get_bbox` around the record's box
   (`crop_window`), shifted to lie inside the image.
2. The instance's pixels are the mask pixels inside that window with valid depth (> 0). An
   instance with 16 or fewer of them is skipped (`None`), the test protocol's `> 16` rule.
3. N of them are drawn at random: without replacement when there are more than N, with
   replacement otherwise (VI-Net `provider/dataset.py`: `len(choose) <= sample_num` draws with
   replacement).
4. Each is back-projected in metres, OpenCV camera frame: x = (u - cx) z / fx,
   y = (v - cy) z / fy, z = depth (u = column, v = row): `geometry.camera.backproject`.
5. Its colour is the image pixel / 255, and its pixel index is remapped from the window into the
   S x S resized crop (docs/conventions.md#dinov2): floor(row S / w) S + floor(col S / w),
   row/col relative to the window, w = the window side. We evaluate the floor exactly in
   integers; the reference's float form `np.floor(row * (S / w))` comes out one lower where
   row S / w is a whole number and the float product rounds down (14 of the 3,120 rows of all
   40..480 windows at S = 224).

`sample_window` is the same draw from a `WindowInstance` (record shards: the window and its
mask pixels only), equal bit for bit; `sample_record` takes either.

Everything here is NumPy/OpenCV: it runs in grain worker processes.
"""

import numpy as np

from sphere_jax.data.skips import SkipLog
from sphere_jax.data.types import InstanceRecord, Sample, WindowInstance
from sphere_jax.geometry import camera

# The test protocol keeps an instance when mask AND valid depth has more than this many pixels
# inside its crop window (AG-Pose provider/nocs_dataset.py and Self-DPDN provider/dataset.py
# `TestDataset`: `len(choose)>16`; VI-Net's counts the whole image, `np.sum(mask) > 16`). We
# apply it in training too.
MIN_VALID_PIXELS = 16

# `get_bbox`: window side = (longest box side // 40 + 1) * 40, at most 440 px.
WINDOW_STEP = 40
WINDOW_MAX = 440

# Why an instance was skipped, in the order `SkipLog.as_array` uses (`skip_log`).
SKIP_REASONS = (
  "empty_mask",  # no mask pixel inside the crop window
  "no_depth",  # mask pixels, but none with depth > 0
  "few_pixels",  # 1..16 pixels with mask AND depth > 0
  "no_record",  # the source returned None (a reader's own filter, e.g. NocsTrainSource)
)


def skip_log() -> SkipLog:
  """A log of the sampler's skips: `SKIP_REASONS` only, the first 5 sources of each kept."""
  return SkipLog(SKIP_REASONS, max_examples=5)


def crop_window(bbox: np.ndarray, height: int, width: int) -> tuple[int, int, int, int]:
  """The square crop window around a box (AG-Pose/DPDN `get_bbox`), inside the image.

  Side = (max(y2 - y1, x2 - x1) // 40 + 1) * 40, capped at 440, centred on the box centre
  ((y1 + y2) // 2, (x1 + x2) // 2), then shifted (not shrunk) to lie inside the image. The
  reference hard-codes 640 x 480 (NOCS); AG-Pose passes 1096 x 852 for HouseCat6D; we take the
  image size as given. For images smaller than the window (never the case at 440 <= 480), the
  side is reduced to min(height, width) so the window stays square and inside.

  Args:
    bbox: (4,) int (y1, x1, y2, x2), x2/y2 exclusive.
    height: image height H.
    width: image width W.

  Returns:
    (rmin, rmax, cmin, cmax), exclusive maxima, rmax - rmin == cmax - cmin.
  """
  y1, x1, y2, x2 = (int(v) for v in bbox)
  side = min((max(y2 - y1, x2 - x1) // WINDOW_STEP + 1) * WINDOW_STEP, WINDOW_MAX)
  side = min(side, height, width)
  cy, cx = (y1 + y2) // 2, (x1 + x2) // 2
  # The reference uses centre -/+ int(side / 2); side is even there, so this is the same window.
  rmin, cmin = cy - side // 2, cx - side // 2
  rmin = min(max(rmin, 0), height - side)
  cmin = min(max(cmin, 0), width - side)
  return rmin, rmin + side, cmin, cmin + side


def remap_pixel_index(
  rows: np.ndarray, cols: np.ndarray, window: int, crop_size: int
) -> np.ndarray:
  """Window pixel (row, col) -> flat index into the crop resized to crop_size x crop_size.

  floor(row S / w) * S + floor(col S / w) (AG-Pose `choose` remap), exact in integers.

  Args:
    rows: (N,) int rows relative to the window, in [0, window).
    cols: (N,) int columns relative to the window.
    window: the window side w.
    crop_size: S.

  Returns:
    (N,) int32 flat indices in [0, S * S).
  """
  rows = np.asarray(rows, np.int64)
  cols = np.asarray(cols, np.int64)
  return ((rows * crop_size) // window * crop_size + (cols * crop_size) // window).astype(np.int32)


def _check_record(record: InstanceRecord) -> None:
  """Raises ValueError naming the record's source when its arrays do not fit together."""
  h, w = record.depth.shape[:2] if record.depth.ndim == 2 else (None, None)
  problems = []
  if h is None:
    problems.append(f"depth must be (H, W), got {record.depth.shape}")
  else:
    if record.mask.shape != (h, w):
      problems.append(f"mask {record.mask.shape} != depth {(h, w)}")
    if record.rgb.shape != (h, w, 3) or record.rgb.dtype != np.uint8:
      problems.append(f"rgb must be ({h}, {w}, 3) uint8, got {record.rgb.shape} {record.rgb.dtype}")
  if np.shape(record.intrinsics) != (4,):
    problems.append(f"intrinsics must be (fx, fy, cx, cy), got shape {np.shape(record.intrinsics)}")
  if np.shape(record.bbox) != (4,):
    problems.append(f"bbox must be (y1, x1, y2, x2), got shape {np.shape(record.bbox)}")
  else:
    y1, x1, y2, x2 = (int(v) for v in record.bbox)
    if y2 <= y1 or x2 <= x1:
      problems.append(f"empty bbox (y1, x1, y2, x2) = {(y1, x1, y2, x2)}")
  if problems:
    raise ValueError(f"bad InstanceRecord from {record.source!r}: " + "; ".join(problems))


def sample_instance(
  record: InstanceRecord,
  num_points: int,
  crop_size: int,
  rng: np.random.Generator,
  skips: SkipLog | None = None,
) -> Sample | None:
  """Samples one instance: N points, their colours and crop pixels, the crop, the targets.

  Args:
    record: the instance (camera frame, metres; depth 0 where invalid).
    num_points: N.
    crop_size: S, the side of the resized square crop.
    rng: the only source of randomness (which pixels are drawn).
    skips: counts the reason when the instance is skipped.

  Returns:
    The `Sample`, or None when the window holds 16 or fewer mask pixels with valid depth.

  Raises:
    ValueError: naming `record.source`, for arrays of inconsistent shapes or an empty box.
  """
  _check_record(record)
  height, width = record.depth.shape
  rmin, rmax, cmin, cmax = crop_window(record.bbox, height, width)
  side = rmax - rmin

  mask = np.asarray(record.mask[rmin:rmax, cmin:cmax], bool)
  depth = record.depth[rmin:rmax, cmin:cmax]
  valid = mask & (depth > 0)
  choose = np.flatnonzero(valid)  # row-major flat index inside the window
  if choose.size <= MIN_VALID_PIXELS:
    if skips is not None:
      reason = "empty_mask" if not mask.any() else "no_depth" if choose.size == 0 else "few_pixels"
      skips.add(reason, record.source)
    return None

  # VI-Net: with replacement when there are num_points or fewer candidates.
  pick = rng.choice(choose.size, num_points, replace=choose.size <= num_points)
  choose = choose[pick]
  rows, cols = choose // side, choose % side  # relative to the window
  v, u = rows + rmin, cols + cmin  # image row / column

  z = record.depth[v, u].astype(np.float64)
  points = camera.backproject(v, u, z, record.intrinsics).astype(np.float32)
  rgb = record.rgb[v, u].astype(np.float32) / 255.0

  crop = np.ascontiguousarray(record.rgb[rmin:rmax, cmin:cmax])
  # Imported here, not at the top: `inference` imports this module, and the GPU benchmark
  # runs inference on images without OpenCV (benchmarks/gpu_wheels.sh).
  import cv2

  image = cv2.resize(crop, (crop_size, crop_size), interpolation=cv2.INTER_LINEAR)

  return _sample(record, points, rgb, remap_pixel_index(rows, cols, side, crop_size), image)


def sample_window(
  record: WindowInstance,
  num_points: int,
  crop_size: int,
  rng: np.random.Generator,
  skips: SkipLog | None = None,
) -> Sample | None:
  """`sample_instance` of a `WindowInstance`: the same `Sample` from the same generator.

  The window is the whole crop window (rmin = cmin = 0), so the steps of `sample_instance`
  reduce to: the mask pixels with depth are `mask_index[mask_depth > 0]` (ascending, as
  `flatnonzero` lists them), the same `rng.choice`, the same float64 back-projection, and the
  crop resized from the window, or the stored `crop` when it has the asked size (cv2.resize
  of the same window: the same pixels).

  Raises:
    ValueError: naming `record.source`, for arrays that do not fit together.
  """
  side = record.rgb.shape[0]
  index, depth = record.mask_index, record.mask_depth
  if (
    record.rgb.shape != (side, side, 3)
    or record.rgb.dtype != np.uint8
    or index.shape != depth.shape
    or index.ndim != 1
    or (index.size and not 0 <= int(index[0]) <= int(index[-1]) < side * side)
  ):
    raise ValueError(
      f"bad WindowInstance from {record.source!r}: rgb {record.rgb.shape} {record.rgb.dtype}, "
      f"mask_index {index.shape}, mask_depth {depth.shape}"
    )
  valid = depth > 0
  choose = index[valid]
  if choose.size <= MIN_VALID_PIXELS:
    if skips is not None:
      reason = "empty_mask" if not index.size else "no_depth" if choose.size == 0 else "few_pixels"
      skips.add(reason, record.source)
    return None
  pick = rng.choice(choose.size, num_points, replace=choose.size <= num_points)
  z = depth[valid][pick].astype(np.float64)
  choose = choose[pick]
  v, u = choose // side, choose % side  # window rows / columns: the image's, here

  fx, fy, cx, cy = (float(c) for c in record.intrinsics)
  points = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=-1).astype(np.float32)
  rgb = record.rgb[v, u].astype(np.float32) / 255.0
  image = record.crop
  if image is None or image.shape[:2] != (crop_size, crop_size):
    import cv2  # here, as in sample_instance

    image = cv2.resize(record.rgb, (crop_size, crop_size), interpolation=cv2.INTER_LINEAR)
  return _sample(record, points, rgb, remap_pixel_index(v, u, side, crop_size), image)


def sample_record(record, num_points: int, crop_size: int, rng, skips=None) -> Sample | None:
  """`sample_window` for a `WindowInstance`, `sample_instance` for an `InstanceRecord`."""
  if isinstance(record, WindowInstance):
    return sample_window(record, num_points, crop_size, rng, skips)
  return sample_instance(record, num_points, crop_size, rng, skips)


def inference_rng(seed: int, index: int) -> np.random.Generator:
  """The generator inference uses for instance `index` under `seed` (the eval pipeline's too)."""
  return np.random.default_rng([int(seed), int(index)])


def sample_for_test(
  record: InstanceRecord,
  num_points: int,
  crop_size: int,
  seed: int,
  index: int = 0,
  skips: SkipLog | None = None,
) -> Sample | None:
  """`sample_instance` for inference: deterministic for (seed, index), no augmentation.

  Every evaluation path calls it through `eval_sampling.sample_for_eval`, whose index is a key
  of the record's own pixels (not its position), so each detection gets one sample everywhere.
  """
  return sample_instance(record, num_points, crop_size, inference_rng(seed, index), skips)


def empty_sample(num_points: int, crop_size: int) -> Sample:
  """A placeholder with the shapes and dtypes of a real sample (zeros, identity rotation).

  Fills padded or skipped slots of fixed-shape evaluation batches; its `valid` flag is False.
  """
  return Sample(
    points=np.zeros((num_points, 3), np.float32),
    rgb=np.zeros((num_points, 3), np.float32),
    pixel_index=np.zeros((num_points,), np.int32),
    image=np.zeros((crop_size, crop_size, 3), np.uint8),
    category=np.asarray(0, np.int32),
    rotation=np.eye(3, dtype=np.float32),
    translation=np.zeros((3,), np.float32),
    size=np.zeros((3,), np.float32),
    symmetric=np.asarray(False),
    handle_visible=np.asarray(True),
  )


def _sample(record, points, rgb, pixel_index, image) -> Sample:
  """A Sample of the sampled arrays and the record's labels (both sampling paths end here)."""
  return Sample(
    points=points,
    rgb=rgb,
    pixel_index=pixel_index,
    image=image.astype(np.uint8),
    category=np.asarray(record.category, np.int32),
    rotation=np.asarray(record.rotation, np.float32),
    translation=np.asarray(record.translation, np.float32),
    size=np.asarray(record.size, np.float32),
    symmetric=np.asarray(record.symmetric, bool),
    handle_visible=np.asarray(record.handle_visible, bool),
  )
