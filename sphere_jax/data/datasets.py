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
  _prepare_images(config)
  _prepare_records(config)


def _prepare_images(config: ml_collections.ConfigDict) -> None:
  """Generates the synthetic set if absent; checks that a real dataset's root exists.

  A finished generation leaves `synthetic_info.json`; a folder without it (an interrupted run)
  is generated again. A finished folder of other sizes is an error, never overwritten.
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
    found = (counts.get("train"), counts.get("val"), info.get("seed"))
    if found != (syn.num_train, syn.num_test, syn.seed):
      raise ValueError(
        f"{config.data.root} holds a synthetic set with (train, test, seed) = {found}, but "
        f"the config asks for {(syn.num_train, syn.num_test, syn.seed)}: delete it or set "
        "--config.data.root to another folder"
      )
    return
  command = [
    sys.executable,
    "-m",
    "sphere_jax.data.synthetic",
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
    command.append("--depth-noise")
  print(f"generating the synthetic dataset into {config.data.root} ...", flush=True)
  subprocess.run(command, check=True)


def _prepare_records(config: ml_collections.ConfigDict) -> None:
  """Writes the training record shards of a config once (`records_info.json` marks done)."""
  out = config.data.records
  if not out or os.path.exists(os.path.join(out, "records_info.json")):
    return
  from sphere_jax.data import records

  print(f"writing training record shards into {out} ...", flush=True)
  sources, _ = _png_train_sources(config)
  if len(sources) != 1:
    raise ValueError("config.data.records supports single-source datasets only")
  records.write_records(sources[0], out)


def train_sources(config: ml_collections.ConfigDict):
  """(sources, weights) of the training stream: record shards when configured, else PNGs."""
  if config.data.records:
    from sphere_jax.data import records

    return [records.RecordSource(config.data.records)], None
  return _png_train_sources(config)


def _png_train_sources(config: ml_collections.ConfigDict):
  d = config.data
  name = _check_name(config)
  if name in ("synthetic", "camera25"):
    return [nocs.NocsTrainSource(d.root, "camera", use_composed_depth=d.use_composed_depth)], None
  if name == "real275":
    camera = nocs.NocsTrainSource(d.root, "camera", use_composed_depth=d.use_composed_depth)
    real = nocs.NocsTrainSource(d.root, "real", fill_holes=d.fill_holes)
    return [camera, real], list(d.mix_ratio)
  return [housecat6d.HouseCat6DTrainSource(d.root, fill_holes=d.fill_holes)], None


def train_dataset(config, *, batch_size: int, shard_index: int = 0, shard_count: int = 1):
  """This process's infinite stream of training `Batch`es."""
  sources, weights = train_sources(config)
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
  )


def test_source(config: ml_collections.ConfigDict):
  """The test images of a config: a source of `nocs.TestImage`."""
  d = config.data
  name = _check_name(config)
  if name == "housecat6d":
    return housecat6d.HouseCat6DTestSource(d.root, fill_holes=d.fill_holes)
  dataset = "REAL275" if name == "real275" else "CAMERA25"
  return nocs.NocsTestSource(
    d.root, dataset, masks=d.test_masks, fill_holes=d.fill_holes and name == "real275"
  )
