"""The standard NOCS evaluation protocol: 3D IoU and degree/cm mAP, as published numbers use.

A vectorised re-implementation of NOCS `utils.py` `compute_degree_cm_mAP` in the form VI-Net and
AG-Pose use it (`utils/evaluation_utils.py` `compute_independent_mAP`,
`utils/housecat6d_eval_utils.py`), plus the "CATRE" IoU they print beside it
(`utils/CATRE_evaluation_utils.py`). Rules, all per class (predecessors.md section 5):

* Predictions are visited by descending score. Each one walks the GTs by descending IoU, skips
  GTs already taken, stops at the first GT with IoU < threshold, and matches if IoU > threshold
  (strict). IoUs are stored as float32 before the comparison, as the reference does.
* 3D IoU: the 8 corners of `box_corners(scales)` transformed by the 4x4 RT (which carries the
  scale). The headline IoU keeps the NOCS quirk of taking min/max over axis 0 of the (3, 8)
  corner array, i.e. over x/y/z of each corner rather than over the corners of each axis. The
  corrected (CATRE) IoU takes them over the corners: the IoU of the two camera-frame
  axis-aligned boxes that enclose the transformed corners. For y-symmetric classes, and for mugs
  whose handle is not visible, the *predicted* RT is rotated about its own y axis by 2*pi*k/20,
  k = 0..19, and the largest IoU is kept.
* Pose errors use only pairs matched at IoU > `iou_pose_thres` (0.1), and the pose recall
  denominator is the number of such matched GTs (the reference's "Pose_Only" mode). Each
  prediction walks the GTs by ascending degree + cm and takes the first free one with
  rotation error <= d and translation error <= s (inclusive).
* Rotation error: R = RT[:3, :3] / cbrt(det); arccos((tr(R1 R2^T) - 1) / 2), clipped; for
  symmetric classes and handle-less mugs the angle between the two y axes. Translation error:
  ||t1 - t2|| * 100 (cm). Degree thresholds get a 360 sentinel and cm thresholds a 100 sentinel,
  so "5deg" is (5, 100) and "2cm" is (360, 2).
* AP: VOC all-point (precision made monotone, summed over recall steps; recall in float32 as the
  reference computes it). The mean is unweighted over the classes.

Where the reference is ill-defined we chose, and say so: score ties are broken by reverse input
order (NumPy's argsort()[::-1] for short arrays; the reference's order for long tied arrays
depends on the NumPy build); the y-axis angle is clipped before arccos (the reference can give
NaN there, which its `>` tests treat as a match, i.e. like an error of 0); a class with no GT
instance in the whole set gets AP NaN and is left out of the mean, with a warning (the reference
gives 0 or NaN). VI-Net's "no pose" prediction RT [[I, 0], [0, 0, 0, 0]] (written for images
without a valid instance) gets IoU 0 and never matches, which is what its w = 0 division does
in the reference.
"""

import math
import warnings
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

from sphere_jax import config

REQUIRED_KEYS = (
  "gt_class_ids",
  "gt_RTs",
  "gt_scales",
  "pred_class_ids",
  "pred_scores",
  "pred_RTs",
  "pred_scales",
)
DEFAULT_IOU_THRESHOLDS = tuple(i / 100 for i in range(101))
DEFAULT_DEGREE_THRESHOLDS = tuple(float(d) for d in range(61))
DEFAULT_SHIFT_THRESHOLDS = tuple(i / 2 for i in range(21))
DEGREE_SENTINEL = 360.0
SHIFT_SENTINEL = 100.0
NUM_SYMMETRY_ROTATIONS = 20

