"""Prints a resolved config: `python -m sphere_jax.config NAME|FILE[:ARG] [--config.a.b=V]`.

  python -m sphere_jax.config real275                  # the paper config, every field
  python -m sphere_jax.config configs/synthetic.py:size=tiny --diff
  python -m sphere_jax.config --workdir workdirs/synthetic    # what a run was trained with

Every field is printed as `path = value`, then the fields that differ from the schema's
defaults (`sphere_jax/config/schema.py`, the paper's values) as `path: default -> value`.
"""

import sys

from absl import flags

from sphere_jax import command_line

USAGE = """\
Prints a resolved config (every field, then what differs from the schema's paper defaults).
usage: python -m sphere_jax.config NAME|FILE[:ARG] [--config.a.b=V] [--diff] | --workdir=DIR"""


def define_flags(fv: flags.FlagValues, argv: list[str] | None = None) -> None:
  command_line.define_config_flag(fv, argv)
  flags.DEFINE_string("workdir", None, "print this workdir's config.json instead",
                      flag_values=fv)  # fmt: skip
  flags.DEFINE_bool("diff", False, "print only the fields that differ from the defaults",
                    flag_values=fv)  # fmt: skip


def flat(tree: dict, prefix: str = "") -> dict[str, object]:
  """{'model.nside': 8, ...} of a nested config dict."""
  out = {}
  for key in sorted(tree):
    value = tree[key]
    if isinstance(value, dict):
      out.update(flat(value, f"{prefix}{key}."))
    else:
      out[f"{prefix}{key}"] = value
  return out


def differences(config: dict, defaults: dict) -> list[tuple[str, object, object]]:
  """(path, default, value) of every field whose value is not the default (absent: None)."""
  a, b = flat(defaults), flat(config)
  return [(k, a.get(k), b[k]) for k in b if a.get(k, object()) != b[k]]


def print_from_flags(fv: flags.FlagValues) -> int:
  from sphere_jax import config as config_lib

  if fv.workdir:
    config = config_lib.read_config(fv.workdir)
  elif fv.config is not None:
    config = config_lib.migrate(fv.config)
    config_lib.import_extensions(config, where=fv["config"].config_filename)
    config_lib.validate(config)
  else:
    raise ValueError("name a config (a built-in name or a file) or pass --workdir DIR")
  resolved = config.to_dict()
  changed = differences(resolved, config_lib.default_config().to_dict())
  if not fv.diff:
    for path, value in flat(resolved).items():
      print(f"{path} = {value!r}")
    print()
  print(f"{len(changed)} fields differ from the schema's defaults:")
  for path, default, value in changed:
    print(f"  {path}: {default!r} -> {value!r}")
  return 0


def main(argv: list[str] | None = None) -> int:
  """The shell's command line (argv None) or these flags from Python; a first argument that is
  not a flag is the config (`python -m sphere_jax.config real275`)."""
  args = list(sys.argv[1:] if argv is None else argv)
  if args and not args[0].startswith("-"):
    args[0] = f"--config={args[0]}"
  if argv is None:
    sys.argv[1:] = args
    return command_line.run(USAGE, define_flags, print_from_flags)
  return command_line.run(USAGE, define_flags, print_from_flags, args)


if __name__ == "__main__":
  main()
