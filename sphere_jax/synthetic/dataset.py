"""Generates a synthetic dataset in the CAMERA25 layout, in parallel and deterministically.

Every image depends only on (seed, split, index) and every model on (seed, split, category,
index), each drawing from its own seeded RNG, so the bytes written are the same for any number
of workers. Besides the per-image files (see `writer`), the dataset root gets:

  camera/train_list_all.txt, camera/val_list_all.txt   every image ("train/00000/0000")
  camera/train_list.txt      the train images with at least one labelled instance
  obj_models/camera_train.pkl, camera_val.pkl   model_id -> (1024, 3) float32 NOCS - 0.5 points
  synthetic_info.json        what was generated (the hard split adds "difficulty", "hard")

With difficulty 'hard' (see `hard`), the test split's segmentation-results pickles hold
imperfect masks (and their boxes) as detections, `_depth.png` holds sensor-like depth, and
occluders join every scene; `_label.pkl`, `_mask.png` and `_coord.png` stay the exact GT.
"""

import contextlib
import json
import multiprocessing
import os
import pickle
from collections.abc import Iterable
from typing import NamedTuple

import cv2
import numpy as np

from sphere_jax.synthetic import hard as hard_lib
from sphere_jax.synthetic import labels, raster, render, scene, shapes, writer

VERSION = 1
MAX_ATTEMPTS = 20  # re-draws of an image whose instances are all too occluded (or too big)


class ImageSummary(NamedTuple):
  split: str
  index: int
  class_ids: list[int]  # labelled instances
  unlabelled: list[int]  # class ids of rendered instances below the pixel threshold
  hidden_handles: int  # labelled mugs with handle_visibility 0
  attempts: int


def render_image(
  seed: int,
  split: str,
  index: int,
  models_per_category: int,
  depth_noise: bool = False,
  difficulty: str = "standard",
) -> tuple[render.Frame, labels.Annotation, int]:
  """Frame and labels of one image, re-drawn (deterministically) until `labels.acceptable`.

  difficulty 'hard' adds the hard split's occluders; its sensor depth and imperfect
  detections come after the labels, in `hard_detections`.
  """
  hard = hard_lib.HARD if hard_lib.check_difficulty(difficulty) == "hard" else None
  for attempt in range(MAX_ATTEMPTS):
    frame = scene.sample_frame(
      seed, split, index, models_per_category, depth_noise, attempt, hard=hard
    )
    annotation = labels.annotate(frame)
    if labels.acceptable(annotation):
      break
  return frame, annotation, attempt + 1


def hard_detections(seed: int, split: str, index: int, frame, annotation):
  """The hard split's (frame with sensor depth, MaskCorruption), from the image's own RNG."""
  rng = np.random.default_rng([seed, 6, scene.SPLIT_CODES[split], index])
  return hard_lib.degrade(frame, annotation, rng)


def _image_task(args) -> ImageSummary:
  root, seed, split, index, models_per_category, depth_noise, difficulty = args
  frame, annotation, attempts = render_image(
    seed, split, index, models_per_category, depth_noise, difficulty
  )
  detections = None
  if difficulty == "hard":
    frame, corrupted = hard_detections(seed, split, index, frame, annotation)
    detections = corrupted.masks
  writer.write_frame(root, split, index, frame, annotation, detections)
  kept = set(annotation.instance_ids)
  return ImageSummary(
    split,
    index,
    list(annotation.class_ids),
    [i.model.category + 1 for i in frame.instances if i.inst_id not in kept],
    sum(1 for c, v in zip(annotation.class_ids, annotation.handle_visibility) if v == 0),
    attempts,
  )


def _model_task(args) -> tuple[str, bytes]:
  seed, split, category, index = args
  model = scene.get_model(seed, split, category, index)
  return model.name, shapes.model_points(model).tobytes()


def _init_worker() -> None:
  cv2.setNumThreads(1)  # one process per core already; OpenCV's own threads would oversubscribe


def _map(pool, fn, tasks: list) -> Iterable:
  """Ordered results of fn over tasks, in the pool's workers or (pool None) in this process."""
  return map(fn, tasks) if pool is None else pool.imap(fn, tasks, chunksize=4)


