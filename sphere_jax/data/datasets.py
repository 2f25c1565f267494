"""Datasets by config name: which sources to read, mixed how, and the built-in synthetic set.

synthetic   the procedural set in the CAMERA25 layout (generated on first use)
camera25    CAMERA train                      test: CAMERA25 segmentation results (camera/val)
real275     CAMERA train + REAL train, 3:1    test: REAL275 segmentation results (real/test)
housecat6d  HouseCat6D scene*                 test: test_scene* with GT masks (as AG-Pose)
"""

import json
import os
import subprocess
import sys

import ml_collections
import numpy as np

from sphere_jax.config import HOUSECAT6D_CATEGORIES, NOCS_CATEGORIES
from sphere_jax.data import pipeline
from sphere_jax.data.formats import housecat6d, nocs

NAMES = ("synthetic", "camera25", "real275", "housecat6d")


def _check_name(config: ml_collections.ConfigDict) -> str:
  name = config.data.name
  if name not in NAMES:
    raise ValueError(f"config.data.name={name!r}: choose one of {', '.join(NAMES)}")
  return name


def categories(config: ml_collections.ConfigDict) -> tuple[str, ...]:
  return HOUSECAT6D_CATEGORIES if _check_name(config) == "housecat6d" else NOCS_CATEGORIES


def prepare(config: ml_collections.ConfigDict) -> None:
  """Makes sure the data a config reads is there: the synthetic set, then its record shards."""
  prepare_images(config)
  _prepare_records(config)


def prepare_images(config: ml_collections.ConfigDict) -> None:
  """Generates the synthetic set if absent; checks that a real dataset's root exists.

  A finished generation leaves `synthetic_info.json`; a folder without it (an interrupted run)
  is generated again. A finished folder of other sizes or another difficulty is an error,
  never overwritten: the hard split (`data.synthetic.difficulty='hard'`) lives under its own
  root, as `python -m sphere_jax.cli.synthetic --difficulty hard --out ...` writes it.
  """
  if _check_name(config) != "synthetic":
    if not os.path.isdir(config.data.root):
      raise FileNotFoundError(
        f"config.data.root={config.data.root!r} does not exist (see README: Datasets)"
      )
    return
  syn = config.data.synthetic
  info_path = os.path.join(config.data.root, "synthetic_info.json")
  if os.path.exists(info_path):
    with open(info_path) as f:
      info = json.load(f)
    counts = info.get("num_images", {})
    # The generator records a difficulty only for the hard split.
    difficulty = info.get("difficulty", "standard")
    found = (counts.get("train"), counts.get("val"), info.get("seed"), difficulty)
    wanted = (syn.num_train, syn.num_test, syn.seed, syn.difficulty)
    if found != wanted:
      raise ValueError(
        f"{config.data.root} holds a synthetic set with (train, test, seed, difficulty) = "
        f"{found}, but the config asks for {wanted}: delete it or set --config.data.root to "
        "another folder"
      )
    return
  command = [
    sys.executable,
    "-m",
    "sphere_jax.cli.synthetic",
    "--out",
    config.data.root,
    "--train",
    str(syn.num_train),
    "--test",
    str(syn.num_test),
    "--seed",
    str(syn.seed),
    "--workers",
    str(max(1, config.data.num_workers)),
  ]
  if syn.depth_noise:
    command.append("--depth_noise")
  if syn.difficulty != "standard":  # the standard command stays the one README shows
    command += ["--difficulty", syn.difficulty]
  print(f"generating the synthetic dataset into {config.data.root} ...", flush=True)
  subprocess.run(command, check=True)


