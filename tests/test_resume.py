"""Tests of sphere_jax/train/resume.py: a resumed run's config is config.json plus what's typed."""

import json
import re

import pytest

from sphere_jax.config import default_config
from sphere_jax.train import resume


def _saved():
  """A workdir's config as read back from config.json (tuples are lists there)."""
  c = default_config()
  c.model.width = 48
  c.train.num_steps = 100
  return default_config().__class__(json.loads(c.to_json_best_effort()))


def test_the_file_counts_only_where_it_differs_and_overrides_win():
  saved = _saved()
  file_config = default_config()  # what an explicit --config FILE gives
  file_config.model.width = 48  # same as the run: no change
  file_config.train.num_steps = 200
  file_config.workdir = "elsewhere"  # --workdir decides, never a change
  changes = resume.requested_changes(saved, file_config, {"train.learning_rate": 5e-4})
  assert changes == {"train.num_steps": 200, "train.learning_rate": 5e-4}
  # Tuples of the file equal the lists of config.json: no spurious change.
  same = {"model.pointnet2.npoints": (512, 256, 128, 64)}
  assert resume.requested_changes(saved, None, same) == {}
  config = resume.resumed_config(saved, changes)
  assert config.train.num_steps == 200 and config.model.width == 48
  assert resume.describe_changes(saved, changes) == [
    "  train.learning_rate: 0.001 -> 0.0005",
    "  train.num_steps: 100 -> 200",
  ]


@pytest.mark.parametrize(
  "path, value",
  [("model.width", 64), ("model.tsnet.head_mlp", [64, 32]), ("model.nocs_head", "per_class"),
   ("data.num_workers", 8)],
)  # fmt: skip
def test_changes_the_checkpoints_cannot_take_are_refused(path, value):
  saved = _saved()
  with pytest.raises(resume.ResumeError, match=rf"{path}: .* -> {re.escape(repr(value))}\n"):
    resume.resumed_config(saved, {path: value, "train.num_steps": 300}, workdir="w")


def test_compute_only_model_fields_may_change():
  saved = _saved()
  changes = {"model.attention": "chunked", "model.dtype": "bfloat16"}
  config = resume.resumed_config(saved, changes)
  assert config.model.attention == "chunked" and config.model.dtype == "bfloat16"
