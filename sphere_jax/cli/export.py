"""Exports a trained workdir's inference path: `python -m sphere_jax.cli.export`.

  python -m sphere_jax.cli.export --workdir workdirs/synthetic --out model.jaxexport
  python -m sphere_jax.cli.export --workdir W --out M.jaxexport --platforms cpu --step 3600

The artefact and its layout: sphere_jax/inference/export.py. `--config.a.b=V` overrides a field
of the workdir's config.json (e.g. eval.ransac_hypotheses, baked into the function).
"""

import os
import sys

from absl import flags

from sphere_jax import command_line

USAGE = """\
Exports a trained workdir's inference path (jax.export, symbolic instance count) to one file.
usage: python -m sphere_jax.cli.export --workdir=DIR --out=FILE.jaxexport [--platforms=cpu,cuda]"""
# inference.export.PLATFORMS, repeated so that --help imports no JAX (tests/test_export.py).
PLATFORMS = ("cpu", "cuda", "rocm", "tpu")


def define_flags(fv: flags.FlagValues, argv=None) -> None:
  flags.DEFINE_string(
    "workdir", None, "A training workdir (config.json + checkpoints).", flag_values=fv
  )
  flags.DEFINE_string(
    "out", None, "The artefact file, e.g. model.jaxexport (JSON beside it).", flag_values=fv
  )
  flags.DEFINE_integer(
    "step", None, "Checkpoint step (default: the newest that reads).", flag_values=fv
  )
  flags.DEFINE_list(
    "platforms", ["cpu", "cuda"], f"Lower for these, of {', '.join(PLATFORMS)}.", flag_values=fv
  )
  flags.DEFINE_integer(
    "seed", 0, "The seed of point sampling and RANSAC (as Predictor's).", flag_values=fv
  )


def export_from_flags(fv: flags.FlagValues) -> int:
  if not fv.workdir or not fv.out:
    print("error: --workdir and --out are required (see --help)", file=sys.stderr)
    return 2
  unknown = [p for p in fv.platforms if p not in PLATFORMS]
  if unknown or not fv.platforms:
    print(
      f"error: --platforms={','.join(fv.platforms)}: choose from {', '.join(PLATFORMS)}",
      file=sys.stderr,
    )
    return 2
  from sphere_jax import compile_cache
  from sphere_jax import config as config_lib
  from sphere_jax.inference import Predictor, export

  compile_cache.enable()
  config = config_lib.read_config(fv.workdir, overrides=fv[command_line.OVERRIDES_FLAG].value)
  predictor = Predictor.from_checkpoint(fv.workdir, step=fv.step, config=config, seed=fv.seed)
  serialized, weights, metadata = export.export_predictor(predictor, fv.platforms)
  path, meta_path = export.write(fv.out, serialized, weights, metadata)
  size = os.path.getsize(path) / 2**20
  print(
    f"wrote {path} ({size:.1f} MiB, platforms {', '.join(metadata['platforms'])}) and {meta_path}"
  )
  return 0


def main(argv: list[str] | None = None) -> int:
  """The shell's command line (argv None: exits with the status) or these flags from Python."""
  return command_line.run(USAGE, define_flags, export_from_flags, argv, workdir_overrides=True)


if __name__ == "__main__":
  main()


if __name__ == "__main__":
  main()
