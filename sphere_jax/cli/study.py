"""Ablation studies: `python -m sphere_jax.cli.study` (`sphere-jax study`).

The plan, the runs and the tables: the package sphere_jax/study/ (its docstring lists the
flags' meaning); docs/ablations.md shows the study of the paper's ablations.
"""

import os
import re
import sys

from absl import flags
from ml_collections import config_flags

from sphere_jax import command_line, logs
from sphere_jax.io import workdir_lock
from sphere_jax.study import execute, plan

USAGE = """\
Trains and evaluates every variant x seed under --out; tables mean and spread over seeds.
usage: python -m sphere_jax.cli.study --config=NAME|FILE[:ARG] --out=DIR --vary=KEY=V1,V2
       [--seeds=N] [--one_at_a_time] [--extend]"""
_SPLIT_NAME = re.compile(r"^[A-Za-z0-9_-]+$")


def _seeds(text: str) -> list[int]:
  """'3' -> seeds 1, 2, 3 (the configs' default seed is 1); '1,5,7' -> those seeds; '2,' -> the
  single seed 2 (a list of one)."""
  try:
    if "," in text:
      seeds = [int(s) for s in text.split(",") if s.strip()]
    else:
      seeds = list(range(1, int(text) + 1))
  except ValueError:
    raise ValueError(f"--seeds={text}: a count N or a list 1,5,7 (one seed: 2,)") from None
  if not seeds or len(set(seeds)) != len(seeds):
    raise ValueError(f"--seeds={text}: expected at least one seed, none twice")
  return seeds


def parse_splits(texts: list[str], config) -> list[execute.EvalSplit]:
  """--eval_split NAME:KEY=VALUE[;KEY=VALUE...] -> EvalSplits (the config's own one first)."""
  splits = [execute.DEFAULT_SPLIT]
  for text in texts:
    name, sep, rest = text.partition(":")
    if not sep or not _SPLIT_NAME.match(name) or name == "test":
      raise ValueError(f"--eval_split {text!r}: expected NAME:KEY=VALUE[;KEY=VALUE] (NAME != test)")
    overrides = []
    for item in rest.split(";"):
      key, value = plan.parse_assignment(item, config, f"--eval_split {text}")
      plan.check_value(key, value, config, f"--eval_split {text}")
      overrides.append(plan.Override(key, value))
    if name in [s.name for s in splits]:
      raise ValueError(f"--eval_split {text!r}: split {name} named twice")
    splits.append(execute.EvalSplit(name, f"eval_{name}", tuple(overrides)))
  return splits


def _splits_json(splits) -> list:
  return [[s.name, [list(o) for o in s.overrides]] for s in splits[1:]]


def _splits_from_json(items) -> list[execute.EvalSplit]:
  extra = [
    execute.EvalSplit(n, f"eval_{n}", tuple(plan.Override(k, v) for k, v in o)) for n, o in items
  ]
  return [execute.DEFAULT_SPLIT, *extra]


def define_flags(fv: flags.FlagValues, argv: list[str] | None = None) -> None:
  command_line.define_config_flag(
    fv, argv, help_text="base config: a built-in name or a file (required); --config.a.b=V: "
    "an override of every run",
  )  # fmt: skip
  flags.DEFINE_string("out", None, "study folder: study.json, runs, tables (required)",
                      flag_values=fv)  # fmt: skip
  flags.DEFINE_multi_string("vary", [], "KEY=V1,V2 (KEY: a config path or alias)",
                            flag_values=fv)  # fmt: skip
  flags.DEFINE_bool("one_at_a_time", False, "rows change one switch each, not a grid",
                    flag_values=fv)  # fmt: skip
  flags.DEFINE_string("seeds", "1", "N (seeds 1..N) or a list 1,5,7 (one seed: 2,)", flag_values=fv)
  flags.DEFINE_multi_string(
    "eval_split", [], "NAME:KEY=V[;KEY=V]: one more test set for every run", flag_values=fv
  )
  flags.DEFINE_bool("extend", False, "add these runs to the stored plan", flag_values=fv)
  flags.DEFINE_bool("table_only", False, "only (re)write the tables", flag_values=fv)
  flags.DEFINE_bool("dry_run", False, "print the runs and stop", flag_values=fv)
  flags.mark_flags_as_required(["config", "out"], flag_values=fv)


