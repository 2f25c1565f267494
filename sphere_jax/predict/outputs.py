"""What `predict.py` writes per image, each file whole or not at all (tmp file + os.replace).

* `<stem>_poses.json`: per posed instance its class (name, 1-based id), rotation R (3x3, object
  -> camera), translation t and box size in metres (camera frame: x right, y down, z forward),
  score = the RANSAC inlier ratio, the detection score, the mask index and its box; masks that
  gave no pose are listed under "skipped" with the reason; physically impossible poses are
  flagged ("impossible: ..."): a non-finite one under "skipped" with its values, one with a box
  side <= 0 (an undertrained model) in "instances" with an "impossible" key.
* `results_<stem>.pkl`: a NOCS-format result (the keys NOCS / SPD `evaluate.py` read, as
  `eval/runner.py` writes them): pred_RTs (4x4 with the 3x3 block R ||s||), pred_scales
  (s / ||s||), pred_class_ids (1-based), pred_scores (the detection scores: 1 for masks without
  one, as the GT-mask protocol), pred_bboxes, and the gt_* block of a results pickle input (empty
  arrays otherwise), so `evaluate.py --results OUT` reads the folder.
* `<stem>_overlay.png`: the colour image with each predicted box, its class name and a legend.
"""

import json
import os
import pickle
from collections.abc import Sequence

import cv2
import numpy as np

from sphere_jax.eval import visualize
from sphere_jax.inference import PosePrediction, pose_matrices
from sphere_jax.io.atomic_write import write_bytes
from sphere_jax.predict.masks import Instances

# Predictor.predict returns None for a mask with 16 valid depth pixels or fewer.
NO_POSE_REASON = "16 or fewer mask pixels with depth"
# Physically impossible poses are flagged. A non-finite one (degenerate weights) is reported
# with its values but never written as a result (no scorer reads NaN); one with a box side <= 0
# (an undertrained model) is written as evaluate.py writes it, flagged in the poses file.
NOT_FINITE_REASON = "impossible: the model's pose is not finite"
NOT_POSITIVE_REASON = "impossible: a side of the model's box size is not positive (undertrained?)"


def skip_reason(pose: PosePrediction | None) -> str | None:
  """Why an instance has no usable pose (None: it has one)."""
  if pose is None:
    return NO_POSE_REASON
  fields = (pose.rotation, pose.translation, pose.size)
  if not all(np.all(np.isfinite(f)) for f in fields):
    return NOT_FINITE_REASON
  return None


def impossible_reason(pose: PosePrediction | None) -> str | None:
  """Why a pose cannot be physical (not finite, a box side <= 0); None: nothing seen."""
  if pose is None:
    return None
  if skip_reason(pose) == NOT_FINITE_REASON:
    return NOT_FINITE_REASON
  return NOT_POSITIVE_REASON if not np.all(np.asarray(pose.size) > 0) else None


def to_json(value, indent: str = "") -> str:
  """Indented JSON with each vector (a list of numbers) on one line; floats keep every digit."""
  inner = indent + "  "
  if isinstance(value, dict) and value:
    items = [f"{inner}{json.dumps(str(k))}: {to_json(v, inner)}" for k, v in value.items()]
    return "{\n" + ",\n".join(items) + f"\n{indent}}}"
  numbers = isinstance(value, list) and all(isinstance(v, (int, float)) for v in value)
  if isinstance(value, list) and value and not numbers:
    return "[\n" + ",\n".join(inner + to_json(v, inner) for v in value) + f"\n{indent}]"
  return json.dumps(value, allow_nan=False)


def _floats(array) -> list:
  return np.asarray(array, np.float64).tolist()


def _finite_or_text(values: dict) -> dict:
  """JSON has no NaN or inf: those numbers are written as the strings 'nan', 'inf', '-inf'."""

  def clean(v):
    if isinstance(v, list):
      return [clean(x) for x in v]
    return v if np.isfinite(v) else str(v)

  return {k: clean(v) for k, v in values.items()}


