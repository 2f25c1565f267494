"""Reading configs: `--config`-style files (`path[:arg]`) and a workdir's `config.json`.

Every way in ends in the same two steps, done here once: `migrate` (JSON lists back to tuples,
fields an older workdir lacks filled in) and `checks.validate`. Models then take plain values
and check nothing (`sphere_jax.models.build`).

`path:arg` is big_vision's convention, which absl's `config_flags.DEFINE_config_file` already
implements for `--config` (it calls `get_config(arg)`): `configs/real275.py:loss=l2`. The
config file parses `arg` with `variants.apply`.
"""

import importlib.util
import inspect
import json
import os
import warnings

import ml_collections

from sphere_jax import command_line
from sphere_jax.config import checks, extensions, schema
from sphere_jax.config import overrides as overrides_lib
from sphere_jax.io import atomic_write

CONFIG_JSON = "config.json"

# Fields whose default changed meaning after workdirs were written without them: the value
# those older workdirs were built with. Any other missing field takes the schema default,
# which is what older code built (`model.tsnet.head_mlp`, `model.nocs_head`,
# `model.class_embedding`, `model.tsnet.grouping` 'dense', `train.stage` 'both', difficulty
# 'standard'), or only a starting value that the restored parameters replace
# (`model.pos_embed_init`).
LEGACY_VALUES = {
  # The encoder blocks were an unrolled loop (parameters per block, not stacked for nnx.scan).
  "model.scan_layers": False,
  # The colour jitter and image noise ran in the data workers.
  "augment.image_ops": "host",
  # ColorPointNet++ grouped by ball query before kNN became the paper configs' grouping...
  "model.pointnet2.grouping": "dense",
  # ... and its FPS skipped near-origin points (AG-Pose's kernel) before the field existed.
  "model.pointnet2.fps_skip_origin": True,
}


class ConfigFileError(checks.ConfigError):
  """A config file or config.json that cannot be read; the message names the file."""


def split_spec(spec: str) -> tuple[str, str | None]:
  """'configs/real275.py:loss=l2' -> ('configs/real275.py', 'loss=l2'); no ':arg' -> None.

  The path ends at the first '.py:' (absl's config_flags splits at the first ':' too, so a
  path holding a ':' cannot take an arg there either).
  """
  head, sep, arg = spec.partition(".py:")
  if not sep:
    return spec, None
  return head + ".py", arg


def load_config_file(spec: str) -> ml_collections.ConfigDict:
  """The validated config of `path[:arg]` (or a built-in `name[:arg]`): `get_config(arg)` of
  the file, as `--config` takes; its `extensions` are imported before it is checked.

  Raises:
    ConfigFileError: the file is missing, is not Python, has no `get_config`, its
      `get_config` takes no arg but one was given, or it returns no ConfigDict.
    ConfigError: a bad value (or a bad arg), every one named.
  """
  path, arg = split_spec(command_line.resolve_config_spec(spec))
  if not os.path.isfile(path):
    raise ConfigFileError(f"config file {path!r}: no such file")
  module_spec = importlib.util.spec_from_file_location("_sphere_jax_config_file", path)
  if module_spec is None or module_spec.loader is None:
    raise ConfigFileError(f"config file {path!r}: not a Python file")
  module = importlib.util.module_from_spec(module_spec)
  module_spec.loader.exec_module(module)
  get_config = getattr(module, "get_config", None)
  if not callable(get_config):
    raise ConfigFileError(f"config file {path!r} defines no get_config()")
  if arg is None:
    config = get_config()
  elif not inspect.signature(get_config).parameters:
    raise ConfigFileError(f"config file {path!r}: get_config() takes no arg, got {arg!r}")
  else:
    config = get_config(arg)
  if not isinstance(config, ml_collections.ConfigDict):
    raise ConfigFileError(
      f"config file {path!r}: get_config() returned {type(config).__name__}, not a ConfigDict"
    )
  config = migrate(config)
  extensions.import_extensions(config, where=f"config file {path!r}")
  checks.validate(config)
  return config


def write_config(config: ml_collections.ConfigDict, workdir: str) -> str:
  """Writes the resolved config as `<workdir>/config.json` (atomically); returns its path."""
  path = os.path.join(workdir, CONFIG_JSON)
  return atomic_write.write_text(path, config.to_json_best_effort(indent=2, sort_keys=True))


