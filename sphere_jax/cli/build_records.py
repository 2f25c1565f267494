"""Writes the record shards of a config's training set (see `sphere_jax.data.records`).

  python -m sphere_jax.cli.build_records --config configs/synthetic.py --out DIR
  python train.py --config configs/synthetic.py --config.data.records=DIR

The shards go straight into DIR (records_info.json and records-*.array_record), with the
fingerprint of the config's inputs, so the second command uses them as they are. Config
fields are overridden as in train.py: `--config.data.root=data/other`. A DIR that already
holds shards of the same inputs is left alone; of other inputs, it is refused (naming what
changed) unless --overwrite is given.
"""

import os

from absl import flags

from sphere_jax import command_line

USAGE = """\
Writes the training record shards of a config (records_info.json, records-*.array_record).
usage: python -m sphere_jax.cli.build_records --config=FILE[:ARG] --out=DIR [--config.a.b=V]"""


def define_flags(fv: flags.FlagValues, argv: list[str] | None = None) -> None:
  command_line.define_config_flag(
    fv, argv, help_text="config: a built-in name or a file (required); --config.a.b=V "
    "overrides a field",
  )  # fmt: skip
  flags.DEFINE_string(
    "out", None, "shards folder: records_info.json, records-*.array_record (required)",
    flag_values=fv,
  )  # fmt: skip
  flags.DEFINE_integer("shard_size", 2000, "records per shard", 1, flag_values=fv)
  flags.DEFINE_integer("limit", None, "first N instances only", 1, flag_values=fv)
  flags.DEFINE_bool("overwrite", False, "replace shards of other inputs", flag_values=fv)
  flags.mark_flags_as_required(["config", "out"], flag_values=fv)


def build_from_flags(fv: flags.FlagValues) -> int:
  from sphere_jax import config as config_lib
  from sphere_jax import progress
  from sphere_jax.data import datasets, records

  config = fv.config
  config.data.records = fv.out
  config_lib.import_extensions(config, where=fv["config"].config_filename)
  config_lib.validate(config)
  datasets.prepare_images(config)  # generates the synthetic set if absent
  now = datasets.records_fingerprint(config)
  if os.path.exists(os.path.join(fv.out, records.INFO_FILE)):
    try:
      records.check_fingerprint(fv.out, now)
      print(f"{fv.out} already holds the shards of these inputs: nothing to do")
      return 0
    except ValueError as e:
      if not fv.overwrite:
        raise ValueError(f"{e}\n(or pass --overwrite to rewrite them)") from None
  reporter = progress.Reporter("records", "instance", every=200)
  try:
    info = datasets.write_config_records(
      config, fv.out, shard_size=fv.shard_size, limit=fv.limit, progress=reporter,
      fingerprint=now,
    )  # fmt: skip
  finally:
    reporter.close()
  print(f"wrote {info['num_records']} records ({info['skipped']} skipped) to {fv.out}")
  return 0


def main(argv: list[str] | None = None) -> int:
  """The shell's command line (argv None: exits with the status) or these flags from Python."""
  return command_line.run(USAGE, define_flags, build_from_flags, argv)


if __name__ == "__main__":
  main()
