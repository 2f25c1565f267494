"""`*_label.pkl` files: the `NocsLabel` container, its reader and writer, and the checks of what a
label or result file holds, shared by the NOCS and HouseCat6D readers.

A label that trains or scores silently wrong is refused when it is read, with a ValueError naming
the file, the field and, for per-instance values, the instance index:

* every per-instance field holds one entry per instance (a bare reshape error named neither);
* every float is finite (a NaN rotation otherwise surfaced as a non-finite loss, hundreds of steps
  later, naming no sample);
* rotations are proper rotations (R R^T = I, det R = +1, to `ROTATION_ATOL`; a label rotation
  off by at most `REPAIR_ATOL` is re-orthonormalised first and counted), (4, 4) poses have the
  bottom row [0, 0, 0, 1] and a 3x3 block s R with R a rotation: a transposed pose fails both;
* boxes (y1, x1, y2, x2) are ordered with non-negative corners, which a (4, n) box array read as
  (n, 4) for n = 4 almost never is;
* scales are positive; class ids lie in 1..num_classes (the files are 1-based).
"""

import os
import pickle
from typing import Any, NamedTuple

import numpy as np

from sphere_jax.geometry import rotations
from sphere_jax.io import atomic_write, safe_pickle

# |R R^T - I| entries and |det R - 1| above this are not a rotation. Labels hold float32 rotations
# from SVD / Rodrigues (error ~1e-6); a transposed, scaled or garbled matrix is off by O(1).
ROTATION_ATOL = 1e-3
# A label rotation off by more than ROTATION_ATOL but at most this (HouseCat6D ships some at
# ~1e-3: a relative scale error of 5e-4) is replaced by the nearest rotation (SVD, det +1) and
# counted (`read_label(repairs=...)`); beyond it the label is refused.
REPAIR_ATOL = 1e-2
LABEL_KEYS = ("class_ids", "bboxes", "scales", "sizes", "rotations", "translations")


class NocsLabel(NamedTuple):
  """The contents of one `*_label.pkl` (n instances), the keys DPDN's preprocessing writes."""

  class_ids: np.ndarray  # (n,) int32, 1-based
  bboxes: np.ndarray  # (n, 4) int32 (y1, x1, y2, x2), x2/y2 exclusive
  scales: np.ndarray  # (n,) float32: NOCS -> metric scale
  sizes: np.ndarray  # (n, 3) float32: NOCS-normalised box dims; metric size = scale * size
  rotations: np.ndarray  # (n, 3, 3) float32, object -> camera
  translations: np.ndarray  # (n, 3) float32 metres
  instance_ids: np.ndarray  # (n,) int32: ids in `_mask.png`
  model_list: list[str]
  handle_visibility: np.ndarray  # (n,) bool; all True when the file has no such key


def load_dict(path: str, what: str, keys: tuple[str, ...]) -> dict[str, Any]:
  """A pickle holding a dict with `keys`, read by the safe unpickler; errors name the file."""
  try:
    raw = safe_pickle.read(path, what=what)
  except OSError as e:
    raise ValueError(f"cannot read {what} {path}: {e}") from e
  if not isinstance(raw, dict):
    raise ValueError(f"{what} {path} holds a {type(raw).__name__}, expected a dict")
  missing = [k for k in keys if k not in raw]
  if missing:
    raise ValueError(f"{what} {path} lacks keys {missing}")
  return raw


def field(
  raw: dict, key: str, path: str, dtype, shape: tuple[int, ...], default=None
) -> np.ndarray:
  """raw[key] as `dtype` with `shape` (n, ...), or a ValueError naming the file and the field.

  An array of the same rank must have the shape (so a transposed (4, n) array is refused); one of
  another rank only the size (a flat or scalar value reshapes, as the predecessors' readers do).
  """
  value = raw.get(key, default)
  try:
    array = np.asarray(value)
    if array.dtype.kind not in "biuf":
      raise TypeError(f"dtype {array.dtype}")
    array = array.astype(dtype)
  except (TypeError, ValueError) as e:
    raise ValueError(f"{path}: field '{key}' is not numeric ({e})") from None
  if array.size != int(np.prod(shape)) or (array.ndim == len(shape) and array.shape != shape):
    raise ValueError(
      f"{path}: field '{key}' has shape {array.shape}, expected {shape} (one entry per "
      f"instance, {shape[0]} instances)"
    )
  return array.reshape(shape)


def text_list(raw: dict, key: str, path: str, n: int) -> list[str]:
  """raw[key] as n strings (a list, a tuple or a 1-D string array), else a ValueError naming the
  file and the field; absent: n empty strings."""
  value = raw.get(key, [""] * n)
  if isinstance(value, np.ndarray) and value.ndim == 1 and value.dtype.kind in "US":
    value = value.tolist()
  if not isinstance(value, (list, tuple)):
    raise ValueError(f"{path}: field '{key}' is a {type(value).__name__}, expected a list of names")
  bad = [i for i, v in enumerate(value) if not isinstance(v, (str, bytes))]
  if bad:
    raise ValueError(
      f"{path}: field '{key}' entry {bad[0]} is a {type(value[bad[0]]).__name__}, expected a name"
    )
  if len(value) != n:
    raise ValueError(f"{path}: field '{key}' has {len(value)} entries, expected {n}")
  return [v.decode("latin1") if isinstance(v, bytes) else v for v in value]


