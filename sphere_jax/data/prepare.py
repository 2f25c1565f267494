"""Derives the `*_label.pkl` and list files the NOCS readers need from the official downloads.

    python -m sphere_jax.cli.prepare --root=DIR \
        [--splits=camera_train,camera_val,real_train,real_test] [--seed=0] [--workers=4]

For each split it reads (or, when missing, writes) `<source>/<split>_list_all.txt`, then for
every image computes the per-instance pose and size from the NOCS map, depth and object
models, writes `<prefix>_label.pkl` (DPDN's keys, `nocs.write_label`) and lists the images
that got a label in `<source>/<split>_list.txt` (e.g. camera/train_list.txt), then prints
what it skipped and why. It follows Self-DPDN's `data_processing.py` (itself SPD's):

* Pose. CAMERA: similarity transform from the NOCS points (coord - 0.5) of the mask pixels
  with depth to their back-projected depth points, by Umeyama inside RANSAC (128
  hypotheses of 5 points, inlier threshold a tenth of the NOCS point diameter times the
  hypothesis scale, refit on the best inlier set, failure below 10% inliers), so the
  scale is the NOCS -> metric factor. REAL (the official release ships no train poses):
  `cv2.solvePnP` of scale * (coord - 0.5) against the pixels of the whole mask, with the
  scale ||dims|| from the model's bbox file `obj_models/real_<split>/<model>.txt`; if that
  file is missing, the CAMERA Umeyama path instead. An image where any alignment fails is
  skipped, as DPDN does.
* Size (NOCS-normalised dims; metric size = scale * size). CAMERA: `bbox.txt` row 0 - row 1
  of `obj_models/<split>/<synset>/<model>/` when present (DPDN), else twice the largest
  |coordinate| of the model's points in `obj_models/camera_<split>.pkl` (SPD's
  `model_sizes`; for SPD's re-centred mug models this differs slightly from bbox.txt).
  REAL: dims / ||dims|| from the bbox file, else the same rule on `real_<split>.pkl`.
* Filtering: meta lines of class 0 or absent from the mask are ignored; the broken mug
  model b9be7cfe653740eb7633a2dd89cec754 is dropped; instances with < 64 mask pixels with
  depth are dropped; an image with an instance box wider than 600 or taller than 440
  pixels (a CAMERA rendering error) or without instances is dropped.
The pose fits themselves (Umeyama in RANSAC, solvePnP) are `sphere_jax/data/label_fit.py`.
"""

import concurrent.futures
import functools
import glob
import multiprocessing
import os
from typing import NamedTuple

import cv2
import numpy as np

from sphere_jax import progress as progress_lib
from sphere_jax.data import label_fit
from sphere_jax.data.formats import images, nocs
from sphere_jax.data.skips import SkipLog
from sphere_jax.geometry import camera
from sphere_jax.io import atomic_write, safe_pickle

SPLITS = {
  "camera_train": ("camera", "train"),
  "camera_val": ("camera", "val"),
  "real_train": ("real", "train"),
  "real_test": ("real", "test"),
}
DEFAULT_SPLITS = ("camera_train", "real_train")
MIN_DEPTH_PIXELS = 64
MAX_BOX_WIDTH, MAX_BOX_HEIGHT = 600, 440
@functools.cache
def _load_model_points(path: str) -> dict[str, np.ndarray]:
  """model id -> (1024, 3) points of an obj_models pickle; {} if absent. Once per process."""
  if not os.path.isfile(path):
    return {}
  points = safe_pickle.read(path, what="object model points")  # plain data only, never code
  if not isinstance(points, dict):
    raise ValueError(f"{path} holds a {type(points).__name__}, expected a dict model id -> points")
  return points


