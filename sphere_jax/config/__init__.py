"""The run configuration: schema, validation, config files and named variants.

  schema.py    `default_config()`: every field a run reads, the paper's values as defaults
  checks.py    `validate` / `config_problems`: every bad value named, before any work
  files.py     `load_config_file("path[:arg]")`, workdir `read_config` / `write_config`, and
               `migrate` (older workdirs' missing fields, JSON lists back to tuples)
  variants.py  `apply(config, arg)`: the ablation switches and size presets a config file's
               `get_config(arg)` takes (`configs/real275.py:loss=l2`)
  overrides.py `--config.a.b=V` texts parsed and laid over a workdir's config.json
  extensions.py  `config.extensions`: a fork's modules, imported before a config is read;
               `check_registered` (names a command uses), `record` (what a workdir needs)

`python -m sphere_jax.config NAME|FILE[:ARG]` prints a resolved config and its differences from
the schema's defaults.

A config is migrated and validated once, where it is loaded; models take plain values from it
(`sphere_jax.models.build`).
"""

from sphere_jax.config import checks, extensions, files, overrides, schema, variants
from sphere_jax.config.checks import CHOICES, ConfigError, config_problems, validate
from sphere_jax.config.extensions import ExtensionError, check_registered, import_extensions
from sphere_jax.config.files import (
  ConfigFileError,
  load_config_file,
  migrate,
  read_config,
  split_spec,
  write_config,
)
from sphere_jax.config.schema import (
  HOUSECAT6D_CATEGORIES,
  HOUSECAT6D_SYMMETRIC,
  NOCS_CATEGORIES,
  NOCS_SYMMETRIC,
  default_config,
  model_config,
)

__all__ = [
  "CHOICES",
  "HOUSECAT6D_CATEGORIES",
  "HOUSECAT6D_SYMMETRIC",
  "NOCS_CATEGORIES",
  "NOCS_SYMMETRIC",
  "ConfigError",
  "ConfigFileError",
  "ExtensionError",
  "check_registered",
  "checks",
  "extensions",
  "config_problems",
  "default_config",
  "files",
  "import_extensions",
  "load_config_file",
  "migrate",
  "model_config",
  "overrides",
  "read_config",
  "schema",
  "split_spec",
  "validate",
  "variants",
  "write_config",
]
