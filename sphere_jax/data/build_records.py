"""Writes the record shards of a config's training set (see `sphere_jax.data.records`).

  python -m sphere_jax.data.build_records --config configs/synthetic.py --out DIR
  python train.py --config configs/synthetic.py --config.data.records=DIR

The shards go straight into DIR (records_info.json and records-*.array_record), with the
fingerprint of the config's inputs, so the second command uses them as they are. Config
overrides go after --config as `--set data.root=data/other`. A DIR that already holds shards of
the same inputs is left alone; of other inputs, it is refused (naming what changed) unless
--overwrite is given.
"""

import argparse
import json
import os
import sys
import time

from sphere_jax import config as config_lib


def _parse_value(text: str):
  try:
    return json.loads(text)
  except ValueError:
    return text  # a bare string


def main(argv: list[str] | None = None) -> None:
  parser = argparse.ArgumentParser(
    prog="python -m sphere_jax.data.build_records",
    description=__doc__,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  parser.add_argument("--config", required=True, help="a config file (get_config())")
  parser.add_argument(
    "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field"
  )
  parser.add_argument("--out", required=True, help="output folder: the shards go directly here")
  parser.add_argument("--shard-size", type=int, default=2000)
  parser.add_argument("--limit", type=int, default=None, help="first N instances only")
  parser.add_argument("--overwrite", action="store_true", help="replace shards of other inputs")
  args = parser.parse_args(argv)

  from sphere_jax.data import datasets, records

  config = config_lib.load_config_file(args.config)
  for item in args.set:
    key, sep, value = item.partition("=")
    if not sep:
      parser.error(f"--set {item!r}: expected KEY=VALUE")
    node = config
    *parents, leaf = key.split(".")
    for k in parents:
      node = node[k]
    node[leaf] = _parse_value(value)
  config.data.records = args.out
  config_lib.validate(config)
  datasets.prepare_images(config)  # generates the synthetic set if absent
  now = datasets.records_fingerprint(config)
  if os.path.exists(os.path.join(args.out, records.INFO_FILE)):
    try:
      records.check_fingerprint(args.out, now)
      print(f"{args.out} already holds the shards of these inputs: nothing to do")
      return
    except ValueError as e:
      if not args.overwrite:
        raise SystemExit(f"error: {e}\n(or pass --overwrite to rewrite them)") from None
  start = time.time()

  def progress(done, total):
    if done == total or done % 200 == 0:
      rate = done / max(time.time() - start, 1e-9)
      print(f"\r{args.out}: {done}/{total} instances, {rate:.0f}/s", end="", file=sys.stderr)

  info = datasets.write_config_records(
    config, args.out, shard_size=args.shard_size, limit=args.limit, progress=progress,
    fingerprint=now,
  )  # fmt: skip
  print(f"\nwrote {info['num_records']} records ({info['skipped']} skipped) to {args.out}")


if __name__ == "__main__":
  main()
