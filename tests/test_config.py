"""Tests of the sphere_jax.config package: validation (every bad value named, before any work),
config files with `path:arg`, the named variants, and their table in docs/ablations.md."""

import glob
import json
import os
import re

import hypothesis.strategies as st
import pytest
from hypothesis import given, settings

from sphere_jax import config as config_lib
from sphere_jax.config import ConfigError, default_config, validate, variants

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_every_shipped_config_and_named_variant_is_valid():
  files = glob.glob(os.path.join(REPO, "configs", "*.py"))
  files = [f for f in files if not f.endswith("__init__.py")]
  assert len(files) == 4
  validate(default_config())
  for path in files:
    validate(config_lib.load_config_file(path))
  # Every ablation row of the paper on the paper config (loaded validates it).
  real275 = os.path.join(REPO, "configs", "real275.py")
  for name in variants.SWITCHES:
    for value in variants.choices(name):
      config_lib.load_config_file(f"{real275}:{name}={value}")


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
  from sphere_jax.models import pointnet2
  from sphere_jax.synthetic import hard

  for net in ("pointnet2", "tsnet"):
    assert config_lib.CHOICES[f"model.{net}.grouping"] == pointnet2.GROUPINGS
  assert config_lib.CHOICES["data.synthetic.difficulty"] == hard.DIFFICULTIES
  c = default_config()
  c.loss.name = "no_such_loss"
  validate(c)  # a registry name is checked where a command uses it, after its extensions
  with pytest.raises(ConfigError, match=re.escape("|".join(losses.names()))) as error:
    config_lib.check_registered(c)
  assert "@losses.register('no_such_loss')" in str(error.value)  # how a fork adds it
  assert "config.extensions" in str(error.value)
  config_lib.check_registered(c, config_lib.extensions.MODEL_FIELDS)  # inference: no loss
  c.loss.name = ""
  with pytest.raises(ConfigError, match="loss.name=''"):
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
    config_lib.check_registered(c)
  elif key in config_lib.checks.REGISTRY_FIELDS:  # a fork's name: checked where it is used
    if value:
      validate(c)
    else:
      with pytest.raises(ConfigError, match=re.escape(f"{key}='': expected a name")):
        validate(c)
    with pytest.raises(ConfigError, match=re.escape(f"{key}={value!r} is not registered")):
      config_lib.check_registered(c)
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
  assert config_lib.config_problems(c) == []  # a name: registered grids are checked on use
  # The built-in grids first; a fork's grid registered by another test in this process
  # (tests/test_contributing.py's icosahedron) may follow them.
  with pytest.raises(ConfigError) as error:
    config_lib.check_registered(c, ("model.grid",))
  assert str(error.value).startswith(
    "model.grid='cube' is not registered (known: healpix|equirectangular|super_fibonacci"
  ), error.value
  assert "@grids.register('cube')" in str(error.value)


def test_bools_are_not_numbers_and_numbers_are_not_bools():
  c = default_config().to_dict()  # a config.json's values: no ConfigDict type checks
  c["train"]["num_steps"] = True  # an int field given a bool
  c["model"]["use_rgb"] = 1
  assert config_lib.config_problems(c) == [
    "train.num_steps=True: expected a positive integer",
    "model.use_rgb=1: expected True or False",
  ]


def _field(config, path):
  for key in path.split("."):
    config = config[key]
  return config


def test_each_switch_sets_the_field_it_claims_and_only_that():
  base = config_lib.load_config_file(os.path.join(REPO, "configs", "real275.py"))
  want = {
    "loss=l2": {"loss.name": "l2"},
    "grid=super_fibonacci": {"model.grid": "super_fibonacci"},
    "backbone=hp_ppf": {"model.point_backbone": "hp_ppf"},
    "image=resnet18": {"model.image_features": "resnet18"},
    "rgb=false": {"model.use_rgb": False},
    "radius=false": {"model.use_radius": False},
    "layers=0": {"model.num_layers": 0},
    "attention=chunked": {"model.attention": "chunked"},
    "head=shared": {"model.nocs_head": "shared"},
    "grouping=dense": {"model.pointnet2.grouping": "dense"},
    "ts_grouping=knn": {"model.tsnet.grouping": "knn"},
    "pos_embed=anchor_fourier": {"model.pos_embed_init": "anchor_fourier"},
    "class_embed=true": {"model.class_embedding": True},
  }
  assert {arg.split("=")[0] for arg in want} == set(variants.SWITCHES)
  flat_base = _flatten(base.to_dict())
  for arg, fields in want.items():
    config = config_lib.load_config_file(os.path.join(REPO, "configs", f"real275.py:{arg}"))
    changed = {k: v for k, v in _flatten(config.to_dict()).items() if flat_base[k] != v}
    assert changed == {**fields, "workdir": f"workdirs/real275-{arg}"}, arg
    assert type(_field(config, next(iter(fields)))) is type(next(iter(fields.values())))


