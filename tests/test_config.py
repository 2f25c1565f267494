"""Tests of sphere_jax/config.py's validation: every bad value named, before any work."""

import glob
import os
import re

import hypothesis.strategies as st
import pytest
from hypothesis import given, settings

from sphere_jax import config as config_lib
from sphere_jax.config import ConfigError, default_config, validate

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_every_shipped_config_is_valid():
  files = glob.glob(os.path.join(REPO, "configs", "*.py"))
  files += glob.glob(os.path.join(REPO, "configs", "ablations", "*.py"))
  files = [f for f in files if not f.endswith("__init__.py")]
  assert len(files) > 10
  validate(default_config())
  for path in files:
    validate(config_lib.load_config_file(path))


def test_flash_attention_is_named_with_the_allowed_values():
  c = default_config()
  c.model.attention = "flash"
  with pytest.raises(ConfigError) as e:
    validate(c)
  assert str(e.value) == (
    "bad config: model.attention='flash': expected one of softmax|chunked|linear"
  )


def test_choices_match_the_modules_that_take_them():
  """The schema's lists are the ones the model code accepts (no drift either way)."""
  from sphere_jax import losses
  from sphere_jax.data import datasets
  from sphere_jax.geometry import grids
  from sphere_jax.models import attention, encoder, image_features

  assert set(config_lib.CHOICES["model.attention"]) == set(attention.NAMES)
  assert set(config_lib.CHOICES["model.grid"]) == set(grids.GRID_NAMES)
  assert set(config_lib.CHOICES["model.image_features"]) == set(image_features.BACKBONES)
  assert set(config_lib.CHOICES["model.pos_embed_init"]) == set(encoder.POS_EMBED_INITS)
  assert set(config_lib.CHOICES["data.name"]) == set(datasets.NAMES)
  c = default_config()
  c.loss.name = "no_such_loss"
  with pytest.raises(ConfigError, match=re.escape("|".join(losses.names()))):
    validate(c)


@settings(max_examples=40, deadline=None)
@given(key=st.sampled_from(sorted(config_lib.CHOICES)), value=st.text(max_size=12))
def test_any_unknown_enum_value_names_its_key(key, value):
  choices = config_lib.CHOICES[key]
  c = default_config()
  section, *rest = key.split(".")
  node = c[section]
  for k in rest[:-1]:
    node = node[k]
  node[rest[-1]] = value
  if value in choices:
    validate(c)
  else:
    with pytest.raises(ConfigError, match=re.escape(f"{key}={value!r}: expected one of ")):
      validate(c)


def test_ranges_tuples_and_every_problem_in_one_error():
  c = default_config()
  c.train.batch_size = 0
  c.model.width = 90  # not a multiple of 4 heads
  c.model.pointnet2.radii = ((0.1,),)  # 1 level for 4
  c.augment.scale = (1.2, 0.8)
  c.data.num_points = -5
  with pytest.raises(ConfigError) as e:
    validate(c)
  text = str(e.value)
  for want in (
    "train.batch_size=0: expected a positive integer",
    "model.width=90: expected a multiple of model.num_heads=4",
    "model.pointnet2.radii=((0.1,),): expected 4 entries",
    "augment.scale=(1.2, 0.8): expected (low, high) with 0 < low <= high",
    "data.num_points=-5: expected a positive integer",
  ):
    assert want in text, text
  assert len(config_lib.config_problems(c)) == 5


def test_unknown_fields_pass_and_missing_known_ones_are_skipped():
  c = default_config().to_dict()
  c["model"]["a_fork_switch"] = "anything"
  c["extra"] = {"note": 1}
  del c["model"]["attention"]
  del c["data"]
  assert config_lib.config_problems(c) == []
  c["model"]["grid"] = "cube"
  assert config_lib.config_problems(c) == [
    "model.grid='cube': expected one of healpix|equirectangular|super_fibonacci"
  ]


def test_bools_are_not_numbers_and_numbers_are_not_bools():
  c = default_config().to_dict()  # a config.json's values: no ConfigDict type checks
  c["train"]["num_steps"] = True  # an int field given a bool
  c["model"]["use_rgb"] = 1
  assert config_lib.config_problems(c) == [
    "train.num_steps=True: expected a positive integer",
    "model.use_rgb=1: expected True or False",
  ]
