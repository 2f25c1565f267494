"""Tests of sphere_jax/inference/served_model.py: predict.py --workdir serves a cached export.

The first load builds the live Predictor and keeps an exported copy; a second load must come
from that copy without building the model, and anything that changes the weights (here the
config.json, a new checkpoint folder) must miss the cache rather than serve a stale model.
"""

import os
import shutil

import pytest
import train_worker

from sphere_jax import inference
from sphere_jax.inference import served_model


def _refuse(*args, **kwargs):
  raise AssertionError("the live model was built again")


def test_a_second_load_serves_the_exported_copy_until_the_workdir_changes(
  tmp_path_factory, tmp_path, monkeypatch
):
  workdir = str(tmp_path / "w")
  shutil.copytree(train_worker.trained_workdir(str(tmp_path_factory.getbasetemp())), workdir)
  cache = str(tmp_path / "cache" / "jax")
  monkeypatch.setenv("SPHERE_JAX_CACHE", cache)

  first = served_model.load(workdir)
  assert isinstance(first, inference.Predictor)
  path = served_model.exported_path(workdir, None, cache)
  assert os.path.isfile(path) and os.path.dirname(path) == str(tmp_path / "cache" / "exported")

  monkeypatch.setattr(inference.Predictor, "from_checkpoint", _refuse)
  second = served_model.load(workdir)
  assert isinstance(second, inference.ExportedPredictor)
  assert (second.class_names, second.num_points, second.crop_size) == (
    first.class_names,
    first.num_points,
    first.crop_size,
  )
  # Another step asked for, a changed config, a new checkpoint: each is another key.
  assert served_model.exported_path(workdir, 4, cache) != path
  with open(os.path.join(workdir, "config.json"), "a") as f:
    f.write("\n")
  assert served_model.exported_path(workdir, None, cache) != path
  with pytest.raises(AssertionError, match="built again"):
    served_model.load(workdir)
  os.makedirs(os.path.join(workdir, "checkpoints", "99"))
  assert served_model.exported_path(workdir, None, cache) not in (path, None)
  assert served_model.exported_path(str(tmp_path / "none"), None, cache) is None


def test_with_the_cache_off_nothing_is_stored(tmp_path, monkeypatch):
  monkeypatch.setenv("SPHERE_JAX_CACHE", "off")
  calls = []
  monkeypatch.setattr(
    inference.Predictor,
    "from_checkpoint",
    lambda workdir, step=None, config=None: calls.append(step) or "live",
  )
  assert served_model.load(str(tmp_path), step=3) == "live" and calls == [3]
  assert os.listdir(tmp_path) == []
