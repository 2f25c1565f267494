"""Pose overlays: projected 3D boxes (prediction red, ground truth green) drawn with OpenCV.

Boxes are the 8 corners of `iou.box_corners(scales)` transformed by the 4x4 RT (which
carries the object scale, as in the result pickles) and projected with the pinhole intrinsics.
Images are RGB uint8 (the project's convention); colours are given in the image's channel order.
"""

import os
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from sphere_jax.eval import iou

PRED_COLOR = (255, 0, 0)  # red in RGB
GT_COLOR = (0, 255, 0)  # green
AXIS_COLORS = ((255, 0, 0), (0, 255, 0), (0, 0, 255))  # x, y, z

# The 12 box edges: corner pairs (in box_corners order) whose signs differ in one coordinate.
_SIGNS = iou.CORNER_SIGNS
BOX_EDGES = tuple(
  (i, j) for i in range(8) for j in range(i + 1, 8) if np.sum(_SIGNS[i] != _SIGNS[j]) == 1
)


def intrinsic_matrix(intrinsics: np.ndarray) -> np.ndarray:
  """(3, 3) camera matrix from a (3, 3) matrix or (4,) fx, fy, cx, cy."""
  k = np.asarray(intrinsics, dtype=np.float64)
  if k.shape == (4,):
    fx, fy, cx, cy = k
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
  if k.shape != (3, 3):
    raise ValueError(f"intrinsics must be (3, 3) or (fx, fy, cx, cy); got shape {k.shape}")
  return k


