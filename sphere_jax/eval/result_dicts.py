"""The per-image result dict of the NOCS protocol: its keys, its checks, and its arrays.

A result is the dict NOCS, VI-Net and AG-Pose pickle per image (and `runner.write_results`
writes): `REQUIRED_KEYS`, plus an optional `gt_handle_visibility`. Two layers of checks, each
raising a ValueError that names the source (the file, or `results[i]`) and the field:

* `validate_result`, run by `nocs_metrics.compute_metrics` on every result, in memory or from a
  file: shapes, class ids in 0..C, finite values, bottom rows [0, 0, 0, 1], no singular 3x3
  block. It converts the dict to float64 `ResultArrays`, mapping VI-Net's "no pose" prediction
  [[I, 0], [0, 0, 0, 0]] (written for images without a valid instance) to an identity marked
  unposed: the reference divides by its w = 0 and gets an IoU of NaN or 0, never a match.
* `check_result_fields`, run by `results_io.load_results` on dicts read from files: the checks
  only a file can fail, because the project's own writers cannot produce them: class ids that
  are 0-based, scores that are not numbers, poses whose 3x3 block is not s R.
"""

from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from sphere_jax.data.formats import labels

REQUIRED_KEYS = (
  "gt_class_ids",
  "gt_RTs",
  "gt_scales",
  "pred_class_ids",
  "pred_scores",
  "pred_RTs",
  "pred_scales",
)


class ResultArrays(NamedTuple):
  """One result, validated: ids (int), RTs (K, 4, 4) and scales (K, 3) as float64."""

  gt_class_ids: np.ndarray
  gt_rts: np.ndarray
  gt_scales: np.ndarray
  gt_handle_visibility: np.ndarray
  pred_class_ids: np.ndarray
  pred_scores: np.ndarray
  pred_rts: np.ndarray
  pred_scales: np.ndarray
  pred_posed: np.ndarray  # (N,) bool: False for VI-Net's "no pose" RTs


def _unposed(rts: np.ndarray) -> np.ndarray:
  """(K,) bool: VI-Net's "no pose" placeholder [[I, 0], [0, 0, 0, 0]]. rts: (K, 4, 4)."""
  return np.all(rts[:, 3] == 0, axis=-1) & np.all(rts[:, :3, :3] == np.eye(3), (1, 2))


def validate_result(result: Mapping[str, Any], source: str, num_classes: int) -> ResultArrays:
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
      unposed = _unposed(rts)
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
  return ResultArrays(
    *arrays["gt"], visibility, arrays["pred"][0], scores, *arrays["pred"][1:], pred_posed
  )


def check_result_fields(result: Mapping[str, Any], source: str) -> None:
  """The checks of a result dict read from a file; a ValueError names `source` and the field.

  Class ids must be 1-based (0 is NOCS's background id, never a detection or a GT instance:
  0-based ids would score every class as its neighbour), scores numbers, and each 4x4 pose
  [s R | t; 0 0 0 1] (VI-Net's all-zero-bottom "no pose" placeholder passes; validate_result
  reads it); every array field numbers and `image_path` a string.
  """
  for side in ("gt", "pred"):
    ids = np.asarray(result[f"{side}_class_ids"]).reshape(-1)
    if ids.dtype.kind not in "iu" and not (ids.dtype.kind == "f" and np.all(ids == np.round(ids))):
      raise ValueError(f"{source}: {side}_class_ids must be integers, got dtype {ids.dtype}")
    if np.any(ids == 0):
      raise ValueError(
        f"{source}: {side}_class_ids holds 0 at index {int(np.flatnonzero(ids == 0)[0])}; "
        "result files use 1-based class ids (0-based ids would shift every class): add 1"
      )
    rts = np.asarray(result[f"{side}_RTs"])
    if rts.dtype.kind not in "iuf" or rts.size != 16 * ids.size:
      continue  # a shape or dtype validate_result reports
    rts = rts.astype(np.float64).reshape(-1, 4, 4)
    if side == "pred":
      rts[_unposed(rts)] = np.eye(4)
    labels.check_poses(source, f"{side}_RTs", rts)
  scores = np.asarray(result["pred_scores"])
  if scores.dtype.kind not in "biuf":
    raise ValueError(f"{source}: pred_scores must be numbers, got dtype {scores.dtype}")
  for key in ("image_path",):  # the one text field the protocol reads (overlays, messages)
    if key in result:
      labels.text(result, key, source)
  for key in (*REQUIRED_KEYS, "gt_handle_visibility", "gt_bboxes", "pred_bboxes"):
    if key in result and np.asarray(result[key]).dtype.kind not in "biuf":
      raise ValueError(
        f"{source}: {key} must be numbers, got dtype {np.asarray(result[key]).dtype}"
      )