class ModelSizes:
  """NOCS-normalised box dims (and, for REAL, the metric scale) of the object models."""

  def __init__(self, root: str, source: str, split: str):
    self.root, self.source, self.split = root, source, split

  def lookup(self, line: images.MetaLine) -> tuple[np.ndarray, float | None] | None:
    """(sizes (3,), metric scale or None) of a meta line's model, or None if unknown.

    Raises:
      ValueError: for a model file that cannot be parsed (the message names it).
    """
    models = os.path.join(self.root, "obj_models")
    if self.source == "camera":
      path = os.path.join(models, self.split, line.synset, line.model_id, "bbox.txt")
      if os.path.isfile(path):
        bbox = _read_numbers(path, 6).reshape(2, 3)
        return (bbox[0] - bbox[1]).astype(np.float32), None
    else:
      path = os.path.join(models, f"real_{self.split}", line.model_id + ".txt")
      if os.path.isfile(path):
        dims = _read_numbers(path, 3)
        scale = float(np.linalg.norm(dims))
        return (dims / scale).astype(np.float32), scale
    points = _load_model_points(self.points_file()).get(line.model_id)
    if points is None:
      return None
    return (2.0 * np.abs(np.asarray(points)).max(0)).astype(np.float32), None

  def points_file(self) -> str:
    return os.path.join(self.root, "obj_models", f"{self.source}_{self.split}.pkl")

  def looked_for(self, line: images.MetaLine) -> str:
    """Where `lookup` looked for a meta line's model, for the message when it found nothing."""
    models = os.path.join(self.root, "obj_models")
    if self.source == "camera":
      first = os.path.join(models, self.split, line.synset, line.model_id, "bbox.txt")
    else:
      first = os.path.join(models, f"real_{self.split}", line.model_id + ".txt")
    return f"{first}, and model {line.model_id!r} in {self.points_file()}"


def _read_numbers(path: str, count: int) -> np.ndarray:
  try:
    values = np.loadtxt(path).reshape(-1)
  except ValueError as e:
    raise ValueError(f"cannot parse {path}: {e}") from e
  if values.size != count or not np.all(np.isfinite(values)) or not np.any(values):
    raise ValueError(f"{path} should hold {count} finite numbers, not all 0")
  return values


def image_list(root: str, source: str, split: str) -> list[str]:
  """Entries of `<source>/<split>_list_all.txt`, written from the folders when missing."""
  path = os.path.join(root, source, f"{split}_list_all.txt")
  if os.path.isfile(path):
    return nocs.read_list(path)
  split_dir = os.path.join(root, source, split)
  if not os.path.isdir(split_dir):
    raise FileNotFoundError(f"neither {path} nor the image folder {split_dir} exists")
  entries = []
  for scene in sorted(os.listdir(split_dir)):
    for color in sorted(glob.glob(os.path.join(split_dir, scene, "*_color.png"))):
      entries.append(f"{split}/{scene}/{os.path.basename(color).split('_')[0]}")
  atomic_write.write_text(path, "".join(entry + "\n" for entry in entries))
  return entries


class _Task(NamedTuple):
  root: str
  source: str
  entry: str
  models: ModelSizes
  seed: tuple[int, int]


