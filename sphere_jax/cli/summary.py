"""Parameter table of a config's model per component: `python -m sphere_jax.cli.summary`.

  python -m sphere_jax.cli.summary                  # the paper config (real275), L = 2, 4, 6, 8
  python -m sphere_jax.cli.summary --config synthetic --config.model.width=128
  python -m sphere_jax.cli.summary --workdir workdirs/synthetic

The table and the paper's totals: sphere_jax/models/summary.py.
"""

import os
import sys

from absl import flags

from sphere_jax import command_line

USAGE = """\
Prints the parameter count of a config's model per component (the paper config: its table too).
usage: python -m sphere_jax.cli.summary [--config=NAME|FILE[:ARG]] [--config.a.b=V] [--layers=2,4]
       python -m sphere_jax.cli.summary --workdir=DIR"""
PAPER_CONFIG = os.path.join(command_line.CONFIGS_DIR, "real275.py")
PAPER_LAYERS = (2, 4, 6, 8)  # models.summary.PAPER_TOTAL_M's depths (no JAX import for --help)


def define_flags(fv: flags.FlagValues, argv: list[str] | None = None) -> None:
  command_line.define_config_flag(fv, argv, default=PAPER_CONFIG)
  flags.DEFINE_string("workdir", None, "the config.json of this training workdir instead",
                      flag_values=fv)  # fmt: skip
  flags.DEFINE_list(
    "layers", None, "encoder depths L (default: the config's; the paper config's 2,4,6,8)",
    flag_values=fv,
  )  # fmt: skip


def summary_from_flags(fv: flags.FlagValues) -> int:
  from ml_collections import config_flags

  from sphere_jax import config as config_lib
  from sphere_jax.models import summary

  if fv.workdir:
    config, is_paper = config_lib.read_config(fv.workdir), False
  else:
    config = config_lib.migrate(fv.config)
    config_lib.import_extensions(config, where=fv["config"].config_filename)
    config_lib.validate(config)
    # The paper's totals stand beside the paper config only: not another file or overrides.
    same_file = os.path.realpath(fv["config"].config_filename) == os.path.realpath(PAPER_CONFIG)
    is_paper = same_file and not config_flags.get_override_values(fv["config"])
  config_lib.check_registered(config, config_lib.extensions.MODEL_FIELDS)
  if fv.layers is None:
    layers = list(PAPER_LAYERS) if is_paper else [config.model.num_layers]
  else:
    try:
      layers = [int(x) for x in fv.layers]
    except ValueError:
      print(f"error: --layers={','.join(fv.layers)}: expected integers", file=sys.stderr)
      return 2
  print(summary.render(summary.table_rows(config.model, layers), paper=is_paper))
  return 0


def main(argv: list[str] | None = None) -> int:
  """The shell's command line (argv None: exits with the status) or these flags from Python."""
  return command_line.run(USAGE, define_flags, summary_from_flags, argv)


if __name__ == "__main__":
  main()