IOU_METRICS = {"IoU10": 0.1, "IoU25": 0.25, "IoU50": 0.5, "IoU75": 0.75}
POSE_METRICS = {
  "5deg2cm": (5.0, 2.0),
  "5deg5cm": (5.0, 5.0),
  "10deg2cm": (10.0, 2.0),
  "10deg5cm": (10.0, 5.0),
  "5deg10cm": (5.0, 10.0),
  "10deg10cm": (10.0, 10.0),
  "5deg": (5.0, SHIFT_SENTINEL),
  "10deg": (10.0, SHIFT_SENTINEL),
  "2cm": (DEGREE_SENTINEL, 2.0),
  "5cm": (DEGREE_SENTINEL, 5.0),
  "10cm": (DEGREE_SENTINEL, 10.0),
}


class Protocol(NamedTuple):
  """Class list (ids 1..C, background excluded) and symmetry rules of one benchmark."""

  class_names: tuple[str, ...]
  symmetric_names: tuple[str, ...]
  handle_mug: bool  # mugs with gt_handle_visibility == 0 are treated as y-symmetric


PROTOCOLS = {
  "nocs": Protocol(config.NOCS_CATEGORIES, config.NOCS_SYMMETRIC, True),
  # AG-Pose evaluate_housecat: visibility forced to 1, glass symmetric in IoU and rotation.
  "housecat6d": Protocol(config.HOUSECAT6D_CATEGORIES, config.HOUSECAT6D_SYMMETRIC, False),
}

