"""Runs a test set through a `Predictor` and writes one standard NOCS result pickle per image.

The pickles carry the keys of the NOCS / SPD result files (SPD `evaluate.py`): gt_* copied
from the test source, pred_* from the predictor, RTs with 3x3 = R ||s||, scales s / ||s||, so
`evaluate.py --results` and other methods' scorers read them alike. Only valid detections
(> 16 mask pixels with depth) are written as predictions: an image without one gets empty
prediction arrays rather than VI-Net's identity-pose placeholders, which would only add false
positives.

Which detections are scored is the source's (`masks`): the paper's REAL275 / CAMERA25 protocol
uses the Mask R-CNN segmentation results that DPDN uses (paper §4.1), 'mrcnn'; 'gt' puts the
ground-truth instance masks in their place (HouseCat6D's protocol, AG-Pose
`provider/housecat6d_dataset.py`). `RunStats.masks` carries the choice to the report, whose
row names then say "GT masks".
"""

import os
import pickle
from typing import NamedTuple

import numpy as np

from sphere_jax import logs
from sphere_jax import progress as progress_lib
from sphere_jax.data import eval_sampling
from sphere_jax.data.formats import detections
from sphere_jax.eval import manifest as manifest_lib
from sphere_jax.geometry import rotations as geometry_rotations
from sphere_jax.inference import Predictor, pose_matrices
from sphere_jax.io import atomic_write
from sphere_jax.models.nocs_frame import nocs_targets


class RunStats(NamedTuple):
  images: int
  instances: int
  skipped: int  # detections without enough valid depth pixels
  # With ground-truth masks, detection j is ground truth instance j, so the predicted NOCS
  # can be scored directly (the paper's NOCS-error table): per instance (K, M, 3) arrays.
  pred_nocs: np.ndarray | None
  gt_nocs: np.ndarray | None
  masks: str  # 'gt' | 'mrcnn': which detections were estimated (the source's)
  removed: int = 0  # result pickles of an earlier run removed from out_dir first
  impossible: int = 0  # predictions with a box side <= 0 (an undertrained model), written as is


def _write_pickle(path: str, result: dict) -> None:
  atomic_write.write_bytes(path, pickle.dumps(result))


def _result(image: detections.TestImage, keep: np.ndarray, rts, scales) -> dict:
  return {
    "image_path": image.prefix,
    "gt_class_ids": image.gt_class_ids,
    "gt_bboxes": image.gt_bboxes,
    "gt_RTs": image.gt_RTs,
    "gt_scales": image.gt_scales,
    "gt_handle_visibility": image.gt_handle_visibility,
    "pred_class_ids": (image.class_ids[keep] + 1).astype(np.int32),
    "pred_bboxes": image.bboxes[keep],
    "pred_scores": image.scores[keep],
    "pred_RTs": rts.astype(np.float32),
    "pred_scales": scales.astype(np.float32),
  }


def write_results(
  predictor: Predictor,
  source,
  out_dir: str,
  *,
  max_images: int | None = None,
  gt_masks: bool | None = None,
  progress: bool = True,
) -> RunStats:
  """Predicts every test image of `source` and writes `<out_dir>/<image name>.pkl`.

  `out_dir` is this run's alone: result pickles an earlier run left there are removed first, and
  its `manifest.json` (`eval.manifest`) records the images planned, then the files written, so
  `evaluate.py --results` can tell a folder cut short or mixed.

  Args:
    gt_masks: whether `source`'s detections are the ground-truth instances (then NOCS errors
      are collected too); default: the source's own `masks` attribute ('gt' when it has none,
      as HouseCat6D's source). A value contradicting the source raises ValueError.
  """
  source_masks = getattr(source, "masks", "gt")
  if gt_masks is not None and gt_masks != (source_masks == "gt"):
    raise ValueError(
      f"write_results(gt_masks={gt_masks}) but the test source reads {source_masks!r} masks"
    )
  gt_masks = source_masks == "gt"
  num = len(source) if max_images is None else min(max_images, len(source))
  removed = manifest_lib.remove_stale(out_dir) if os.path.isdir(out_dir) else 0
  manifest = manifest_lib.start(out_dir, num, writer="evaluate.py", masks=source_masks)
  written: list[str] = []
  done_images = 0
  pending: list[tuple[detections.TestImage, np.ndarray]] = []
  samples: list = []
  pred_nocs, gt_nocs = [], []
  instances = skipped = impossible = 0

  def flush():
    nonlocal samples, pending, impossible
    if samples:
      out = predictor.predict_samples(samples)
      rts, scales = pose_matrices(out)
      impossible += int(np.count_nonzero(~np.all(np.asarray(out.size) > 0, axis=-1)))
    offset = 0
    for image, keep in pending:
      k = int(keep.sum())
      sl = slice(offset, offset + k)
      empty = (np.zeros((0, 4, 4)), np.zeros((0, 3)))
      r, s = (rts[sl], scales[sl]) if k else empty
      _write_pickle(os.path.join(out_dir, image.name), _result(image, keep, r, s))
      written.append(os.path.normpath(image.name))
      if gt_masks and k:
        pred_nocs.append(out.nocs[sl])
        gt_rot = image.gt_RTs[keep][:, :3, :3]
        gt_rot = geometry_rotations.split_scale(gt_rot)[0]
        gt_nocs.append(_gt_nocs(predictor, gt_rot, image.symmetric[keep]))
      offset += k
    samples, pending = [], []

  def where_it_stopped() -> str:
    return (
      f"at image {done_images + 1} of {num}; {len(written)} result files are in {out_dir}, "
      f"which its {manifest_lib.MANIFEST} marks unfinished"
    )

  with logs.interrupt_note(where_it_stopped):
    for i in progress_lib.track(range(num), desc="predict", unit="image", enabled=progress):
      done_images = i
      image = source[i]
      keep = np.zeros(len(image.class_ids), bool)
      for j in np.flatnonzero(image.valid):
        record = detections.detection_record(image, int(j))
        # The one test-time sampling rule: the same detection gives the same sample (and pose)
        # here as in `Predictor.predict` / predict.py, whatever its position.
        s = eval_sampling.sample_for_eval(
          record, predictor.num_points, predictor.crop_size, predictor.seed
        )
        if s is None:
          continue
        keep[j] = True
        samples.append(s)
        instances += 1
      skipped += int(len(keep) - keep.sum())
      pending.append((image, keep))
      if len(samples) >= predictor.batch_size:
        flush()
    flush()
  manifest_lib.finish(out_dir, manifest, written)
  cat = lambda xs: np.concatenate(xs) if xs else None
  return RunStats(
    num, instances, skipped, cat(pred_nocs), cat(gt_nocs), source_masks, removed, impossible
  )


def _gt_nocs(predictor: Predictor, rotations: np.ndarray, symmetric: np.ndarray) -> np.ndarray:
  """O_gt = R^T A per instance, symmetric rotations canonicalised as in training."""
  anchors = predictor.anchors
  rots = [
    geometry_rotations.canonicalize_y_symmetric(r) if sym else r
    for r, sym in zip(rotations, symmetric)
  ]
  return np.asarray(nocs_targets(anchors, np.stack(rots)))