def _prepare_records(config: ml_collections.ConfigDict) -> None:
  """Writes the training record shards of a config once; checks existing ones' fingerprint.

  Shards made from other inputs (another root, a regenerated set, a fixed label file) stop the
  run with the changed inputs named: they are never trained on and never overwritten.
  """
  out = config.data.records
  if not out:
    return
  from sphere_jax.data import records

  now = records_fingerprint(config)
  if os.path.exists(os.path.join(out, records.INFO_FILE)):
    records.check_fingerprint(out, now)
    return
  print(f"writing training record shards into {out} ...", flush=True)
  write_config_records(config, out, fingerprint=now)


def write_config_records(config: ml_collections.ConfigDict, out: str, **kwargs) -> dict:
  """Writes the record shards of a single-source config's training set into `out`, with each
  window's crop at the config's `model.crop_size` (the size its samples read)."""
  from sphere_jax.data import records

  if _check_name(config) == "real275":
    raise ValueError(
      "config.data.records: record shards serve single-source datasets (synthetic, camera25, "
      "housecat6d); real275 mixes CAMERA and REAL"
    )
  kwargs.setdefault("fingerprint", records_fingerprint(config))
  kwargs.setdefault("crop_size", config.model.crop_size)
  sources, _ = _png_train_sources(config)
  return records.write_records(sources[0], out, **kwargs)


def records_fingerprint(config: ml_collections.ConfigDict) -> dict:
  """The inputs of a config's record shards (see `records.fingerprint`)."""
  from sphere_jax.data import records

  d = config.data
  root = os.path.abspath(d.root)
  name = _check_name(config)
  folders = [os.path.join(root, "camera")] if name in ("synthetic", "camera25") else [root]
  settings = {"data.name": name, "data.root": root}
  if name == "housecat6d":
    settings["data.fill_holes"] = bool(d.fill_holes)
  else:
    settings["data.use_composed_depth"] = bool(d.use_composed_depth)
    if d.get("fill_holes_camera", False):  # only when on: older shards keep their fingerprint
      settings["data.fill_holes_camera"] = True
    folders.append(os.path.join(root, "camera_full_depths"))  # its presence picks the depth
  info = os.path.join(root, "synthetic_info.json")  # the generator's sizes and seed
  if os.path.isfile(info):
    with open(info) as f:
      settings["synthetic_info"] = json.load(f)
  exclude = (d.records,) if d.records else ()
  return records.fingerprint(folders, settings, exclude=exclude)


def train_sources(config: ml_collections.ConfigDict):
  """(sources, weights) of the training stream: record shards when configured, else PNGs."""
  if config.data.records:
    from sphere_jax.data import records

    sources, weights = [records.RecordSource(config.data.records)], None
  else:
    sources, weights = _png_train_sources(config)
  return [CheckedLabels(s, config.model.num_classes) for s in sources], weights


class CheckedLabels:
  """A source whose records are refused, naming the file, when a label could not train.

  A NaN or infinite rotation, translation or size, a zero size, or a class id outside
  [0, num_classes) would make a loss non-finite (or gather garbage) steps later, with no file
  named; here the error names the image's file prefix and the field. Every other attribute
  (`root`, `prefix`, `image_ids`, ...) is the wrapped source's. Picklable.
  """

  def __init__(self, inner, num_classes: int):
    self.inner, self.num_classes = inner, int(num_classes)

  def __getattr__(self, name):
    if name.startswith("__") or name == "inner":  # unpickling: before `inner` is set
      raise AttributeError(name)
    return getattr(self.inner, name)

  def __len__(self) -> int:
    return len(self.inner)

  def __getitem__(self, index):
    record = self.inner[index]
    if record is None:
      return None
    for field in ("rotation", "translation", "size"):
      value = np.asarray(getattr(record, field))
      if not np.all(np.isfinite(value)):
        raise ValueError(f"{record.source}: label {field} is not finite: {value.tolist()}")
    if not np.linalg.norm(record.size) > 0:  # the rotation branch divides by ||s||
      raise ValueError(f"{record.source}: label size is zero: {record.size.tolist()}")
    if not 0 <= int(record.category) < self.num_classes:
      raise ValueError(
        f"{record.source}: class id {int(record.category)} outside [0, {self.num_classes})"
      )
    return record


