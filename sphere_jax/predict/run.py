"""The loop of `predict.py`: for each image, read it, predict its instances, write its files.

The model is a `Predictor` (a training workdir) or an exported model (`inference.load_exported`):
anything with `.predict(rgb, depth, intrinsics, masks, class_ids, *, symmetric, depth_scale)`.
An image is read and checked whole before it is predicted, and its files are written after, each
atomically: a bad input stops the run with an error naming the file or flag, and leaves only
the complete outputs of the images before it.
"""

import os
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from sphere_jax import logs, progress
from sphere_jax.data import datasets, depth_units
from sphere_jax.data.formats import images
from sphere_jax.eval import manifest
from sphere_jax.predict import inputs, masks, outputs

FILL_DEPTH = ("auto", "on", "off")


class RunSummary(NamedTuple):
  images: int
  instances: int  # posed instances
  skipped: int  # masks without enough depth pixels for a pose
  out_dir: str
  impossible: int = 0  # flagged poses: not finite (not written) or with a box side <= 0


def check_no_overwrite(files: Sequence[inputs.ImageFiles], out_dir: str, overwrite: bool) -> None:
  """Refuses to replace another run's outputs (scene after scene into one --out, each with a
  0000.png) unless `overwrite`; names the first such file."""
  if overwrite:
    return
  taken = [p for f in files for p in outputs.output_paths(out_dir, f.stem) if os.path.exists(p)]
  if taken:
    raise ValueError(
      f"--out {out_dir} already holds {len(taken)} output files of these image names (first: "
      f"{taken[0]}), written by an earlier run: give each scene its own --out, or pass "
      "--overwrite to replace them"
    )


def class_names_of(model) -> tuple[str, ...]:
  """The model's class names, index = 0-based class id (a Predictor's and an exported model's
  `class_names`)."""
  names = tuple(model.class_names)
  if not names:
    raise ValueError("the model names no classes")
  return names


def fills_test_depth(model) -> bool:
  """Whether the model's test reader fills depth holes (`datasets.test_source`'s rule: REAL275
  with data.fill_holes, HouseCat6D with data.fill_holes, CAMERA25 / synthetic with
  data.fill_holes_camera), so `--fill_depth auto` predicts what `evaluate.py` predicts."""
  cfg = getattr(model, "config", None)
  if cfg is None:  # an exported model: its metadata may say; else the raw depth
    return bool(getattr(model, "fill_holes", False))
  return datasets.fills_test_holes(cfg.data)


def _check_depth_unit(depth: np.ndarray, masks: np.ndarray, depth_scale: float, path: str):
  """The plausibility check of the depth unit (`data/depth_units.py`), named for this CLI."""
  problem = depth_units.object_depth_problem(depth, np.any(masks, axis=0) if len(masks) else
                                             np.zeros(depth.shape, bool))  # fmt: skip
  if problem:
    raise ValueError(
      f"--depth {path} with --depth_scale {depth_scale:g}: {problem}: pass the metres per depth "
      f"unit as --depth_scale (0.001: millimetres, the default; 1: metres; 0.0001: 0.1 mm)"
    )


def predict_images(
  model,
  files: Sequence[inputs.ImageFiles],
  out_dir: str,
  *,
  intrinsics: inputs.Intrinsics,
  classes: np.ndarray | None = None,
  depth_scale: float = 0.001,
  fill_depth: str = "auto",
  show_progress: bool = True,
  overwrite: bool = True,
) -> RunSummary:
  """Predicts every image of `files` and writes its three output files under `out_dir`, and
  lists the result pickles in its manifest.json (`eval.manifest`, merged with an earlier
  run's). `overwrite=False`: refuse (ValueError) where an output file already exists."""
  if fill_depth not in FILL_DEPTH:
    raise ValueError(f"--fill_depth must be one of {FILL_DEPTH}, got {fill_depth!r}")
  inputs.check_depth_scale(depth_scale)
  fill = fill_depth == "on" or (fill_depth == "auto" and fills_test_depth(model))
  class_names = class_names_of(model)
  if classes is not None and len(classes) and int(np.max(classes)) >= len(class_names):
    raise ValueError(f"--classes: ids {classes.tolist()} outside this model's {len(class_names)}")
  check_no_overwrite(files, out_dir, overwrite)
  posed = skipped = impossible = 0
  record, written = None, []

  def where_it_stopped() -> str:
    return f"at image {len(written) + 1} of {len(files)}; the outputs so far are in {out_dir}"

  with logs.interrupt_note(where_it_stopped):
    for image in progress.track(files, desc="predict", unit="image", enabled=show_progress):
      rgb, k, found, poses = _predict_one(model, image, intrinsics, classes, depth_scale, fill,
                                          len(class_names))  # fmt: skip
      if record is None:  # a first image that fails leaves --out as it was
        record = manifest.start(out_dir, len(files), writer="predict.py", merge=True)
      outputs.write_image_outputs(out_dir, image, rgb, k, found, poses, class_names)
      written.append(os.path.basename(outputs.output_paths(out_dir, image.stem)[1]))
      reasons = [outputs.skip_reason(p) for p in poses]
      posed += reasons.count(None)
      skipped += reasons.count(outputs.NO_POSE_REASON)
      impossible += sum(outputs.impossible_reason(p) is not None for p in poses)
  if record is not None:
    manifest.finish(out_dir, record, written)
  return RunSummary(len(files), posed, skipped, out_dir, impossible)


def _predict_one(model, image, intrinsics, classes, depth_scale, fill, num_classes):
  """Reads and predicts one image: (rgb, intrinsics, its masks' Instances, their poses)."""
  rgb = inputs.load_rgb(image.rgb)
  depth = inputs.load_depth_as_stored(image.depth, depth_scale)
  images.check_size(image.depth, depth, rgb.shape[:2], image.rgb)
  k = intrinsics.for_image(image.rgb)
  found = masks.read_instances(
    image.masks,
    rgb.shape[:2],
    num_classes,
    classes=classes,
    meta=image.meta,
    rgb_path=image.rgb,
  )
  _check_depth_unit(depth, found.masks, depth_scale, image.depth)
  with np.errstate(invalid="ignore"):
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0))
  if fill:
    depth = images.fill_missing(depth)
  poses = []
  if len(found.masks):
    try:
      # depth is metres already (inputs.load_depth applied --depth_scale). The boxes place
      # each crop window: a results pickle's own boxes, as evaluate.py uses them.
      poses = model.predict(
        rgb, depth, k, found.masks, found.class_ids, depth_scale=1.0, bboxes=found.bboxes
      )
    except ValueError as e:
      raise ValueError(f"{image.rgb}: {e}") from e
  return rgb, k, found, poses
