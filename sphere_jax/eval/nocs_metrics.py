"""The standard NOCS evaluation protocol: per-image result dicts to 3D IoU and degree/cm AP.

A vectorised re-implementation of NOCS `utils.py` `compute_degree_cm_mAP` in the form VI-Net and
AG-Pose use it (`utils/evaluation_utils.py` `compute_independent_mAP`,
`utils/housecat6d_eval_utils.py`), plus the "CATRE" IoU they print beside it
(`utils/CATRE_evaluation_utils.py`). This module is the entry point: `compute_metrics` runs the
steps below per class and image and fills the table; each step lives in its own module, and the
names callers use are re-exported here (docs/conventions.md#evaluation states the rules):

* `result_dicts`: check each result dict and convert it to arrays.
* `iou`: 3D IoU of every prediction with every GT (the NOCS axis=0 corner quirk for the headline
  IoU, the corrected CATRE IoU beside it), the *predicted* RT swept about its own y axis for
  y-symmetric classes and for mugs whose handle is not visible.
* `matching`: predictions visited by descending score, greedily matched on IoU at every IoU
  threshold; pose errors only on pairs matched at IoU > `iou_pose_thres` (0.1), whose matched
  GTs are the pose recall denominator (the reference's "Pose_Only" mode); greedy degree/cm
  matching on the (degree, cm) grid.
* `average_precision`: VOC all-point AP per class over the threshold grids.
* `metrics_table`: the `NocsMetrics` table, its unweighted class mean, named metrics and JSON.

Where the reference is ill-defined we chose, and say so: score ties are broken by reverse input
order (NumPy's argsort()[::-1] for short arrays; the reference's order for long tied arrays
depends on the NumPy build); the y-axis angle is clipped before arccos (the reference can give
NaN there, which its `>` tests treat as a match, i.e. like an error of 0); a class with no GT
instance in the whole set gets AP NaN and is left out of the mean, with a warning (the reference
gives 0 or NaN). VI-Net's "no pose" prediction RT [[I, 0], [0, 0, 0, 0]] (written for images
without a valid instance) gets IoU 0 and never matches, which is what its w = 0 division does
in the reference.
"""

import warnings
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

from sphere_jax import config
from sphere_jax.eval.average_precision import (
  DEFAULT_DEGREE_THRESHOLDS,
  DEFAULT_IOU_THRESHOLDS,
  DEFAULT_SHIFT_THRESHOLDS,
  DEGREE_SENTINEL,
  SHIFT_SENTINEL,
  average_precision,
  pose_grid,
)
from sphere_jax.eval.iou import NUM_SYMMETRY_ROTATIONS, box_corners, pairwise_iou, transform_points
from sphere_jax.eval.matching import greedy_iou_match, greedy_pose_match, pairwise_pose_errors
from sphere_jax.eval.metrics_table import IOU_METRICS, POSE_METRICS, NocsMetrics, to_json
from sphere_jax.eval.result_dicts import REQUIRED_KEYS, validate_result

__all__ = [
  "DEFAULT_DEGREE_THRESHOLDS",
  "DEFAULT_IOU_THRESHOLDS",
  "DEFAULT_SHIFT_THRESHOLDS",
  "DEGREE_SENTINEL",
  "IOU_METRICS",
  "NUM_SYMMETRY_ROTATIONS",
  "POSE_METRICS",
  "PROTOCOLS",
  "REQUIRED_KEYS",
  "SHIFT_SENTINEL",
  "NocsMetrics",
  "Protocol",
  "average_precision",
  "box_corners",
  "compute_metrics",
  "greedy_iou_match",
  "greedy_pose_match",
  "pairwise_iou",
  "pairwise_pose_errors",
  "to_json",
  "transform_points",
]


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
  deg_thr, cm_thr = pose_grid(degree_thresholds, shift_thresholds)
  match_thr = np.append(iou_thr, iou_pose_thres)
  num_classes = len(class_names)
  # Per class: lists of per-image arrays, concatenated at the end.
  acc = {k: [[] for _ in range(num_classes)] for k in ("scores", "iou", "iou_c", "pscores", "pose")}
  num_gt, num_pred, num_pose_gt = (np.zeros(num_classes, np.int64) for _ in range(3))
  num_images = 0
  for index, result in enumerate(results):
    source = str(result.get("result_path", f"results[{index}]"))
    r = validate_result(result, source, num_classes)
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
