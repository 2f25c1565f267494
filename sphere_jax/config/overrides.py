"""`--config.a.b=V` overrides applied to a config read from a file or a workdir's config.json.

config_flags applies the overrides of a `--config FILE` itself. A command that reads a
workdir (evaluate, predict, export) has no config file: its overrides come off the command
line as (key, text) pairs (`command_line.run(..., workdir_overrides=True)`) and are parsed here,
each text as the type of the field it replaces, as config_flags parses them: booleans as
true/false/1/0, tuples as Python literals (`--config.model.equirect_shape=(12,16)`).
"""

import ast
from collections.abc import Iterable

import ml_collections


def resolve_field(key: str, config: ml_collections.ConfigDict, what: str) -> str:
  """`key` if it names a field (not a section) of `config`; ValueError naming `what` if not."""
  node = config
  for part in key.split("."):
    if not isinstance(node, ml_collections.ConfigDict) or part not in node:
      raise ValueError(f"{what}: no config field {key!r}")
    node = node[part]
  if isinstance(node, ml_collections.ConfigDict):
    raise ValueError(f"{what}: {key!r} is a config section, not a field")
  return key


def field_value(config: ml_collections.ConfigDict, key: str):
  node = config
  for part in key.split("."):
    node = node[part]
  return node


def coerce(value: str, current, what: str):
  """`value` parsed as the type of the field's current value (as absl's config flags do)."""
  try:
    if isinstance(current, bool):
      low = value.lower()
      if low not in ("true", "false", "1", "0"):
        raise ValueError(value)
      return low in ("true", "1")
    if isinstance(current, int):
      return int(value)
    if isinstance(current, float):
      return float(value)
    if isinstance(current, tuple | list):
      parsed = ast.literal_eval(value)
      if not isinstance(parsed, tuple | list):
        raise ValueError(value)
      return tuple(parsed)
  except (ValueError, SyntaxError) as e:
    raise ValueError(f"{what}: {value!r} is not a {type(current).__name__}") from e
  return value


def apply(
  config: ml_collections.ConfigDict, overrides: Iterable[tuple[str, str]]
) -> ml_collections.ConfigDict:
  """A copy of `config` with each (key, text) override parsed and set."""
  config = ml_collections.ConfigDict(config.to_dict())
  for key, text in overrides:
    what = f"--config.{key}={text}"
    *path, last = resolve_field(key, config, what).split(".")
    node = config
    for part in path:
      node = node[part]
    node[last] = coerce(text, node[last], what)
  return config