def poses_document(
  files,
  instances: Instances,
  poses: Sequence[PosePrediction | None],
  class_names: Sequence[str],
  intrinsics: np.ndarray,
) -> dict:
  """The `<stem>_poses.json` content (plain JSON types)."""
  posed, skipped = [], []
  for j, pose in enumerate(poses):
    cls = int(instances.class_ids[j])
    entry = {
      "mask_index": j,
      "source": instances.sources[j],
      "class_name": class_names[cls],
      "class_id": cls + 1,
    }
    reason = skip_reason(pose)
    if reason == NOT_FINITE_REASON:  # flagged with what the model said
      values = {k: _floats(getattr(pose, k)) for k in ("rotation", "translation", "size")}
      skipped.append({**entry, "reason": reason, **_finite_or_text(values)})
      continue
    if reason is not None:
      skipped.append({**entry, "reason": reason})
      continue
    flag = impossible_reason(pose)
    if flag is not None:
      entry["impossible"] = flag
    posed.append(
      {
        **entry,
        "rotation": _floats(pose.rotation),
        "translation": _floats(pose.translation),
        "size": _floats(pose.size),
        "score": float(pose.inlier_ratio),
        "detection_score": float(instances.scores[j]),
        "bbox": np.asarray(instances.bboxes[j]).astype(int).tolist(),
      }
    )
  return {
    "image": {
      "rgb": files.rgb,
      "depth": files.depth,
      "masks": files.masks,
      "meta": files.meta,
      "intrinsics": _floats(intrinsics),
    },
    "units": "metres; camera frame x right, y down, z forward; rotation maps object to camera",
    "instances": posed,
    "skipped": skipped,
  }


def result_dict(
  files, instances: Instances, poses: Sequence[PosePrediction | None]
) -> tuple[dict, np.ndarray]:
  """(the NOCS result dict, (K,) bool: which instances it holds as predictions)."""
  keep = np.array([skip_reason(p) is None for p in poses], bool).reshape(-1)
  kept = [p for p, k in zip(poses, keep) if k]
  if kept:
    stacked = PosePrediction(*(np.stack(f) for f in zip(*kept)))
    rts, scales = pose_matrices(stacked)
  else:
    rts, scales = np.zeros((0, 4, 4), np.float32), np.zeros((0, 3), np.float32)
  gt = instances.ground_truth or {
    "gt_class_ids": np.zeros(0, np.int32),
    "gt_bboxes": np.zeros((0, 4), np.int32),
    "gt_RTs": np.zeros((0, 4, 4), np.float32),
    "gt_scales": np.zeros((0, 3), np.float32),
    "gt_handle_visibility": np.zeros(0, np.int32),
  }
  prefix = files.rgb[: -len("_color.png")] if files.rgb.endswith("_color.png") else files.rgb
  result = {
    "image_path": prefix,
    **gt,
    "pred_class_ids": (instances.class_ids[keep] + 1).astype(np.int32),
    "pred_bboxes": instances.bboxes[keep].astype(np.int32),
    "pred_scores": instances.scores[keep].astype(np.float32),
    "pred_RTs": rts.astype(np.float32),
    "pred_scales": scales.astype(np.float32),
  }
  return result, keep


def overlay_image(
  rgb: np.ndarray, intrinsics: np.ndarray, result: dict, class_names: Sequence[str]
) -> np.ndarray:
  """The colour image with the predicted boxes, their class names and a legend (RGB uint8)."""
  return visualize.draw_predictions(
    rgb,
    intrinsics,
    result["pred_RTs"],
    result["pred_scales"],
    pred_class_ids=result["pred_class_ids"],
    class_names=class_names,
  )


def output_paths(out_dir: str, stem: str) -> tuple[str, str, str]:
  """(poses JSON, result pickle, overlay PNG) of image `stem`."""
  return (
    os.path.join(out_dir, f"{stem}_poses.json"),
    os.path.join(out_dir, f"results_{stem}.pkl"),
    os.path.join(out_dir, f"{stem}_overlay.png"),
  )


def write_image_outputs(
  out_dir: str,
  files,
  rgb: np.ndarray,
  intrinsics: np.ndarray,
  instances: Instances,
  poses: Sequence[PosePrediction | None],
  class_names: Sequence[str],
) -> tuple[str, str, str]:
  """Writes the three files of one image; returns their paths."""
  json_path, pickle_path, overlay_path = output_paths(out_dir, files.stem)
  document = poses_document(files, instances, poses, class_names, intrinsics)
  result, _ = result_dict(files, instances, poses)
  overlay = overlay_image(rgb, intrinsics, result, class_names)
  ok, png = cv2.imencode(".png", cv2.cvtColor(overlay, cv2.COLOR_RGB2BGR))
  if not ok:
    raise OSError(f"cannot encode the overlay of {files.rgb}")
  write_bytes(json_path, (to_json(document) + "\n").encode())
  write_bytes(pickle_path, pickle.dumps(result))
  write_bytes(overlay_path, png.tobytes())
  return json_path, pickle_path, overlay_path