def override_texts(config_flag) -> list[str]:
  """The `--config.KEY=VALUE` overrides as KEY=VALUE texts, as train.py is to be given them."""
  texts = []
  for key, value in config_flags.get_override_values(config_flag).items():
    text = repr(tuple(value)) if isinstance(value, (tuple, list)) else str(value)
    texts.append(f"{key}={text}")
  return texts


def run_study(fv: flags.FlagValues) -> int:
  try:
    base = fv["config"].config_filename
    new_plan, config = plan.make_plan(
      base, override_texts(fv["config"]), fv.vary, _seeds(fv.seeds), fv.one_at_a_time
    )
    splits = parse_splits(fv.eval_split, config)
    new_plan["eval_splits"] = _splits_json(splits)
    study = _reconcile(fv.out, new_plan, fv.extend)
  except (ValueError, FileNotFoundError) as e:
    print(f"study: {e}", file=sys.stderr)
    return 2
  runs = plan.runs_of(study)
  splits = _splits_from_json(study["eval_splits"])
  if fv.dry_run:
    for run in runs:
      print(run.name, " ".join(o.flag() for o in run.overrides))
    return 0

  try:  # held until exit; the runs inherit it (a run orphaned by a kill of the study holds it)
    lock = workdir_lock.acquire(fv.out, "study.lock", what="study")
  except workdir_lock.WorkdirInUse as e:
    print(f"study: {e}", file=sys.stderr)
    return 2
  with lock:
    return _run_plan(fv, study, runs, splits, lock)


def _run_plan(fv, study, runs, splits, lock) -> int:
  from sphere_jax.study import table  # matplotlib: not imported for --help

  plan.write_plan(fv.out, study)
  failed = []
  if not fv.table_only:
    sets = tuple(plan.Override(k, v) for k, v in study["sets"])
    for i, run in enumerate(runs):
      print(f"[{i + 1}/{len(runs)}] {run.name} ...", flush=True)
      note = lambda run=run: (  # noqa: E731
        f"during run {run.name}; finished runs are kept: run the same command again to continue"
      )
      with logs.interrupt_note(note):
        result = execute.run_one(fv.out, study["base"], sets, run, tuple(splits), lock.fileno())
      print(f"[{i + 1}/{len(runs)}] {run.name}: {result.status} ({result.message})", flush=True)
      if result.status == "failed":
        failed.append(run.name)
      elif result.status == "ran":
        table.write_tables(fv.out, study, splits)  # a partial table after every new run
  table.write_tables(fv.out, study, splits)
  print(open(os.path.join(fv.out, "table.md")).read())
  if failed:
    print(f"study: {len(failed)} run(s) failed: {', '.join(failed)}", file=sys.stderr)
    return 1
  return 0


def main(argv: list[str] | None = None) -> int:
  """The shell's command line (argv None: exits with the status) or these flags from Python."""
  return command_line.run(USAGE, define_flags, run_study, argv)


def _reconcile(out: str, new_plan: dict, extend: bool) -> dict:
  """plan.reconcile, with the eval splits merged like runs (same name, same overrides)."""
  stored = execute.read_json_or_none(os.path.join(out, "study.json"))
  if stored is None:
    return plan.reconcile(out, new_plan, extend)
  old_splits = {n: o for n, o in stored.get("eval_splits", [])}
  new_splits = {n: o for n, o in new_plan["eval_splits"]}
  for name in old_splits.keys() & new_splits.keys():
    if old_splits[name] != new_splits[name]:
      raise ValueError(f"--eval_split {name}: the stored plan evaluates it with other overrides")
  if not new_splits.keys() <= old_splits.keys() and not extend:
    raise ValueError(
      f"{out}/study.json evaluates splits {sorted(old_splits) or 'test only'}, these arguments "
      f"{sorted(new_splits) or 'test only'}: add --extend to add splits"
    )
  merged = plan.reconcile(out, {k: v for k, v in new_plan.items() if k != "eval_splits"}, extend)
  merged["eval_splits"] = [[n, o] for n, o in {**old_splits, **new_splits}.items()]
  return merged


if __name__ == "__main__":
  main()