def _flatten(d, prefix=""):
  out = {}
  for k, v in d.items():
    out.update(_flatten(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
  return out


def test_the_tiny_preset_and_a_switch_compose_and_name_the_workdir():
  synthetic = os.path.join(REPO, "configs", "synthetic.py")
  config = config_lib.load_config_file(f"{synthetic}:size=tiny,layers=2")
  assert config.model.nside == 2 and config.data.num_points == 128  # the preset
  assert config.model.num_layers == 2  # the switch wins over the preset's 1 layer
  assert config.workdir == "workdirs/synthetic-size=tiny,layers=2"
  # A synthetic set of other sizes lives in other folders (the base's would be refused).
  assert (config.data.root, config.data.records) == (
    "data/synthetic-tiny",
    "data/synthetic_records-tiny",
  )
  quick = config_lib.load_config_file(f"{synthetic}:size=quick")
  assert quick.model.nside == 4 and quick.data.num_points == 512
  assert quick.model.point_backbone == "none"  # quick keeps every code path of the base


@pytest.mark.parametrize(
  "arg, message",
  [
    ("loss", "expected name=value pairs"),
    ("loss=l2,,grid=healpix", "expected name=value pairs"),
    ("lr=0.1", "unknown name 'lr'.*known: loss, grid.*size, plus"),
    ("plus=true", "unknown name 'plus'"),
    ("plus,loss=l2,plus", "'plus' is given twice"),
    ("stage=rotation", r"stage='rotation': expected one of ts"),
    ("model.nside=4", r"set single fields with --config\.a\.b=value"),
    ("loss=l2,loss=l1", "'loss' is given twice"),
    ("layers=3", r"layers='3': expected one of 0\|2\|4\|6\|8"),
    ("rgb=no", r"rgb='no': expected one of true\|false"),
    ("size=huge", r"size='huge': expected one of tiny\|quick"),
  ],
)
def test_a_bad_variant_arg_is_named(arg, message):
  path = os.path.join(REPO, "configs", "real275.py")
  with pytest.raises(ConfigError, match=message):
    config_lib.load_config_file(f"{path}:{arg}")


def test_a_registry_switch_takes_a_forks_name_checked_where_it_is_used():
  config = config_lib.load_config_file("real275:grid=cube")  # a built-in config by name
  assert config.model.grid == "cube"
  with pytest.raises(ConfigError, match=r"model\.grid='cube' is not registered \(known: healpix"):
    config_lib.check_registered(config)


def test_config_file_errors_name_the_file(tmp_path):
  with pytest.raises(config_lib.ConfigFileError, match="no such file"):
    config_lib.load_config_file(str(tmp_path / "missing.py:loss=l2"))
  bare = tmp_path / "bare.py"
  bare.write_text("X = 1\n")
  with pytest.raises(config_lib.ConfigFileError, match=r"bare\.py.*no get_config"):
    config_lib.load_config_file(str(bare))
  no_arg = tmp_path / "no_arg.py"
  no_arg.write_text("from sphere_jax.config import default_config\n"
                    "def get_config():\n  return default_config()\n")  # fmt: skip
  assert config_lib.load_config_file(str(no_arg)).model.grid == "healpix"
  with pytest.raises(config_lib.ConfigFileError, match=r"no_arg\.py.*takes no arg"):
    config_lib.load_config_file(f"{no_arg}:loss=l2")
  wrong = tmp_path / "wrong.py"
  wrong.write_text("def get_config():\n  return {'model': {}}\n")
  with pytest.raises(config_lib.ConfigFileError, match="returned dict, not a ConfigDict"):
    config_lib.load_config_file(str(wrong))
  assert config_lib.split_spec("a/b.py:loss=l2,size=tiny") == ("a/b.py", "loss=l2,size=tiny")
  assert config_lib.split_spec("a/b.py") == ("a/b.py", None)


def test_a_config_file_with_lists_is_loaded_with_tuples(tmp_path):
  path = tmp_path / "lists.py"
  path.write_text(
    "from sphere_jax.config import default_config\n"
    "def get_config():\n"
    "  c = default_config()\n"
    "  c.model.pointnet2.radii = [[0.1, 0.2]] * 4\n"
    "  return c\n"
  )
  config = config_lib.load_config_file(str(path))
  assert config.model.pointnet2.radii == ((0.1, 0.2),) * 4


def test_hard_difficulty_refuses_the_extra_depth_noise():
  c = default_config()
  c.data.synthetic.difficulty = "hard"
  validate(c)
  c.data.synthetic.depth_noise = True
  with pytest.raises(ConfigError, match="depth_noise=True: expected False"):
    validate(c)


def test_docs_show_the_switch_table_as_the_code_has_it():
  with open(os.path.join(REPO, "docs", "ablations.md")) as f:
    assert variants.markdown_table() in f.read()


def test_the_loss_switch_lists_the_built_in_losses():
  import subprocess
  import sys

  # A fresh process: other tests register fork losses in this one.
  code = "from sphere_jax import losses; print(' '.join(losses.names()))"
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
  assert tuple(out.stdout.split()) == variants.choices("loss")


_LEAVES = sorted(_flatten(default_config().to_dict()))


@settings(max_examples=25, deadline=None)
@given(dropped=st.sets(st.sampled_from(_LEAVES), max_size=8))
def test_a_saved_config_missing_any_fields_reads_back_whole(tmp_path_factory, dropped):
  """Saved values win, a missing field reads as the schema default (or LEGACY_VALUES), and
  every JSON list is a tuple again."""
  import json

  saved = default_config().to_dict()
  saved["model"]["width"] = 48  # a saved value that differs from the default
  for path in dropped:
    *parents, last = path.split(".")
    node = saved
    for key in parents:
      node = node[key]
    del node[last]
  folder = tmp_path_factory.mktemp("w")
  with open(folder / "config.json", "w") as f:
    json.dump(saved, f)
  got = _flatten(config_lib.read_config(str(folder)).to_dict())
  default = _flatten(default_config().to_dict())
  assert set(got) == set(default)
  for path, value in got.items():
    if path in dropped:
      want = config_lib.files.LEGACY_VALUES.get(path, default[path])
    else:
      want = 48 if path == "model.width" else default[path]
    assert value == want and type(value) is type(want), path


@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_any_set_of_switches_sets_exactly_its_fields(data):
  names = data.draw(st.lists(st.sampled_from(sorted(variants.SWITCHES)), unique=True, max_size=4))
  pairs = [(n, data.draw(st.sampled_from(variants.choices(n)))) for n in names]
  arg = ",".join(f"{n}={v}" for n, v in pairs)
  config = variants.apply(default_config(), arg)
  base = _flatten(default_config().to_dict())
  changed = {k: v for k, v in _flatten(config.to_dict()).items() if base[k] != v}
  want = {}
  for name, value in pairs:
    field = variants.SWITCHES[name].field
    typed = {"true": True, "false": False}.get(value, value)
    typed = int(typed) if field == "model.num_layers" else typed
    if typed != base[field]:
      want[field] = typed
  if pairs:
    want["workdir"] = f"workdirs/default-{arg}"
  assert changed == want


def test_device_image_ops_refuse_synthetic_only_noise_and_old_workdirs_keep_the_host(tmp_path):
  c = default_config()
  assert c.augment.image_ops == "device"
  c.augment.rgb_noise = "synthetic"
  with pytest.raises(ConfigError, match=r"augment\.rgb_noise='synthetic'.*augment\.image_ops"):
    validate(c)
  c.augment.image_ops = "host"  # VI-Net's CAMERA-only noise runs in the data workers
  validate(c)
  saved = default_config().to_dict()
  del saved["augment"]["image_ops"]  # a workdir written before the field: the host ran them
  with open(tmp_path / "config.json", "w") as f:
    json.dump(saved, f)
  assert config_lib.read_config(str(tmp_path)).augment.image_ops == "host"


def test_unknown_fields_of_a_workdir_config_are_named_warned_or_refused(tmp_path):
  import json
  import warnings

  saved = default_config().to_dict()
  saved["model"]["widht"] = 48  # a typo of model.width
  saved["trian"] = {"num_steps": 5}
  with open(tmp_path / "config.json", "w") as f:
    json.dump(saved, f)
  assert config_lib.files.unknown_fields(saved) == ["model.widht", "trian"]
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    config = config_lib.read_config(str(tmp_path))  # evaluate, predict: a warning, kept
  assert [str(w.message) for w in caught] == [
    f"{tmp_path / 'config.json'}: unknown fields model.widht, trian (not in this version's "
    "config schema): kept, but nothing reads them"
  ]
  assert config.model.width == default_config().model.width
  with pytest.raises(config_lib.ConfigFileError, match=r"config\.json: unknown fields "
                     r"model\.widht, trian: .*--resume would carry them on unread"):  # fmt: skip
    config_lib.read_config(str(tmp_path), unknown="refuse")
  with open(tmp_path / "config.json", "w") as f:
    json.dump(default_config().to_dict(), f)
  with warnings.catch_warnings():
    warnings.simplefilter("error")  # a config.json this version wrote: no warning
    config_lib.read_config(str(tmp_path), unknown="refuse")


def _changed(arg, base="real275.py"):
  """{field: value} where `FILE:arg` differs from FILE, the workdir left out."""
  path = os.path.join(REPO, "configs", base)
  flat_base = _flatten(config_lib.load_config_file(path).to_dict())
  config = config_lib.load_config_file(f"{path}:{arg}")
  got = {k: v for k, v in _flatten(config.to_dict()).items() if flat_base[k] != v}
  return got, got.pop("workdir")


def test_plus_is_the_projects_improvements_and_composes():
  assert _changed("plus") == (
    {"model.pos_embed_init": "anchor_fourier", "model.class_embedding": True},
    "workdirs/real275-plus",
  )
  # A switch beside it wins (whatever the order); it names the workdir in the arg's order.
  got, workdir = _changed("pos_embed=trunc_normal,plus,loss=l2")
  assert got == {"model.class_embedding": True, "loss.name": "l2"}
  assert workdir == "workdirs/real275-pos_embed=trunc_normal,plus,loss=l2"
  # The CPU recipe already holds both improvements: plus changes nothing there.
  assert _changed("plus", "synthetic.py")[0] == {}


def test_fidelity_lists_every_field_where_plus_differs():
  with open(os.path.join(REPO, "docs", "fidelity.md")) as f:
    text = f.read()
  section = text[text.index("## The `plus` variant") :]
  for name in ("real275.py", "camera25.py", "housecat6d.py"):
    for field in _changed("plus", name)[0]:
      assert f"`{field}`" in section, (name, field)


def test_every_field_of_the_paper_configs_is_cited_in_fidelity():
  """docs/fidelity.md names every field the paper configs hold (`a.b.c`, or a group as
  `a.b.*`), each in a row that gives the paper's words or the predecessor file."""
  with open(os.path.join(REPO, "docs", "fidelity.md")) as f:
    named = set(re.findall(r"`([a-z0-9_.]+(?:\.\*)?)`", f.read()))
  for name in ("real275.py", "camera25.py", "housecat6d.py"):
    config = config_lib.load_config_file(os.path.join(REPO, "configs", name))
    for field in _flatten(config.to_dict()):
      parts = field.split(".")
      groups = {".".join(parts[:i]) + ".*" for i in range(1, len(parts))}
      assert field in named or groups & named, (name, field)


def test_the_ts_stage_preset_is_vinets_first_step():
  got, workdir = _changed("stage=ts")
  assert got == {"train.stage": "ts", "train.batch_size": 128}  # VI-Net config/base.yaml bs
  assert workdir == "workdirs/real275-stage=ts"
  # `size=` shrinks what `stage=` sets, in either order.
  for arg in ("stage=ts,size=tiny", "size=tiny,stage=ts"):
    config = config_lib.load_config_file(os.path.join(REPO, "configs", f"synthetic.py:{arg}"))
    assert (config.train.stage, config.train.batch_size) == ("ts", 8)
  c = default_config()
  c.train.stage, c.train.ts_from = "ts", "workdirs/real275-stage=ts"
  with pytest.raises(ConfigError, match=r"train.ts_from='workdirs/real275-stage=ts': expected ''"):
    validate(c)
  c.train.stage, c.train.ts_from = "rotation", ""
  with pytest.raises(ConfigError, match=r"train.stage='rotation': expected one of both\|ts"):
    validate(c)


def test_knn_grouping_needs_k_points_at_every_level():
  c = default_config()
  c.model.pointnet2.nsamples = (16, 200)  # SA4 groups from SA3's 128 centres
  with pytest.raises(ConfigError) as e:
    validate(c)
  assert "model.pointnet2.nsamples=(16, 200): expected at most 128 with model.pointnet2." in str(
    e.value
  )
  c.model.pointnet2.grouping = "dense"  # a ball query pads a short neighbourhood instead
  validate(c)