def annotate_image(task: _Task) -> tuple[nocs.NocsLabel | None, list[tuple[str, str]]]:
  """Label of one image (or None) and the (reason, file) pairs it skipped."""
  prefix = os.path.join(task.root, task.source, task.entry)
  intrinsics = nocs.intrinsics_for(task.source).astype(np.float64)
  skips = []
  try:
    rgb = images.load_color(prefix + "_color.png")
    depth = images.load_depth(prefix + "_depth.png")
    images.check_size(prefix + "_depth.png", depth, rgb.shape[:2], prefix + "_color.png")
    ids = images.load_mask(prefix + "_mask.png")
    images.check_size(prefix + "_mask.png", ids, rgb.shape[:2], prefix + "_color.png")
    coord = images.load_coord(prefix + "_coord.png")
    images.check_size(prefix + "_coord.png", coord, rgb.shape[:2], prefix + "_color.png")
    meta = images.read_meta(prefix + "_meta.txt")
  except (OSError, ValueError) as e:
    return None, [("unreadable or missing file", str(e))]
  rng = np.random.default_rng(task.seed)
  present = set(np.unique(ids).tolist()) - {images.MASK_BACKGROUND}
  rows = []
  for line in meta:
    if line.class_id == 0 or line.instance_id not in present:
      continue
    where = f"{prefix}_meta.txt (instance {line.instance_id})"
    if line.model_id == nocs.BAD_MODEL_ID:
      skips.append(("broken mug model b9be7cfe", where))
      continue
    mask = ids == line.instance_id
    bbox = images.bbox_of_mask(mask)
    if bbox[3] - bbox[1] > MAX_BOX_WIDTH or bbox[2] - bbox[0] > MAX_BOX_HEIGHT:
      return None, [("box larger than 600x440 (rendering error)", where)]
    valid = mask & (depth > 0)
    if np.count_nonzero(valid) < MIN_DEPTH_PIXELS:
      skips.append((f"< {MIN_DEPTH_PIXELS} pixels with depth", where))
      continue
    try:
      size = task.models.lookup(line)
    except ValueError as e:
      skips.append((f"unreadable object model file ({e})", where))
      continue
    if size is None:
      skips.append(("no object model size", f"{where}: looked for {task.models.looked_for(line)}"))
      continue
    sizes, metric_scale = size
    try:
      if metric_scale is not None:
        pixels = np.argwhere(mask)
        object_points = metric_scale * (np.clip(coord[mask], 0.0, 1.0) - 0.5)
        rotation, translation = label_fit.solve_pnp(object_points, pixels[:, ::-1], intrinsics)
        scale = metric_scale
      else:
        pixels = np.argwhere(valid)
        z = depth[valid].astype(np.float64)
        points = camera.backproject(pixels[:, 0], pixels[:, 1], z, intrinsics)
        nocs_points = np.clip(coord[valid], 0.0, 1.0) - 0.5
        scale, rotation, translation, _ = label_fit.ransac_umeyama(nocs_points, points, rng)
    except (ValueError, cv2.error) as e:
      return None, [(f"alignment failed ({e})", where)]
    rows.append((line, bbox, scale, sizes, rotation, translation))
  if not rows:
    return None, skips + [("no valid instances", prefix + "_meta.txt")]
  label = nocs.NocsLabel(
    class_ids=np.array([r[0].class_id for r in rows], np.int32),
    bboxes=np.stack([r[1] for r in rows]),
    scales=np.array([r[2] for r in rows], np.float32),
    sizes=np.stack([r[3] for r in rows]).astype(np.float32),
    rotations=np.stack([r[4] for r in rows]).astype(np.float32),
    translations=np.stack([r[5] for r in rows]).astype(np.float32),
    instance_ids=np.array([r[0].instance_id for r in rows], np.int32),
    model_list=[r[0].model_id for r in rows],
    handle_visibility=np.ones(len(rows), bool),
  )
  return label, skips


class SplitSummary(NamedTuple):
  """What `prepare_split` did."""

  split: str
  images: int  # images listed in <split>_list_all.txt
  labelled: int  # images that got a label (the lines of <split>_list.txt)
  instances: int  # instances in those labels
  skips: SkipLog


def prepare_split(
  root: str, name: str, seed: int = 0, workers: int = 1, progress: bool = True
) -> SplitSummary:
  """Writes the labels and `<split>_list.txt` of one split ('camera_train', ...)."""
  if name not in SPLITS:
    raise ValueError(f"unknown split {name!r}; choose from {sorted(SPLITS)}")
  root = os.path.abspath(root)
  source, split = SPLITS[name]
  entries = image_list(root, source, split)
  models = ModelSizes(root, source, split)
  tasks = [_Task(root, source, entry, models, (seed, i)) for i, entry in enumerate(entries)]
  skips = SkipLog()
  labelled, instances = [], 0
  with (
    concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
    if workers > 1
    else _InProcess() as pool
  ):
    results = pool.map(annotate_image, tasks, chunksize=16)
    for task, (label, skipped) in progress_lib.track(
      zip(tasks, results), total=len(tasks), desc=name, unit="image", enabled=progress
    ):
      for reason, path in skipped:
        skips.add(reason, path)
      if label is not None:
        nocs.write_label(os.path.join(root, source, task.entry + "_label.pkl"), label)
        labelled.append(task.entry)
        instances += len(label.instance_ids)
  list_path = os.path.join(root, source, f"{split}_list.txt")
  atomic_write.write_text(list_path, "".join(entry + "\n" for entry in labelled))
  return SplitSummary(name, len(entries), len(labelled), instances, skips)


class _InProcess:
  """The `map` of an executor, run in this process (workers <= 1)."""

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    return False

  def map(self, fn, iterable, chunksize=1):
    del chunksize
    return map(fn, iterable)


if __name__ == "__main__":  # the tool moved to sphere_jax/cli/ (docs/architecture.md#command-lines)
  raise SystemExit("error: this module is the library of `python -m sphere_jax.cli.prepare`"
                   " (or `sphere-jax prepare`): run that")
