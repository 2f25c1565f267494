"""The scored NOCS table: per-class AP over the threshold grids, its named metrics and JSON form.

`nocs_metrics.compute_metrics` fills a `NocsMetrics`; this module only reads one. The mean over
classes is unweighted and leaves out classes with no GT instance (their AP is NaN), as the
published tables average them. The named metrics are the columns those tables print: IoU25,
IoU50, ..., 5deg2cm, ..., where "5deg" is 5 degrees at the 100 cm sentinel and "2cm" 2 cm at the
360 degree sentinel.
"""

from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from sphere_jax.eval.average_precision import DEGREE_SENTINEL, SHIFT_SENTINEL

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