def text(raw: dict, key: str, path: str) -> str:
  """raw[key] as a string (a path), else a ValueError naming the file and the field."""
  value = raw[key]
  if isinstance(value, bytes):  # a Python 2 str read as bytes
    value = value.decode("latin1")
  if not isinstance(value, str):
    raise ValueError(f"{path}: field '{key}' is a {type(value).__name__}, expected a path string")
  return value


def _rows(values: np.ndarray) -> np.ndarray:
  """(n, ...) -> (n, prod(...)), also for n = 0."""
  return values.reshape(len(values), int(np.prod(values.shape[1:])))


def check_finite(path: str, **fields: np.ndarray) -> None:
  """Every (n, ...) field finite, else a ValueError naming the field and the instance index."""
  for key, values in fields.items():
    bad = ~np.isfinite(_rows(values)).all(axis=1)
    if bad.any():
      i = int(np.flatnonzero(bad)[0])
      raise ValueError(f"{path}: non-finite {key} of instance {i}: {values[i].tolist()}")


def check_rotations(path: str, key: str, rotations: np.ndarray) -> None:
  """(n, 3, 3) proper rotations, else a ValueError naming the field and the instance."""
  off, det = _orthonormality(rotations)
  bad = (off > ROTATION_ATOL) | (np.abs(det - 1.0) > ROTATION_ATOL)
  if bad.any():
    i = int(np.flatnonzero(bad)[0])
    raise ValueError(
      f"{path}: {key} of instance {i} is not a rotation (|R R^T - I| = {off[i]:.3g}, det "
      f"{det[i]:.3g}); is it transposed, scaled or not a 3x3 rotation?"
    )


