"""Ground truth for result pickles that carry none: `evaluate.py --results DIR --gt ROOT`.

predict.py's result pickles hold the predictions of images a user brought (empty gt_* arrays
unless the masks came from a segmentation-results pickle), and the official NOCS `gts/`
pickles do not read as result files (REAL's lack gt_class_ids, gt_bboxes and gt_scales, and
CAMERA's image_path names the authors' `data/shapenet_toi_330K/...`). `attach` finds each
result's image under ROOT by the last three parts of its image_path (split/scene/image, as the
official archives name them) and lays the ground truth over its gt_* keys, from:

* NOCS: `<ROOT>/<camera|real>/<split>/<scene>/<image>_label.pkl` (the label files of the
  official layout, written by `python -m sphere_jax.cli.prepare --splits camera_val,real_test`),
  then any of its fields an official gts pickle gives (`<ROOT>/gts/<val|real_test>/
  results_<val|real_test>_<scene>_<image>.pkl`, keys with or without the gt_ prefix; its
  image_path is never used), so either source alone or both work;
* HouseCat6D: the image's `<scene>/labels/<image>_label.pkl` (the scene is found under ROOT by
  name), as the HouseCat6D test reader builds it.

gt_RTs are [scale R | t; 0 0 0 1] and gt_scales the NOCS-normalised dims (norm 1), exactly the
test readers' block; an image found nowhere is an error naming where it was looked for.
"""

import glob
import os

import numpy as np

from sphere_jax.data.formats import housecat6d, labels, nocs

GT_KEYS = ("gt_class_ids", "gt_bboxes", "gt_RTs", "gt_scales", "gt_handle_visibility")


def _parts(image_path: str) -> list[str]:
  """The path's components, without a file extension or NOCS role suffix on the last."""
  path = os.path.normpath(image_path.replace("\\", "/"))
  stem, ext = os.path.splitext(path)
  path = stem if ext.lower() in (".png", ".jpg", ".jpeg") else path
  for suffix in ("_color", "_rgb"):
    path = path[: -len(suffix)] if path.endswith(suffix) else path
  return [p for p in path.split(os.sep) if p]


def block_of_label(label: nocs.NocsLabel) -> dict:
  """The gt_* block of a NocsLabel, as the NOCS and HouseCat6D test readers build it."""
  n = len(label.class_ids)
  rts = np.tile(np.eye(4, dtype=np.float32), (n, 1, 1))
  rts[:, :3, :3] = label.scales[:, None, None] * label.rotations
  rts[:, :3, 3] = label.translations
  return {
    "gt_class_ids": label.class_ids.astype(np.int32),
    "gt_bboxes": label.bboxes.astype(np.int32),
    "gt_RTs": rts,
    "gt_scales": label.sizes.astype(np.float32),
    "gt_handle_visibility": label.handle_visibility.astype(np.int32),
  }


def _official_gts(root: str, parts: list[str]) -> tuple[str, dict] | tuple[None, None]:
  """(path, gt_* fields) of an official gts pickle for the image, if there is one."""
  split, scene, image = parts[-3:]
  name = f"{'real_test' if split == 'test' else split}"
  path = os.path.join(root, "gts", name, f"results_{name}_{scene}_{image}.pkl")
  if not os.path.isfile(path):
    return None, None
  raw = labels.load_dict(path, "official gts file", ())
  fields = {}
  for key in GT_KEYS:
    bare = key[len("gt_") :]
    for candidate in (key, bare, bare.replace("RTs", "RT")):
      if candidate in raw:
        fields[key] = np.asarray(raw[candidate])
        break
  return path, fields


def nocs_ground_truth(root: str, image_path: str) -> dict:
  """The gt_* block of a NOCS image (a CAMERA or REAL image path, any prefix) under `root`."""
  parts = _parts(image_path)
  if len(parts) < 3:
    raise ValueError(f"image_path {image_path!r} does not end in <split>/<scene>/<image>")
  looked = []
  block = None
  for source in ("real", "camera"):
    label_path = os.path.join(root, source, *parts[-3:]) + "_label.pkl"
    looked.append(label_path)
    if os.path.isfile(label_path):
      block = block_of_label(nocs.read_label(label_path))
      break
  gts_path, official = _official_gts(root, parts)  # read by the restricted unpickler
  if official:
    block = {**(block or {}), **official}
  missing = [k for k in GT_KEYS[:4] if block is None or k not in block]
  if missing:
    where = gts_path or " or ".join(looked)
    raise ValueError(
      f"no ground truth {missing} for {image_path} under {root} (looked for {where}; the label "
      "files come from `python -m sphere_jax.cli.prepare --root ROOT --splits camera_val,"
      "real_test`)"
    )
  block.setdefault("gt_handle_visibility", np.ones(len(block["gt_class_ids"]), np.int32))
  return _checked(block, gts_path or looked[0])


def housecat6d_ground_truth(root: str, image_path: str) -> dict:
  """The gt_* block of a HouseCat6D image (`<scene>/rgb/<image>.png`) from its scene's label."""
  parts = _parts(image_path)
  if len(parts) < 3 or parts[-2] != "rgb":
    raise ValueError(f"image_path {image_path!r} is not a HouseCat6D <scene>/rgb/<image> path")
  scene, image = parts[-3], parts[-1]
  found = [
    d for d in glob.glob(os.path.join(root, "**", scene), recursive=True) if os.path.isdir(d)
  ]
  for folder in sorted(found):
    label_path = os.path.join(folder, "labels", f"{image}_label.pkl")
    if os.path.isfile(label_path):
      label = housecat6d.read_label(label_path)
      return _checked(block_of_label(label), label_path)
  raise ValueError(
    f"no ground truth for {image_path}: no {scene}/labels/{image}_label.pkl under {root}"
  )


def _checked(block: dict, source: str) -> dict:
  m = np.size(block["gt_class_ids"])
  out = {
    "gt_class_ids": labels.field(block, "gt_class_ids", source, np.int32, (m,)),
    "gt_bboxes": labels.field(block, "gt_bboxes", source, np.int32, (m, 4)),
    "gt_RTs": labels.field(block, "gt_RTs", source, np.float32, (m, 4, 4)),
    "gt_scales": labels.field(block, "gt_scales", source, np.float32, (m, 3)),
    "gt_handle_visibility": labels.field(
      block, "gt_handle_visibility", source, np.int32, (m,), np.ones(m)
    ),
  }
  labels.check_poses(source, "gt_RTs", out["gt_RTs"])
  return out


def attach(result: dict, root: str, dataset: str = "nocs") -> dict:
  """`result` with its gt_* keys replaced by the ground truth of its image under `root`."""
  if "image_path" not in result:
    raise ValueError("a result without image_path: its image cannot be found under --gt")
  image_path = labels.text(result, "image_path", result.get("result_path", "result"))
  find = housecat6d_ground_truth if dataset == "housecat6d" else nocs_ground_truth
  return {**result, **find(root, image_path)}