def _png_train_sources(config: ml_collections.ConfigDict):
  d = config.data
  name = _check_name(config)
  # CAMERA depth holes filled as REAL's when data.fill_holes_camera (AG-Pose, VI-Net).
  # windows: only each instance's crop window is converted (the same samples, bit for bit).
  skip = bool(d.get("skip_bad_labels", False))
  camera_kw = dict(
    use_composed_depth=d.use_composed_depth,
    fill_holes=bool(d.get("fill_holes_camera", False)),
    windows=True,
    skip_bad_labels=skip,
  )
  if name in ("synthetic", "camera25"):
    return [nocs.NocsTrainSource(d.root, "camera", **camera_kw)], None
  if name == "real275":
    camera = nocs.NocsTrainSource(d.root, "camera", **camera_kw)
    real = nocs.NocsTrainSource(
      d.root, "real", fill_holes=d.fill_holes, windows=True, skip_bad_labels=skip
    )
    return [camera, real], list(d.mix_ratio)
  source = housecat6d.HouseCat6DTrainSource(d.root, fill_holes=d.fill_holes, skip_bad_labels=skip)
  return [source], None


SKIPPED_LABELS = "skipped_labels.txt"


def label_report(sources) -> tuple[list[str], list[str]]:
  """(the bad label files the sources skipped, with their reasons; the rotations they
  re-orthonormalised) of train sources (record shards have none)."""
  bad = [m for s in sources for m in getattr(s, "bad_labels", [])]
  return bad, [r for s in sources for r in getattr(s, "repaired", [])]


def train_dataset(
  config, *, batch_size: int, shard_index: int = 0, shard_count: int = 1, sources=None
):
  """This process's infinite stream of training `Batch`es; `sources`: `train_sources(config)`
  built already (the training loop reads their label report)."""
  sources, weights = train_sources(config) if sources is None else sources
  return pipeline.make_train_dataset(
    sources,
    weights,
    num_points=config.data.num_points,
    crop_size=config.model.crop_size,
    batch_size=batch_size,
    seed=config.seed,
    augment_cfg=config.augment,
    num_workers=config.data.num_workers,
    shard_index=shard_index,
    shard_count=shard_count,
    draw=config.data.get("draw", "image"),
  )


def test_source(config: ml_collections.ConfigDict):
  """The test images of a config: a source of `detections.TestImage`."""
  d = config.data
  name = _check_name(config)
  if name == "housecat6d":
    if d.test_masks != "gt":  # AG-Pose provider/housecat6d_dataset.py: GT instance masks
      raise ValueError(
        f"config.data.test_masks={d.test_masks!r}: HouseCat6D is evaluated on its GT instance "
        "masks (no Mask R-CNN results exist for it); use test_masks='gt'"
      )
    return housecat6d.HouseCat6DTestSource(d.root, fill_holes=fills_test_holes(d))
  dataset = "REAL275" if name == "real275" else "CAMERA25"
  return nocs.NocsTestSource(
    d.root,
    dataset,
    masks=d.test_masks,
    results_dir=d.get("test_results") or None,  # '' = segmentation_results/<dataset>
    fill_holes=fills_test_holes(d),
    use_composed_depth=bool(d.use_composed_depth),
  )


def fills_test_holes(d) -> bool:
  """Whether the test reader of `config.data` fills depth holes: REAL275's and HouseCat6D's
  depth with data.fill_holes (VI-Net, AG-Pose); CAMERA25's (and the synthetic set's) composed
  depth with data.fill_holes_camera, as AG-Pose `TestDataset` does when the config asks.
  predict.py and the exported model's metadata follow the same rule."""
  if d.name in ("real275", "housecat6d"):
    return bool(d.fill_holes)
  return bool(d.get("fill_holes_camera", False))