def project(points: np.ndarray, intrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Pinhole projection. points: (P, 3) camera frame -> pixels (P, 2) (u, v), in_front (P,)."""
  points = np.asarray(points, dtype=np.float64)
  uvw = points @ intrinsic_matrix(intrinsics).T
  in_front = points[:, 2] > 1e-6
  z = np.where(in_front, uvw[:, 2], 1.0)
  return uvw[:, :2] / z[:, None], in_front


def _segments(image, intrinsics, start, end, color, thickness):
  """Draws 3D segments start -> end (each (P, 3)); skips those with an end behind the camera."""
  uv, front = project(np.concatenate([start, end]), intrinsics)
  p = len(start)
  # Clamp so the int conversion cannot overflow (OpenCV clips lines to the image itself); LINE_8
  # keeps the colours exact, anti-aliasing would blend them into the background.
  uv = np.clip(np.round(uv), -1e5, 1e5).astype(np.int64)
  for k in range(p):
    if front[k] and front[p + k]:
      cv2.line(
        image, tuple(map(int, uv[k])), tuple(map(int, uv[p + k])), color, thickness, cv2.LINE_8
      )


def draw_boxes(
  image: np.ndarray,
  intrinsics: np.ndarray,
  rts: np.ndarray,
  scales: np.ndarray,
  color: tuple[int, int, int],
  *,
  thickness: int = 2,
  draw_axes: bool = False,
) -> np.ndarray:
  """Draws boxes in place. rts: (K, 4, 4), scales: (K, 3); returns `image`.

  RTs whose last row is not [0, 0, 0, 1] (VI-Net's [[I, 0], [0, 0, 0, 0]] "no pose") are skipped.
  """
  rts = np.asarray(rts, dtype=np.float64).reshape(-1, 4, 4)
  scales = np.asarray(scales, dtype=np.float64).reshape(-1, 3)
  if len(rts) != len(scales):
    raise ValueError(f"{len(rts)} RTs but {len(scales)} scales")
  with np.errstate(invalid="ignore", divide="ignore"):  # w = 0 rows are skipped below
    corners = iou.transform_points(iou.box_corners(scales), rts)
  corners = np.swapaxes(corners, 1, 2)
  edges = np.array(BOX_EDGES)
  for k in range(len(rts)):
    if not np.array_equal(rts[k, 3], [0.0, 0, 0, 1]):  # VI-Net's "no pose" marker: nothing to draw
      continue
    _segments(image, intrinsics, corners[k, edges[:, 0]], corners[k, edges[:, 1]], color, thickness)
    if draw_axes:
      # Half-extent along each object axis, from the box centre.
      ends = np.diag(scales[k] / 2).T  # (3, 3): column a = end of axis a, object frame
      origin_end = iou.transform_points(np.concatenate([np.zeros((3, 1)), ends], 1), rts[k])
      for a in range(3):
        _segments(
          image,
          intrinsics,
          origin_end[:, :1].T,
          origin_end[:, a + 1 : a + 2].T,
          AXIS_COLORS[a],
          thickness,
        )
  return image


def draw_poses(
  image: np.ndarray,
  intrinsics: np.ndarray,
  pred_RTs: np.ndarray,  # noqa: N803 (the result-pickle key names)
  pred_scales: np.ndarray,
  gt_RTs: np.ndarray | None = None,  # noqa: N803
  gt_scales: np.ndarray | None = None,
  *,
  thickness: int = 2,
  draw_axes: bool = False,
  pred_color: tuple[int, int, int] = PRED_COLOR,
  gt_color: tuple[int, int, int] = GT_COLOR,
) -> np.ndarray:
  """A copy of `image` (H, W, 3) uint8 with GT boxes (green) and predicted boxes (red) on top.

  intrinsics: (3, 3) or (fx, fy, cx, cy). RTs (K, 4, 4) with 3x3 = R * scale, scales (K, 3)
  NOCS-normalised box dims, as in the result pickles.
  """
  image = np.ascontiguousarray(np.array(image, dtype=np.uint8, copy=True))
  if image.ndim != 3 or image.shape[2] != 3:
    raise ValueError(f"image must be (H, W, 3) uint8; got {image.shape}")
  if gt_RTs is not None and len(gt_RTs):
    draw_boxes(
      image, intrinsics, gt_RTs, gt_scales, gt_color, thickness=thickness, draw_axes=draw_axes
    )
  if len(pred_RTs):
    draw_boxes(
      image, intrinsics, pred_RTs, pred_scales, pred_color, thickness=thickness, draw_axes=draw_axes
    )
  return image


def write_pose_images(
  results: Sequence[dict[str, Any]],
  images: Sequence[np.ndarray | str],
  intrinsics: np.ndarray | Sequence[np.ndarray],
  out_dir: str,
  *,
  max_images: int = 5,
  **draw_kwargs: Any,
) -> list[str]:
  """Writes overlay PNGs for the first `max_images` results; returns the paths.

  Args:
    results: result dicts (pred_RTs, pred_scales, gt_RTs, gt_scales), as load_results gives.
    images: one RGB uint8 array or image file path per result.
    intrinsics: one (3, 3) / (4,) for all images, or one per image.
    out_dir: created if needed; files are pose_0000.png, ...
    draw_kwargs: passed to draw_poses.
  """
  if len(images) != len(results):
    raise ValueError(f"{len(results)} results but {len(images)} images")
  shared = np.asarray(intrinsics).shape in ((3, 3), (4,))
  os.makedirs(out_dir, exist_ok=True)
  paths = []
  for i, (result, image) in enumerate(zip(results[:max_images], images[:max_images])):
    if isinstance(image, str):
      bgr = cv2.imread(image, cv2.IMREAD_COLOR)
      if bgr is None:
        raise FileNotFoundError(f"cannot read image {image!r}")
      image = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    overlay = draw_poses(
      image,
      intrinsics if shared else intrinsics[i],
      result["pred_RTs"],
      result["pred_scales"],
      result.get("gt_RTs"),
      result.get("gt_scales"),
      **draw_kwargs,
    )
    path = os.path.join(out_dir, f"pose_{i:04d}.png")
    if not cv2.imwrite(path, cv2.cvtColor(overlay, cv2.COLOR_RGB2BGR)):
      raise OSError(f"cannot write {path}")
    paths.append(path)
  return paths