def unknown_fields(saved: dict, base: dict | None = None, prefix: str = "") -> list[str]:
  """The dotted keys of a saved config that the current schema does not have (sorted)."""
  base = schema.default_config().to_dict() if base is None else base
  out = []
  for key, value in saved.items():
    path = f"{prefix}{key}"
    if key not in base:
      out.append(path)
    elif isinstance(value, dict) and isinstance(base[key], dict):
      out += unknown_fields(value, base[key], path + ".")
  return sorted(out)


def read_config(workdir: str, overrides=(), *, unknown: str = "warn") -> ml_collections.ConfigDict:
  """The validated config a workdir was trained with, migrated to the current schema.

  Fields added to the schema after the run was written read as `LEGACY_VALUES` where the
  older code built something else than today's default, else as the schema default. Its
  `extensions` are imported first; `overrides` ('a.b=V' texts, a command's `--config.a.b=V`)
  are then laid over it, each parsed as the type of the field it replaces. Fields the schema
  does not know (a typo, another version's or a fork's) are named: `unknown='warn'` warns and
  keeps them (evaluating, predicting), 'refuse' raises (a `--resume`, which would carry them on).

  Raises:
    FileNotFoundError: no config.json in `workdir`.
    ConfigFileError: config.json is not a JSON object, or has unknown fields (`unknown='refuse'`).
    ConfigError: a saved value no run can use.
  """
  path = os.path.join(workdir, CONFIG_JSON)
  if not os.path.exists(path):
    raise FileNotFoundError(f"{path} not found: is {workdir} a sphere-jax training workdir?")
  try:
    with open(path) as f:
      saved = json.load(f)
  except ValueError as e:
    raise ConfigFileError(f"{path} does not read as JSON: {e}") from None
  if not isinstance(saved, dict):
    raise ConfigFileError(f"{path}: expected a JSON object, found {type(saved).__name__}")
  strange = unknown_fields(saved)
  if strange and unknown == "refuse":
    raise ConfigFileError(
      f"{path}: unknown fields {', '.join(strange)}: not in this version's config schema (a "
      "typo, or another version's or a fork's field?); --resume would carry them on unread: "
      "remove them from config.json, or train afresh in another --workdir"
    )
  if strange:
    warnings.warn(
      f"{path}: unknown fields {', '.join(strange)} (not in this version's config schema): "
      "kept, but nothing reads them",
      stacklevel=2,
    )
  config = migrate(saved)
  extensions.import_extensions(config, where=path)
  pairs = []
  for text in overrides:
    key, sep, value = text.partition("=")
    if not sep:
      raise checks.ConfigError(f"--config.{text}: expected --config.a.b=V")
    pairs.append((key, value))
  config = overrides_lib.apply(config, pairs)
  try:
    checks.validate(config)
  except checks.ConfigError as e:
    where = path + (" with the command line's --config overrides" if pairs else "")
    raise checks.ConfigError(f"{where}: {e}") from None
  return config


def migrate(config: ml_collections.ConfigDict | dict) -> ml_collections.ConfigDict:
  """`config` over the current schema: legacy values for the fields it lacks, lists as tuples.

  A dict is a saved config.json (any schema age); a ConfigDict from a config file has every
  schema field already (it starts from `default_config()`), so only its lists change.
  """
  saved = config.to_dict() if isinstance(config, ml_collections.ConfigDict) else config
  base = schema.default_config().to_dict()
  for key, value in LEGACY_VALUES.items():
    if _lookup(saved, key) is _ABSENT:
      _assign(base, key, value)
  return ml_collections.ConfigDict(_as_tuples(_laid_over(base, saved)))


_ABSENT = object()


def _lookup(tree: dict, path: str):
  for key in path.split("."):
    if not isinstance(tree, dict) or key not in tree:
      return _ABSENT
    tree = tree[key]
  return tree


def _assign(tree: dict, path: str, value) -> None:
  *parents, last = path.split(".")
  for key in parents:
    tree = tree[key]
  tree[last] = value


def _laid_over(base: dict, saved: dict) -> dict:
  """`saved` laid over `base`, recursively: every saved value wins, missing ones come from base."""
  out = dict(base)
  for key, value in saved.items():
    nested = isinstance(value, dict) and isinstance(base.get(key), dict)
    out[key] = _laid_over(base[key], value) if nested else value
  return out


def _as_tuples(value):
  """Lists (how JSON stores tuples) back to tuples, nested ones included, in dicts too."""
  if isinstance(value, dict):
    return {k: _as_tuples(v) for k, v in value.items()}
  if isinstance(value, (list, tuple)):
    return tuple(_as_tuples(v) for v in value)
  return value
