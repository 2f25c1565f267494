"""A fork's registered loss, grid or image backbone, carried by the workdir that uses it.

`config.extensions` is a tuple of module names (`("my_fork.losses",)`). Every way a config is
loaded (`files.load_config_file`, `files.read_config`: train, evaluate, predict, export, the
study, summary) imports them first, so a name they register is known before anything reads it.
A run also records the modules it needs itself: `record` adds the module that registered each
non-built-in name the config uses (a config file that merely imports its fork module, as
CONTRIBUTING.md's examples do, gets a workdir that names it), and train.py writes the result
into config.json. Why module names rather than an entry-point group: a workdir must say which
code it needs on its own, whether or not the fork is an installed distribution (a module on
PYTHONPATH beside a checkout is how most research forks start), and an entry-point group would
load every installed fork's registrations into every run, colliding names across forks.

What this trusts: the named modules are code already on this machine's Python path, imported
as big_vision's configs import the model modules they name; names are dotted identifiers only,
never paths, and each command prints the modules it imports (docs/safety.md).

The names a config uses are checked where a command needs them (`check_registered`): training
the loss, the grid and the image backbone; inference, export and summaries only the model's.
"""

import importlib
import importlib.util
import re
import sys

import ml_collections

from sphere_jax import registry
from sphere_jax.config import checks

REGISTRY_FIELDS = checks.REGISTRY_FIELDS  # loss.name, model.grid, model.image_features
MODEL_FIELDS = ("model.grid", "model.image_features")  # what inference needs
_MODULE_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")
_IMPORTED: set[str] = set()  # printed once per process


class ExtensionError(checks.ConfigError):
  """An extension module that cannot be imported, or a name no imported module registered."""


def _builtin(field: str) -> tuple[str, ...]:
  return checks.CHOICES[field]


def _get(config, path: str):
  node = config
  for part in path.split("."):
    if not isinstance(node, (ml_collections.ConfigDict, dict)) or part not in node:
      return None
    node = node[part]
  return node


def import_extensions(config, where: str = "config") -> tuple[str, ...]:
  """Imports every module of `config.extensions`; returns their names.

  Raises:
    ExtensionError: a name that is not a dotted identifier, or a module that does not import
      (naming `where`, e.g. the config.json, and how to make it importable).
  """
  names = _get(config, "extensions") or ()
  if isinstance(names, str) or not all(isinstance(n, str) for n in names):
    raise ExtensionError(f"{where}: extensions={names!r}: expected a tuple of module names")
  for name in names:
    if not _MODULE_NAME.match(name):
      raise ExtensionError(f"{where}: extensions: {name!r} is not a module name (a.b.c)")
    try:
      importlib.import_module(name)
    except ImportError as e:
      raise ExtensionError(
        f"{where}: extensions: cannot import {name!r} ({e}); install the fork that provides "
        "it (pip install -e FORK) or put its folder on PYTHONPATH"
      ) from None
    if name not in _IMPORTED:
      _IMPORTED.add(name)
      print(f"imported extension module {name}", file=sys.stderr)
  return tuple(names)


def check_registered(config, fields=REGISTRY_FIELDS, where: str | None = None) -> None:
  """Raises ExtensionError for each of `fields` whose value is neither built in nor registered
  (`where`, e.g. the config.json, starts the message)."""
  problems = []
  for field in fields:
    value = _get(config, field)
    if value is None or value in _builtin(field):
      continue
    table = registry.for_field(field)
    if table is None or value not in table:
      known = [*_builtin(field), *(n for n in (table.names() if table else ()) if n)]
      decorator = {
        "loss.name": "losses.register",
        "model.grid": "grids.register",
        "model.image_features": "image_features.register_image_backbone",
      }[field]
      problems.append(
        f"{field}={value!r} is not registered (known: {'|'.join(dict.fromkeys(known))}); "
        + registry.how_to_register(field, value, decorator)
      )
  if problems:
    raise ExtensionError((f"{where}: " if where else "") + "\n".join(problems))


def record(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """`config` with `extensions` extended by the module that registered each non-built-in name
  it uses (in field order); the config is changed in place and returned.

  Raises:
    ExtensionError: a name registered by a module that cannot be imported by its name (the
      config file itself, or a script run as __main__): a later command could not find it.
  """
  modules = list(_get(config, "extensions") or ())
  for field in REGISTRY_FIELDS:
    value = _get(config, field)
    table = registry.for_field(field)
    if value is None or value in _builtin(field) or table is None or value not in table:
      continue
    module = table.module_of(value)
    importable = module != "__main__" and _MODULE_NAME.match(module)
    if importable:
      try:
        importable = importlib.util.find_spec(module) is not None
      except (ImportError, ValueError):
        importable = False
    if not importable:
      raise ExtensionError(
        f"{field}={value!r} is registered by {module!r}, which a later command cannot import "
        "by name (a config file or a script): move the registration into a module on the "
        "Python path and list it in config.extensions"
      )
    if module not in modules:
      modules.append(module)
  config.extensions = tuple(modules)
  return config
