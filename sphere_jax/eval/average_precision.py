"""VOC all-point average precision and the threshold grids the NOCS protocol evaluates it on.

The AP is NOCS `utils.py` `compute_ap_from_matches_scores` (as VI-Net and AG-Pose call it from
`utils/evaluation_utils.py`): precision made monotone, summed over the recall steps, recall
in float32 as the reference computes it. The default grids are the reference curves: IoU 0..1
by 0.01, 0..60 degrees, 0..10 cm by 0.5. The pose grid gets a 360 degree and a 100 cm sentinel
appended, so "5deg" is (5, 100) and "2cm" is (360, 2).
"""

from collections.abc import Sequence

import numpy as np

DEFAULT_IOU_THRESHOLDS = tuple(i / 100 for i in range(101))
DEFAULT_DEGREE_THRESHOLDS = tuple(float(d) for d in range(61))
DEFAULT_SHIFT_THRESHOLDS = tuple(i / 2 for i in range(21))
DEGREE_SENTINEL = 360.0
SHIFT_SENTINEL = 100.0


def pose_grid(
  degree_thresholds: Sequence[float], shift_thresholds: Sequence[float]
) -> tuple[np.ndarray, np.ndarray]:
  """(D + 1,) degree and (S + 1,) cm thresholds as float64, each with its sentinel appended."""
  return (
    np.append(np.asarray(degree_thresholds, dtype=np.float64), DEGREE_SENTINEL),
    np.append(np.asarray(shift_thresholds, dtype=np.float64), SHIFT_SENTINEL),
  )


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