def _orthonormality(rotations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  r = rotations.astype(np.float64)
  off = np.abs(r @ np.swapaxes(r, -1, -2) - np.eye(3)).max(axis=(-1, -2), initial=0.0)
  return off, (np.linalg.det(r) if len(r) else np.ones(0))


def repair_rotations(rotations: np.ndarray) -> tuple[np.ndarray, list[int]]:
  """(rotations with the nearly orthonormal ones replaced by their nearest rotation, the
  indices replaced): those off by more than ROTATION_ATOL and at most REPAIR_ATOL, det > 0."""
  off, det = _orthonormality(rotations)
  fix = (off > ROTATION_ATOL) & (off <= REPAIR_ATOL) & (np.abs(det - 1.0) <= 3 * REPAIR_ATOL)
  if not fix.any():
    return rotations, []
  out = np.array(rotations, copy=True)
  u, _, vt = np.linalg.svd(out[fix].astype(np.float64))
  out[fix] = (u @ vt).astype(out.dtype)  # det(u vt) = +1: the det > 0 inputs stay proper
  return out, np.flatnonzero(fix).tolist()


def check_poses(path: str, key: str, rts: np.ndarray) -> None:
  """(n, 4, 4) poses [s R | t; 0 0 0 1] with s > 0 and R a rotation; errors name field, instance."""
  check_finite(path, **{key: rts})
  bottom = np.any(rts[:, 3] != [0.0, 0.0, 0.0, 1.0], axis=-1)
  if bottom.any():
    i = int(np.flatnonzero(bottom)[0])
    raise ValueError(
      f"{path}: {key} of instance {i} has bottom row {rts[i, 3].tolist()}, not [0, 0, 0, 1]; "
      "is the matrix transposed?"
    )
  rotation, scale = rotations.split_scale(rts[:, :3, :3])
  if np.any(scale <= 0):
    i = int(np.flatnonzero(scale <= 0)[0])
    raise ValueError(f"{path}: {key} of instance {i} has a 3x3 block with det <= 0")
  check_rotations(path, f"{key} (3x3 block / its scale)", rotation)


def check_boxes(path: str, key: str, boxes: np.ndarray) -> None:
  """(n, 4) boxes (y1, x1, y2, x2) with 0 <= y1 <= y2 and 0 <= x1 <= x2."""
  bad = (boxes[:, :2] < 0).any(axis=1) | (boxes[:, 2] < boxes[:, 0]) | (boxes[:, 3] < boxes[:, 1])
  if bad.any():
    i = int(np.flatnonzero(bad)[0])
    raise ValueError(
      f"{path}: {key} of instance {i} is {boxes[i].tolist()}, not (y1, x1, y2, x2) with "
      "0 <= y1 <= y2 and 0 <= x1 <= x2; is the array transposed?"
    )


def check_class_ids(path: str, key: str, ids: np.ndarray, num_classes: int) -> None:
  """1-based class ids in 1..num_classes, else a ValueError naming the field and the instance."""
  bad = (ids < 1) | (ids > num_classes)
  if bad.any():
    i = int(np.flatnonzero(bad)[0])
    hint = " (the files are 1-based: are these 0-based ids?)" if ids[i] == 0 else ""
    raise ValueError(
      f"{path}: {key} of instance {i} is {int(ids[i])}, outside 1..{num_classes}{hint}"
    )


def check_label(path: str, label: NocsLabel, num_classes: int) -> None:
  """All the checks of a label's per-instance fields (see the module docstring)."""
  check_finite(
    path,
    rotations=label.rotations,
    translations=label.translations,
    scales=label.scales,
    sizes=label.sizes,
  )
  for key, values in (("scales", label.scales), ("sizes", label.sizes)):
    bad = ~np.all(_rows(values) > 0, axis=1)
    if bad.any():
      i = int(np.flatnonzero(bad)[0])
      raise ValueError(f"{path}: {key} of instance {i} is {values[i].tolist()}, not positive")
  check_rotations(path, "rotations", label.rotations)
  check_boxes(path, "bboxes", label.bboxes)
  check_class_ids(path, "class_ids", label.class_ids, num_classes)


def repaired(path: str, label: NocsLabel, repairs: list[str] | None) -> NocsLabel:
  """`label` with its nearly orthonormal rotations re-orthonormalised (`repair_rotations`),
  each noted in `repairs` as 'path (instance i)'."""
  rotations, fixed = repair_rotations(label.rotations)
  if repairs is not None:
    repairs.extend(f"{path} (instance {i})" for i in fixed)
  return label._replace(rotations=rotations) if fixed else label


def read_label(path: str, num_classes: int = 6, repairs: list[str] | None = None) -> NocsLabel:
  """Reads and checks a NOCS `*_label.pkl` (DPDN's keys); errors name the file and field.

  A rotation within REPAIR_ATOL of orthonormal is re-orthonormalised, noted in `repairs`."""
  raw = load_dict(path, "label file", (*LABEL_KEYS, "instance_ids"))
  try:
    n = len(raw["instance_ids"])
  except TypeError:
    raise ValueError(f"{path}: field 'instance_ids' is not a sequence") from None
  label = NocsLabel(
    class_ids=field(raw, "class_ids", path, np.int32, (n,)),
    bboxes=field(raw, "bboxes", path, np.int32, (n, 4)),
    scales=field(raw, "scales", path, np.float32, (n,)),
    sizes=field(raw, "sizes", path, np.float32, (n, 3)),
    rotations=field(raw, "rotations", path, np.float32, (n, 3, 3)),
    translations=field(raw, "translations", path, np.float32, (n, 3)),
    instance_ids=field(raw, "instance_ids", path, np.int32, (n,)),
    model_list=text_list(raw, "model_list", path, n),
    handle_visibility=field(raw, "handle_visibility", path, bool, (n,), np.ones(n)),
  )
  label = repaired(path, label, repairs)
  check_label(path, label, num_classes)
  return label


class BadLabels(ValueError):
  """Label files a dataset cannot use, all of them at once (`problems`: one message each,
  naming the file, the field and the value)."""

  def __init__(self, problems: list[str], what: str, skippable: bool):
    self.problems = list(problems)
    shown = problems[:MAX_LISTED]
    more = len(problems) - len(shown)
    fix = (
      "fix them, or pass --skip_bad_labels to train on the others (the skipped files are "
      "listed in the workdir's skipped_labels.txt)"
      if skippable
      else "fix them (evaluation scores every labelled image)"
    )
    lines = [f"{len(problems)} label files of {what} cannot be used; {fix}:"]
    lines += [f"  {p}" for p in shown] + ([f"  ... and {more} more"] if more else [])
    super().__init__("\n".join(lines))


MAX_LISTED = 20  # bad label files a BadLabels message lists (the count is always exact)


def check_all(problems: list[str], what: str, *, skip: bool, skippable: bool = True) -> None:
  """Raises BadLabels for `problems` unless `skip` (training with --skip_bad_labels)."""
  if problems and not (skip and skippable):
    raise BadLabels(problems, what, skippable)


def write_label(path: str, label: NocsLabel) -> None:
  """Writes a `*_label.pkl` with the keys and dtypes of DPDN's preprocessing."""
  raw = {
    "class_ids": [int(c) for c in label.class_ids],
    "bboxes": np.asarray(label.bboxes, np.int32),
    "scales": np.asarray(label.scales, np.float32),
    "sizes": np.asarray(label.sizes, np.float32),
    "rotations": np.asarray(label.rotations, np.float32),
    "translations": np.asarray(label.translations, np.float32),
    "instance_ids": [int(i) for i in label.instance_ids],
    "model_list": list(label.model_list),
  }
  atomic_write.write_bytes(os.fspath(path), pickle.dumps(raw))  # whole or not at all, named


def check_intrinsics(path: str, intrinsics: np.ndarray) -> np.ndarray:
  """(4,) (fx, fy, cx, cy), finite with fx, fy > 0, else a ValueError naming the file."""
  k = np.asarray(intrinsics, np.float32)
  if not (np.all(np.isfinite(k)) and k[0] > 0 and k[1] > 0):
    raise ValueError(
      f"{path}: intrinsics (fx, fy, cx, cy) = {k.tolist()} must be finite with fx, fy > 0"
    )
  return k
