"""3D box IoU of the NOCS protocol: box corners, the symmetry sweep, the quirk and corrected IoU.

A vectorised re-implementation of NOCS `utils.py` `compute_3d_iou_new` as VI-Net and AG-Pose use
it (`utils/evaluation_utils.py`), plus the "CATRE" IoU they print beside it
(`utils/CATRE_evaluation_utils.py`):

* The 8 corners of `box_corners(scales)` are transformed by the 4x4 RT (which carries the scale).
* The headline IoU keeps the NOCS quirk of taking min/max over axis 0 of the (3, 8) corner array,
  i.e. over x/y/z of each corner rather than over the corners of each axis. The corrected (CATRE)
  IoU takes them over the corners: the IoU of the two camera-frame axis-aligned boxes that
  enclose the transformed corners.
* For y-symmetric GTs the *predicted* RT is rotated about its own y axis by 2*pi*k/20,
  k = 0..19, and the largest IoU is kept.
* IoUs are returned as float32, as the reference stores them before its threshold comparisons.
"""

import math

import numpy as np

NUM_SYMMETRY_ROTATIONS = 20

# Corner signs in the order of the reference `get_3d_bbox`. The axis=0 quirk pairs corner k of
# one box with corner k of the other, so both boxes must use the same order (any one would do).
CORNER_SIGNS = np.array(
  [(sx, sy, sz) for sy in (1.0, -1.0) for sx in (1.0, -1.0) for sz in (1.0, -1.0)]
)


def _y_rotations(n: int = NUM_SYMMETRY_ROTATIONS) -> np.ndarray:
  """(n, 4, 4) homogeneous rotations about y by 2*pi*k/n, angles computed as the reference does."""
  out = np.tile(np.eye(4), (n, 1, 1))
  for k in range(n):
    theta = 2 * math.pi * k / float(n)
    out[k, 0, 0], out[k, 0, 2] = np.cos(theta), np.sin(theta)
    out[k, 2, 0], out[k, 2, 2] = -np.sin(theta), np.cos(theta)
  return out


_Y_ROTATIONS = _y_rotations()


def box_corners(scales: np.ndarray) -> np.ndarray:
  """Corners of the box with side lengths `scales` centred at 0. scales: (..., 3) -> (..., 3, 8)."""
  scales = np.asarray(scales, dtype=np.float64)
  return np.swapaxes(CORNER_SIGNS * (scales[..., None, :] / 2), -1, -2)


def transform_points(points: np.ndarray, rts: np.ndarray) -> np.ndarray:
  """Applies homogeneous transforms. points: (..., 3, P), rts: (..., 4, 4) -> (..., 3, P)."""
  points = np.asarray(points, dtype=np.float64)
  ones = np.ones(points.shape[:-2] + (1, points.shape[-1]))
  out = np.asarray(rts, dtype=np.float64) @ np.concatenate([points, ones], axis=-2)
  return out[..., :3, :] / out[..., 3:, :]


def _enclosing_box_iou(points1: np.ndarray, points2: np.ndarray, corrected: bool) -> np.ndarray:
  """IoU of min/max boxes of two corner sets (..., 3, 8); `corrected` picks the reduction axis.

  corrected=False is the NOCS `np.amax(bbox_3d, axis=0)`: an 8-dimensional "box" whose k-th
  interval is [min, max] over x, y, z of corner k. corrected=True reduces over the corners.
  """
  axis = -1 if corrected else -2
  max1, min1 = points1.max(axis), points1.min(axis)
  max2, min2 = points2.max(axis), points2.min(axis)
  overlap = np.minimum(max1, max2) - np.maximum(min1, min2)
  # np.min propagates NaN, so NaN widths fall into the product, as in the reference.
  inter = np.where(overlap.min(-1) < 0, 0.0, np.prod(overlap, axis=-1))
  union = np.prod(max1 - min1, axis=-1) + np.prod(max2 - min2, axis=-1) - inter
  with np.errstate(invalid="ignore", divide="ignore"):
    return inter / union


def pairwise_iou(
  pred_rts: np.ndarray,
  pred_scales: np.ndarray,
  gt_rts: np.ndarray,
  gt_scales: np.ndarray,
  symmetric: np.ndarray,
  *,
  corrected: bool = False,
) -> np.ndarray:
  """3D IoU of every prediction with every GT of one class (reference `compute_3d_iou_new`).

  Args:
    pred_rts: (N, 4, 4); 3x3 block = R * scale. pred_scales: (N, 3).
    gt_rts: (M, 4, 4). gt_scales: (M, 3).
    symmetric: (M,) bool: sweep the prediction about its y axis for this GT.
    corrected: the CATRE IoU instead of the NOCS axis=0 one.

  Returns:
    (N, M) float32, as the reference stores it. NaN where the quirk box is degenerate (0/0).
  """
  symmetric = np.asarray(symmetric, dtype=bool)
  gt_points = transform_points(box_corners(gt_scales), gt_rts)  # (M, 3, 8)
  rts = np.asarray(pred_rts, dtype=np.float64)[:, None]  # (N, 1, 4, 4)
  if symmetric.any():
    rts = rts @ _Y_ROTATIONS  # (N, K, 4, 4); k = 0 is the identity, exactly
  pred_points = transform_points(box_corners(pred_scales)[:, None], rts)  # (N, K, 3, 8)
  iou = _enclosing_box_iou(pred_points[:, None], gt_points[None, :, None], corrected)  # (N, M, K)
  # Python's max(max_iou, iou) starting from 0 ignores NaN and never goes below 0.
  swept = np.maximum(0.0, np.where(np.isnan(iou), 0.0, iou).max(axis=-1, initial=0.0))
  return np.where(symmetric[None, :], swept, iou[..., 0]).astype(np.float32)