# Corner signs in the order of the reference `get_3d_bbox`. The axis=0 quirk pairs corner k of
# one box with corner k of the other, so both boxes must use the same order (any one would do).
_CORNER_SIGNS = np.array(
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
  return np.swapaxes(_CORNER_SIGNS * (scales[..., None, :] / 2), -1, -2)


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


def _rotation(rts: np.ndarray) -> np.ndarray:
  """(K, 4, 4) -> (K, 3, 3): the 3x3 block divided by the cube root of its determinant."""
  block = rts[:, :3, :3]
  return block / np.cbrt(np.linalg.det(block))[:, None, None]


def pairwise_pose_errors(
  pred_rts: np.ndarray, gt_rts: np.ndarray, symmetric: np.ndarray
) -> np.ndarray:
  """Rotation (deg) and translation (cm) errors (reference `compute_RT_degree_cm_symmetry`).

  Args:
    pred_rts: (N, 4, 4). gt_rts: (M, 4, 4).
    symmetric: (M,) bool: use the angle between the y axes for this GT.

  Returns:
    (N, M, 2) float64: [..., 0] degrees, [..., 1] centimetres.
  """
  pred_rts = np.asarray(pred_rts, dtype=np.float64).reshape(-1, 4, 4)
  gt_rts = np.asarray(gt_rts, dtype=np.float64).reshape(-1, 4, 4)
  r1, r2 = _rotation(pred_rts), _rotation(gt_rts)
  y1, y2 = r1[:, :, 1], r2[:, :, 1]  # R @ (0, 1, 0)
  norms = np.linalg.norm(y1, axis=-1)[:, None] * np.linalg.norm(y2, axis=-1)[None, :]
  theta_y = np.arccos(np.clip((y1 @ y2.T) / norms, -1.0, 1.0))
  trace = np.einsum("nij,mij->nm", r1, r2)  # tr(R1 R2^T)
  theta = np.arccos(np.clip((trace - 1) / 2, -1.0, 1.0))
  theta = np.where(np.asarray(symmetric, dtype=bool)[None, :], theta_y, theta) * (180 / np.pi)
  shift = np.linalg.norm(pred_rts[:, None, :3, 3] - gt_rts[None, :, :3, 3], axis=-1) * 100
  return np.stack([theta, shift], axis=-1)


def greedy_iou_match(iou: np.ndarray, thresholds: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
  """Greedy IoU matching at every threshold at once (reference `compute_3d_matches`).

  Args:
    iou: (N, M), rows already in descending score order.
    thresholds: (T,).

  Returns:
    pred_match (T, N) and gt_match (T, M): index of the partner, -1 if unmatched.
  """
  iou = np.asarray(iou, dtype=np.float64)
  thr = np.asarray(thresholds, dtype=np.float64)
  n, m = iou.shape
  pred_match = np.full((thr.size, n), -1)
  gt_match = np.full((thr.size, m), -1)
  for i in range(n):
    active = np.ones(thr.size, dtype=bool)
    for j in np.argsort(iou[i], kind="stable")[::-1]:  # NaN sorts last, so it comes first here
      free = active & (gt_match[:, j] < 0)
      hit = free & (iou[i, j] > thr)
      gt_match[hit, j] = i
      pred_match[hit, i] = j
      active &= ~(hit | (free & (iou[i, j] < thr)))  # a match, or IoU below threshold: stop
      if not active.any():
        break
  return pred_match, gt_match


def greedy_pose_match(
  errors: np.ndarray, degree_thresholds: Sequence[float], shift_thresholds: Sequence[float]
) -> tuple[np.ndarray, np.ndarray]:
  """Greedy degree/cm matching on a (D, S) grid (reference `compute_match_from_degree_cm`).

  Args:
    errors: (N, M, 2) [deg, cm], rows in descending score order.
    degree_thresholds: (D,). shift_thresholds: (S,).

  Returns:
    pred_match (D, S, N) and gt_match (D, S, M): index of the partner, -1 if unmatched.
  """
  errors = np.asarray(errors, dtype=np.float64)
  deg = np.asarray(degree_thresholds, dtype=np.float64)[:, None]
  cm = np.asarray(shift_thresholds, dtype=np.float64)[None, :]
  n, m = errors.shape[:2]
  pred_match = np.full((deg.size, cm.size, n), -1)
  gt_match = np.full((deg.size, cm.size, m), -1)
  for i in range(n):
    active = np.ones((deg.size, cm.size), dtype=bool)
    for j in np.argsort(errors[i].sum(axis=-1), kind="stable"):
      # `not >` rather than `<=`, as the reference writes it (a NaN error would match).
      ok = active & (gt_match[..., j] < 0) & ~(errors[i, j, 0] > deg) & ~(errors[i, j, 1] > cm)
      gt_match[ok, j] = i
      pred_match[ok, i] = j
      active &= ~ok
      if not active.any():
        break
  return pred_match, gt_match


def average_precision(matched: np.ndarray, scores: np.ndarray, num_gt: int) -> np.ndarray:
  """VOC all-point AP (reference `compute_ap_from_matches_scores`) for every leading index.

  Args:
    matched: (..., P) bool: prediction p is a true positive.
    scores: (P,) confidence of each prediction.
    num_gt: number of GT instances (the recall denominator).

  Returns:
    (...) float64 AP in [0, 1]; NaN where num_gt == 0 but there are predictions.
  """
  matched = np.asarray(matched, dtype=bool)
  lead, p = matched.shape[:-1], matched.shape[-1]
  if num_gt == 0:
    return np.full(lead, 0.0 if p == 0 else np.nan)
  order = np.argsort(np.asarray(scores), kind="stable")[::-1]
  tp = np.cumsum(matched.reshape(int(np.prod(lead)), p)[:, order], axis=-1)
  precision = tp / (np.arange(p) + 1)
  recall = tp.astype(np.float32) / num_gt  # float32, as in the reference
  rows = precision.shape[0]
  precision = np.concatenate([np.zeros((rows, 1)), precision, np.zeros((rows, 1))], axis=-1)
  recall = np.concatenate([np.zeros((rows, 1)), recall, np.ones((rows, 1))], axis=-1)
  precision = np.maximum.accumulate(precision[:, ::-1], axis=-1)[:, ::-1]
  ap = np.empty(rows)
  for r in range(rows):  # per row, so the sum runs over exactly the reference's terms
    idx = np.nonzero(recall[r, :-1] != recall[r, 1:])[0] + 1
    ap[r] = np.sum((recall[r, idx] - recall[r, idx - 1]) * precision[r, idx])
  return ap.reshape(lead)


class NocsMetrics(NamedTuple):
  """Per-class AP over threshold grids. C classes, T IoU, D degree and S cm thresholds."""

  class_names: tuple[str, ...]
  iou_thresholds: np.ndarray  # (T,)
  degree_thresholds: np.ndarray  # (D,), the 360 sentinel last
  shift_thresholds: np.ndarray  # (S,), the 100 sentinel last
  iou_ap: np.ndarray  # (C, T) headline (NOCS axis=0) IoU; NaN for classes without GT
  iou_ap_corrected: np.ndarray  # (C, T) CATRE IoU
  pose_ap: np.ndarray  # (C, D, S)
  num_gt: np.ndarray  # (C,) GT instances
  num_pred: np.ndarray  # (C,) predictions
  num_pose_gt: np.ndarray  # (C,) GTs matched at iou_pose_thres: the pose recall denominator
  num_images: int
  settings: Mapping[str, Any]  # symmetric_names, handle_mug, use_matches_for_pose, iou_pose_thres

  def class_mean(self, ap: np.ndarray) -> np.ndarray:
    """Unweighted mean over classes with GT. ap: (C, ...) -> (...)."""
    return np.mean(ap[self.num_gt > 0], axis=0)

  def iou_ap_at(self, threshold: float, corrected: bool = False) -> np.ndarray:
    """(C + 1,) AP at one IoU threshold, the class mean last."""
    ap = self.iou_ap_corrected if corrected else self.iou_ap
    col = ap[:, _index(self.iou_thresholds, threshold, "IoU threshold")]
    return np.append(col, self.class_mean(col))

  def pose_ap_at(self, degree: float, shift: float) -> np.ndarray:
    """(C + 1,) AP at rotation error <= degree and translation error <= shift, mean last."""
    d = _index(self.degree_thresholds, degree, "degree threshold")
    s = _index(self.shift_thresholds, shift, "cm threshold")
    col = self.pose_ap[:, d, s]
    return np.append(col, self.class_mean(col))

  def headline(self) -> dict[str, dict[str, float]]:
    """Named metrics in percent: {"IoU50": {class: ap, ..., "mean": ap}, "5deg2cm": ...}.

    Includes "<IoU name>_corrected" for the CATRE IoU; names whose thresholds were not
    evaluated are left out.
    """
    names = self.class_names + ("mean",)
    out = {}
    for corrected in (False, True):
      for name, thr in IOU_METRICS.items():
        if np.any(self.iou_thresholds == thr):
          key = f"{name}_corrected" if corrected else name
          out[key] = dict(zip(names, (100 * self.iou_ap_at(thr, corrected)).tolist()))
    for name, (deg, cm) in POSE_METRICS.items():
      if np.any(self.degree_thresholds == deg) and np.any(self.shift_thresholds == cm):
        out[name] = dict(zip(names, (100 * self.pose_ap_at(deg, cm)).tolist()))
    return out


def _index(values: np.ndarray, value: float, what: str) -> int:
  hits = np.nonzero(values == value)[0]
  if hits.size == 0:
    raise ValueError(f"{what} {value} was not evaluated; have {values.tolist()}")
  return int(hits[0])


class _Instances(NamedTuple):
  """One result, validated: ids (int), RTs (K, 4, 4) and scales (K, 3) as float64."""

  gt_class_ids: np.ndarray
  gt_rts: np.ndarray
  gt_scales: np.ndarray
  gt_handle_visibility: np.ndarray
  pred_class_ids: np.ndarray
  pred_scores: np.ndarray
  pred_rts: np.ndarray
  pred_scales: np.ndarray
  pred_posed: np.ndarray  # (N,) bool: False for VI-Net's "no pose" RTs (see _validate)


def _validate(result: Mapping[str, Any], source: str, num_classes: int) -> _Instances:
  """Checks one result dict and converts it; raises ValueError naming `source`."""
  missing = [k for k in REQUIRED_KEYS if k not in result]
  if missing:
    raise ValueError(f"{source}: result lacks keys {missing}")
  arrays = {}
  for side in ("gt", "pred"):
    ids = np.asarray(result[f"{side}_class_ids"]).reshape(-1)
    k = ids.size
    rts = np.array(result[f"{side}_RTs"], dtype=np.float64)  # a copy: fixed up below
    scales = np.asarray(result[f"{side}_scales"], dtype=np.float64)
    if rts.size == 0 and k == 0:
      rts, scales = rts.reshape(0, 4, 4), scales.reshape(0, 3)
    if rts.shape != (k, 4, 4) or scales.shape != (k, 3):
      raise ValueError(
        f"{source}: {k} {side}_class_ids but {side}_RTs {rts.shape}, {side}_scales {scales.shape}"
        " (want (K, 4, 4) and (K, 3))"
      )
    if np.any(ids != np.round(ids)) or np.any(ids < 0) or np.any(ids > num_classes):
      raise ValueError(f"{source}: {side}_class_ids {ids.tolist()} not in 0..{num_classes}")
    if not (np.all(np.isfinite(rts)) and np.all(np.isfinite(scales))):
      raise ValueError(f"{source}: non-finite values in {side}_RTs or {side}_scales")
    posed = np.all(rts[:, 3] == [0.0, 0, 0, 1], axis=-1)
    if side == "pred":
      # VI-Net writes [[I, 0], [0, 0, 0, 0]] for images without a valid instance. The
      # reference divides by that zero w and gets an IoU of NaN or 0: never a match.
      unposed = np.all(rts[:, 3] == 0, axis=-1) & np.all(rts[:, :3, :3] == np.eye(3), (1, 2))
      rts[unposed] = np.eye(4)
      posed |= unposed
    if not np.all(posed):
      raise ValueError(f"{source}: {side}_RTs bottom rows are not [0, 0, 0, 1]")
    if k and np.any(np.linalg.det(rts[:, :3, :3]) == 0):
      raise ValueError(f"{source}: a {side}_RT has a singular 3x3 block (zero scale?)")
    arrays[side] = (ids.astype(np.int64), rts, scales)
    if side == "pred":
      pred_posed = ~unposed
  num_gt, num_pred = arrays["gt"][0].size, arrays["pred"][0].size
  scores = np.asarray(result["pred_scores"], dtype=np.float64).reshape(-1)
  visibility = np.asarray(result.get("gt_handle_visibility", np.ones(num_gt))).reshape(-1)
  if scores.size != num_pred or not np.all(np.isfinite(scores)):
    raise ValueError(f"{source}: pred_scores must be {num_pred} finite values, got {scores}")
  if visibility.size != num_gt:
    raise ValueError(f"{source}: gt_handle_visibility has {visibility.size} values, want {num_gt}")
  return _Instances(
    *arrays["gt"], visibility, arrays["pred"][0], scores, *arrays["pred"][1:], pred_posed
  )


def compute_metrics(
  results: Iterable[Mapping[str, Any]],
  class_names: Sequence[str],
  symmetric_names: Sequence[str] = (),
  *,
  iou_thresholds: Sequence[float] = DEFAULT_IOU_THRESHOLDS,
  degree_thresholds: Sequence[float] = DEFAULT_DEGREE_THRESHOLDS,
  shift_thresholds: Sequence[float] = DEFAULT_SHIFT_THRESHOLDS,
  use_matches_for_pose: bool = True,
  iou_pose_thres: float = 0.1,
  handle_mug: bool = True,
  mug_name: str = "mug",
) -> NocsMetrics:
  """Scores per-image results (the standard pickle dicts) with the NOCS protocol.

  Args:
    results: dicts with REQUIRED_KEYS (+ optional gt_handle_visibility, default 1); class ids
      are 1-based indices into `class_names`, 0 (background) is ignored.
    class_names: foreground class names, id 1 first (no background entry).
    symmetric_names: classes that are symmetric about their y axis.
    iou_thresholds, degree_thresholds, shift_thresholds: the grids to evaluate; the defaults
      are the reference curves (IoU 0..1 by 0.01, 0..60 degrees, 0..10 cm by 0.5). Sentinels
      360 degrees and 100 cm are appended as in the reference.
    use_matches_for_pose: score poses only on pairs matched at IoU > iou_pose_thres.
    handle_mug: treat `mug_name` GTs with gt_handle_visibility == 0 as y-symmetric.

  Returns:
    NocsMetrics.
  """
  class_names = tuple(class_names)
  if not class_names or class_names[0].lower() in ("bg", "background"):
    raise ValueError(f"class_names must list foreground classes, id 1 first; got {class_names}")
  unknown = set(symmetric_names) - set(class_names)
  if unknown:
    raise ValueError(f"symmetric_names {sorted(unknown)} are not in class_names {class_names}")
  iou_thr = np.asarray(iou_thresholds, dtype=np.float64)
  deg_thr = np.append(np.asarray(degree_thresholds, dtype=np.float64), DEGREE_SENTINEL)
  cm_thr = np.append(np.asarray(shift_thresholds, dtype=np.float64), SHIFT_SENTINEL)
  match_thr = np.append(iou_thr, iou_pose_thres)
  num_classes = len(class_names)
  # Per class: lists of per-image arrays, concatenated at the end.
  acc = {k: [[] for _ in range(num_classes)] for k in ("scores", "iou", "iou_c", "pscores", "pose")}
  num_gt, num_pred, num_pose_gt = (np.zeros(num_classes, np.int64) for _ in range(3))
  num_images = 0
  for index, result in enumerate(results):
    source = str(result.get("result_path", f"results[{index}]"))
    r = _validate(result, source, num_classes)
    num_images += 1
    for c, name in enumerate(class_names):
      g, p = r.gt_class_ids == c + 1, r.pred_class_ids == c + 1
      if not (g.any() or p.any()):
        continue
      sel = np.nonzero(p)[0][np.argsort(r.pred_scores[p], kind="stable")[::-1]]
      scores, pred_rts, pred_scales = r.pred_scores[sel], r.pred_rts[sel], r.pred_scales[sel]
      gt_rts, gt_scales = r.gt_rts[g], r.gt_scales[g]
      symmetric = np.full(g.sum(), name in symmetric_names)
      if handle_mug and name == mug_name:
        symmetric |= r.gt_handle_visibility[g] == 0
      iou = pairwise_iou(pred_rts, pred_scales, gt_rts, gt_scales, symmetric)
      iou_c = pairwise_iou(pred_rts, pred_scales, gt_rts, gt_scales, symmetric, corrected=True)
      posed = r.pred_posed[sel]
      iou[~posed], iou_c[~posed] = 0.0, 0.0
      pred_match, gt_match = greedy_iou_match(iou, match_thr)
      keep_p, keep_g = np.ones(p.sum(), bool), np.ones(g.sum(), bool)
      if use_matches_for_pose:
        keep_p, keep_g = pred_match[-1] >= 0, gt_match[-1] >= 0
      errors = pairwise_pose_errors(pred_rts[keep_p], gt_rts[keep_g], symmetric[keep_g])
      errors[~posed[keep_p]] = np.inf  # only reachable with use_matches_for_pose=False
      pose_match, _ = greedy_pose_match(errors, deg_thr, cm_thr)
      acc["scores"][c].append(scores)
      acc["iou"][c].append(pred_match[:-1] >= 0)
      acc["iou_c"][c].append(greedy_iou_match(iou_c, iou_thr)[0] >= 0)
      acc["pscores"][c].append(scores[keep_p])
      acc["pose"][c].append(pose_match >= 0)
      num_gt[c] += g.sum()
      num_pred[c] += p.sum()
      num_pose_gt[c] += keep_g.sum()
  if num_gt.sum() == 0:
    raise ValueError(f"no ground-truth instance of {class_names} in {num_images} results")
  if np.any(num_gt == 0):
    missing = [n for n, k in zip(class_names, num_gt) if k == 0]
    warnings.warn(
      f"classes {missing} have no GT instance: AP NaN, left out of the mean", stacklevel=2
    )

  def ap(c: int, key: str, score_key: str, shape: tuple[int, ...], denom: int) -> np.ndarray:
    if num_gt[c] == 0:
      return np.full(shape, np.nan)
    if not acc[key][c]:
      return np.zeros(shape)
    matched = np.concatenate(acc[key][c], axis=-1)
    return average_precision(matched, np.concatenate(acc[score_key][c]), int(denom))

  t_shape, p_shape = (iou_thr.size,), (deg_thr.size, cm_thr.size)
  cs = range(num_classes)
  return NocsMetrics(
    class_names=class_names,
    iou_thresholds=iou_thr,
    degree_thresholds=deg_thr,
    shift_thresholds=cm_thr,
    iou_ap=np.stack([ap(c, "iou", "scores", t_shape, num_gt[c]) for c in cs]),
    iou_ap_corrected=np.stack([ap(c, "iou_c", "scores", t_shape, num_gt[c]) for c in cs]),
    pose_ap=np.stack([ap(c, "pose", "pscores", p_shape, num_pose_gt[c]) for c in cs]),
    num_gt=num_gt,
    num_pred=num_pred,
    num_pose_gt=num_pose_gt,
    num_images=num_images,
    settings={
      "symmetric_names": list(symmetric_names),
      "handle_mug": handle_mug,
      "use_matches_for_pose": use_matches_for_pose,
      "iou_pose_thres": iou_pose_thres,
    },
  )


def _json_list(values: np.ndarray) -> list:
  return [None if np.isnan(v) else float(v) for v in np.asarray(values, dtype=np.float64).ravel()]


def to_json(metrics: NocsMetrics) -> dict[str, Any]:
  """A JSON-ready dict, APs in percent, NaN as None.

  Layout: {"metrics": metrics.headline() (IoU10..IoU75, their "_corrected" twins, 5deg2cm ...
  10cm), "curves": {"iou" | "iou_corrected" | "rotation" | "translation": {"thresholds": [...],
  "ap": {class: [...], "mean": [...]}}}, "counts": {...}, "protocol": {...}}. "rotation" is AP
  vs degrees at the 100 cm sentinel and "translation" AP vs cm at the 360 degree sentinel,
  sentinels themselves excluded.
  """
  m = metrics

  def curve(thresholds: np.ndarray, ap: np.ndarray) -> dict[str, Any]:
    per_class = {n: _json_list(100 * a) for n, a in zip(m.class_names, ap)}
    return {
      "thresholds": thresholds.tolist(),
      "ap": per_class | {"mean": _json_list(100 * m.class_mean(ap))},
    }

  headline = {
    name: {k: (None if np.isnan(v) else v) for k, v in row.items()}
    for name, row in m.headline().items()
  }
  return {
    "metrics": headline,
    "curves": {
      "iou": curve(m.iou_thresholds, m.iou_ap),
      "iou_corrected": curve(m.iou_thresholds, m.iou_ap_corrected),
      "rotation": curve(m.degree_thresholds[:-1], m.pose_ap[:, :-1, -1]),
      "translation": curve(m.shift_thresholds[:-1], m.pose_ap[:, -1, :-1]),
    },
    "counts": {
      "num_images": int(m.num_images),
      "num_gt": dict(zip(m.class_names, m.num_gt.tolist())),
      "num_pred": dict(zip(m.class_names, m.num_pred.tolist())),
      "num_pose_gt": dict(zip(m.class_names, m.num_pose_gt.tolist())),
    },
    "protocol": {"class_names": list(m.class_names), **m.settings},
  }