def generate(
  out: str,
  num_train: int,
  num_test: int,
  seed: int = 0,
  depth_noise: bool = False,
  workers: int = 2,
  train_models: int = 50,
  val_models: int = 10,
  progress=None,
  difficulty: str = "standard",
) -> dict:
  """Writes the dataset under `out` and returns the contents of synthetic_info.json.

  Args:
    out: dataset root (created if needed).
    num_train, num_test: images in camera/train and camera/val (the test split).
    seed: global seed.
    depth_noise: corrupt depth with sensor-like noise and holes.
    workers: processes (1 = in this process).
    train_models, val_models: procedural models per category in each split (disjoint).
    progress: optional callable(done_images, total_images).
    difficulty: 'standard' | 'hard' (`hard`: occluders, sensor depth and imperfect
      segmentation-results masks; the GT stays exact). 'standard' writes exactly what this
      generator always wrote.
  """
  if hard_lib.check_difficulty(difficulty) == "hard" and depth_noise:
    raise ValueError("difficulty='hard' has its own depth corruption: drop depth_noise")
  for name, value in (("num_train", num_train), ("num_test", num_test)):
    if value < 0:
      raise ValueError(f"{name} must be >= 0, got {value}")
  if train_models < 1 or val_models < 1:
    raise ValueError(f"train_models/val_models must be >= 1, got {train_models}/{val_models}")
  os.makedirs(os.path.join(out, "camera"), exist_ok=True)
  os.makedirs(os.path.join(out, "obj_models"), exist_ok=True)
  splits = (("train", num_train, train_models), ("val", num_test, val_models))
  model_tasks = {
    split: [(seed, split, c, i) for c in range(len(shapes.CATEGORIES)) for i in range(n)]
    for split, _, n in splits
  }
  image_tasks = [
    (out, seed, split, i, n_models, depth_noise, difficulty)
    for split, n_images, n_models in splits
    for i in range(n_images)
  ]
  # spawn, not fork: callers (train.py) may have JAX's threads running.
  pool = None
  if workers > 1:
    pool = multiprocessing.get_context("spawn").Pool(workers, initializer=_init_worker)
  with pool or contextlib.nullcontext():
    for split, tasks in model_tasks.items():
      # Points travel as raw bytes: arrays unpickled from a worker carry a non-canonical dtype
      # object, which would change the pickle's bytes with the worker count.
      points = {
        k: np.frombuffer(v, np.float32).reshape(-1, 3).copy()
        for k, v in _map(pool, _model_task, tasks)
      }
      with open(os.path.join(out, "obj_models", f"camera_{split}.pkl"), "wb") as f:
        pickle.dump(points, f, protocol=writer.PICKLE_PROTOCOL)
    summaries = []
    for done, summary in enumerate(_map(pool, _image_task, image_tasks)):
      summaries.append(summary)
      if progress is not None:
        progress(done + 1, len(image_tasks))
  info = _write_lists_and_info(
    out, summaries, seed, depth_noise, num_train, num_test, train_models, val_models, difficulty
  )
  return info


def _write_lists_and_info(
  out, summaries, seed, depth_noise, num_train, num_test, train_models, val_models, difficulty
) -> dict:
  def write_list(name, keys):
    with open(os.path.join(out, "camera", name), "w") as f:
      f.writelines(k + "\n" for k in keys)

  train = [s for s in summaries if s.split == "train"]
  val = [s for s in summaries if s.split == "val"]
  write_list("train_list_all.txt", [writer.image_key("train", s.index) for s in train])
  write_list("train_list.txt", [writer.image_key("train", s.index) for s in train if s.class_ids])
  write_list("val_list_all.txt", [writer.image_key("val", s.index) for s in val])

  def counts(items, field):
    ids = [c for s in items for c in getattr(s, field)]
    return {name: ids.count(k + 1) for k, name in enumerate(shapes.CATEGORIES)}

  cam = raster.CAMERA25
  info = {
    "generator": "sphere_jax.synthetic",
    "version": VERSION,
    "seed": seed,
    "depth_noise": depth_noise,
    "num_images": {"train": num_train, "val": num_test},
    "images_per_scene": scene.IMAGES_PER_SCENE,
    "models_per_category": {"train": train_models, "val": val_models},
    "labelled_instances": {"train": counts(train, "class_ids"), "val": counts(val, "class_ids")},
    "unlabelled_instances": {
      "train": counts(train, "unlabelled"),
      "val": counts(val, "unlabelled"),
    },
    "mugs_with_hidden_handle": {
      "train": sum(s.hidden_handles for s in train),
      "val": sum(s.hidden_handles for s in val),
    },
    "images_without_labels": {
      "train": sum(not s.class_ids for s in train),
      "val": sum(not s.class_ids for s in val),
    },
    "redrawn_images": sum(s.attempts > 1 for s in summaries),
    "categories": list(shapes.CATEGORIES),
    "synsets": list(shapes.SYNSETS),
    "intrinsics": [cam.fx, cam.fy, cam.cx, cam.cy],
    "image_size": [cam.height, cam.width],
    "min_valid_pixels": labels.MIN_PIXELS,
    "handle_visible_rule": (
      f">= {labels.HANDLE_MIN_PIXELS} handle pixels and >= "
      f"{labels.HANDLE_MIN_FRACTION:.0%} of the mug's visible pixels"
    ),
    "conventions": {
      "pose": "p_cam = scale * R @ (nocs - 0.5) + t, OpenCV camera frame, metres",
      "nocs_frame": "y up, tight box centred at 0.5 with diagonal 1",
      "symmetric_about_y": ["bottle", "bowl", "can"],
      "mug": "handle along +x, mirror-symmetric about the xy-plane",
      "camera": "lens along +z (front faces +z)",
      "laptop": "hinge along x at -z, screen and keyboard face +z",
      "unlabelled_instances": "in _mask.png and _meta.txt, not in _label.pkl or results pkl",
    },
  }
  if difficulty != "standard":  # the standard split's info stays byte-identical
    info["difficulty"] = difficulty
    info["hard"] = hard_lib.HARD.to_json()
  with open(os.path.join(out, "synthetic_info.json"), "w") as f:
    json.dump(info, f, indent=2)
    f.write("\n")
  return info
