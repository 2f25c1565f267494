"""Command line of the study harness; see the package docstring for the arguments."""

import argparse
import fcntl
import os
import re
import sys

from sphere_jax.study import execute, plan, table

_SPLIT_NAME = re.compile(r"^[A-Za-z0-9_-]+$")


def _seeds(text: str) -> list[int]:
  """'3' -> seeds 1, 2, 3 (the configs' default seed is 1); '1,5,7' -> those seeds."""
  try:
    if "," in text:
      return [int(s) for s in text.split(",")]
    return list(range(1, int(text) + 1))
  except ValueError:
    raise argparse.ArgumentTypeError(f"--seeds {text!r}: a count N or a list 1,5,7") from None


def parse_splits(texts: list[str], config) -> list[execute.EvalSplit]:
  """--eval-split NAME:KEY=VALUE[;KEY=VALUE...] -> EvalSplits (the config's own one first)."""
  splits = [execute.DEFAULT_SPLIT]
  for text in texts:
    name, sep, rest = text.partition(":")
    if not sep or not _SPLIT_NAME.match(name) or name == "test":
      raise ValueError(f"--eval-split {text!r}: expected NAME:KEY=VALUE[;KEY=VALUE] (NAME != test)")
    overrides = []
    for item in rest.split(";"):
      key, value = plan.parse_assignment(item, config, f"--eval-split {text}")
      plan.check_value(key, value, config, f"--eval-split {text}")
      overrides.append(plan.Override(key, value))
    if name in [s.name for s in splits]:
      raise ValueError(f"--eval-split {text!r}: split {name} named twice")
    splits.append(execute.EvalSplit(name, f"eval_{name}", tuple(overrides)))
  return splits


def _splits_json(splits) -> list:
  return [[s.name, [list(o) for o in s.overrides]] for s in splits[1:]]


def _splits_from_json(items) -> list[execute.EvalSplit]:
  extra = [
    execute.EvalSplit(n, f"eval_{n}", tuple(plan.Override(k, v) for k, v in o)) for n, o in items
  ]
  return [execute.DEFAULT_SPLIT, *extra]


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(
    prog="python -m sphere_jax.study",
    description="Train and evaluate every variant x seed; tabulate mean and spread over seeds.",
  )
  parser.add_argument("--base", required=True, help="base config file (as train.py --config)")
  parser.add_argument("--out", required=True, help="study folder: study.json, runs, tables")
  parser.add_argument(
    "--vary", action="append", default=[], help="KEY=V1,V2,... (KEY: a config path or alias)"
  )
  parser.add_argument(
    "--one-at-a-time",
    action="store_true",
    help="rows change one switch each from the base (plus the base row), not a grid",
  )
  parser.add_argument("--seeds", type=_seeds, default=[1], help="N (seeds 1..N) or a list 1,5,7")
  parser.add_argument("--set", action="append", default=[], help="KEY=VALUE for every run")
  parser.add_argument(
    "--eval-split",
    action="append",
    default=[],
    help="NAME:KEY=VALUE[;KEY=VALUE] another test set to evaluate every run on "
    "(e.g. 'hard:data.root=data/synthetic_hard;data.test_masks=mrcnn')",
  )
  parser.add_argument("--extend", action="store_true", help="add these runs to the stored plan")
  parser.add_argument("--table-only", action="store_true", help="only (re)write the tables")
  parser.add_argument("--dry-run", action="store_true", help="print the runs and stop")
  args = parser.parse_args(argv)

  try:
    new_plan, config = plan.make_plan(
      args.base, args.set, args.vary, args.seeds, args.one_at_a_time
    )
    splits = parse_splits(args.eval_split, config)
    new_plan["eval_splits"] = _splits_json(splits)
    study = _reconcile(args.out, new_plan, args.extend)
  except (ValueError, FileNotFoundError) as e:
    print(f"study: {e}", file=sys.stderr)
    return 2
  runs = plan.runs_of(study)
  splits = _splits_from_json(study["eval_splits"])
  if args.dry_run:
    for run in runs:
      print(run.name, " ".join(o.flag() for o in run.overrides))
    return 0

  missing = [p for p in (execute.TRAIN_PY, execute.EVALUATE_PY) if not os.path.exists(p)]
  if missing and not args.table_only:
    print(f"study: {missing} not found: run from a source checkout of sphere-jax", file=sys.stderr)
    return 2
  os.makedirs(args.out, exist_ok=True)
  lock = open(os.path.join(args.out, "study.lock"), "w")  # noqa: SIM115 (held until exit)
  try:
    fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
  except BlockingIOError:
    print(
      f"study: {args.out} is in use by another study process (or by a run it left behind)",
      file=sys.stderr,
    )
    return 2
  plan.write_plan(args.out, study)
  failed = []
  if not args.table_only:
    sets = tuple(plan.Override(k, v) for k, v in study["sets"])
    for i, run in enumerate(runs):
      print(f"[{i + 1}/{len(runs)}] {run.name} ...", flush=True)
      result = execute.run_one(args.out, study["base"], sets, run, tuple(splits), lock.fileno())
      print(f"[{i + 1}/{len(runs)}] {run.name}: {result.status} ({result.message})", flush=True)
      if result.status == "failed":
        failed.append(run.name)
      elif result.status == "ran":
        table.write_tables(args.out, study, splits)  # a partial table after every new run
  table.write_tables(args.out, study, splits)
  print(open(os.path.join(args.out, "table.md")).read())
  if failed:
    print(f"study: {len(failed)} run(s) failed: {', '.join(failed)}", file=sys.stderr)
    return 1
  return 0


def _reconcile(out: str, new_plan: dict, extend: bool) -> dict:
  """plan.reconcile, with the eval splits merged like runs (same name, same overrides)."""
  stored = execute.read_json_or_none(os.path.join(out, "study.json"))
  if stored is None:
    return plan.reconcile(out, new_plan, extend)
  old_splits = {n: o for n, o in stored.get("eval_splits", [])}
  new_splits = {n: o for n, o in new_plan["eval_splits"]}
  for name in old_splits.keys() & new_splits.keys():
    if old_splits[name] != new_splits[name]:
      raise ValueError(f"--eval-split {name}: the stored plan evaluates it with other overrides")
  if not new_splits.keys() <= old_splits.keys() and not extend:
    raise ValueError(
      f"{out}/study.json evaluates splits {sorted(old_splits) or 'test only'}, these arguments "
      f"{sorted(new_splits) or 'test only'}: add --extend to add splits"
    )
  merged = plan.reconcile(out, {k: v for k, v in new_plan.items() if k != "eval_splits"}, extend)
  merged["eval_splits"] = [[n, o] for n, o in {**old_splits, **new_splits}.items()]
  return merged


if __name__ == "__main__":
  sys.exit(main())
