"""sphere_jax.command_line: the help every tool prints, its flag errors, config overrides."""

import os

from absl import flags
from ml_collections import config_flags

from sphere_jax import command_line

USAGE = "Does a thing.\nusage: tool --out=DIR"
CONFIG = os.path.join(os.path.dirname(__file__), "..", "configs", "synthetic.py")


def _define(fv, argv=None):
  config_flags.DEFINE_config_file("config", CONFIG, "a config", flag_values=fv, sys_argv=argv)
  flags.DEFINE_string("out", None, "where it goes", flag_values=fv)
  flags.DEFINE_integer("count", 3, "how many", 1, flag_values=fv)
  flags.DEFINE_bool("fast", False, "hurry", flag_values=fv)
  flags.DEFINE_list("names", ["a", "b"], "which", flag_values=fv)
  flags.DEFINE_enum("mode", "x", ["x", "y"], "how", flag_values=fv)


def _seen(store):
  def body(fv):
    store.update(
      count=fv.count, fast=fv.fast, names=fv.names, steps=fv.config.train.num_steps, out=fv.out
    )
    return 7

  return body


def test_help_is_one_line_per_flag_with_its_default(capsys):
  assert command_line.run(USAGE, _define, _seen({}), ["--out=o", "--help"]) == 0
  lines = capsys.readouterr().out.splitlines()
  assert lines[:3] == ["Does a thing.", "usage: tool --out=DIR", ""]
  rows = {line.split()[0]: line for line in lines[4:]}
  assert list(rows) == [
    "--config=configs/synthetic.py", "--out", "--count=3", "--[no]fast", "--names=a,b", "--mode=x"
  ]  # fmt: skip
  assert rows["--count=3"].split(None, 1)[1] == "how many"
  assert rows["--mode=x"].split(None, 1)[1] == "<x|y>: how"  # absl's enum prefix, kept
  assert all(len(line) <= 100 for line in lines)


def test_flags_and_config_overrides_reach_the_body_and_the_tool_returns_its_status():
  seen = {}
  argv = ["--count", "5", "--fast", "--names=p,q", "--config.train.num_steps=9", "--out=o"]
  assert command_line.run(USAGE, _define, _seen(seen), argv) == 7
  assert seen == dict(count=5, fast=True, names=["p", "q"], steps=9, out="o")
  # A second run in the same process: its own flags, no DuplicateFlagError, no state carried.
  seen.clear()
  assert command_line.run(USAGE, _define, _seen(seen), []) == 7
  assert seen["count"] == 3 and seen["steps"] != 9 and seen["out"] is None


def test_bad_inputs_are_one_line_errors_with_status_2(capsys, tmp_path):
  cases = {
    ("--count=0",): "error: flag --count=0: 0 is not a positive integer",
    ("--mode=z",): "error: flag --mode=z: value should be one of <x|y>",
    ("--cuont=2",): "error: Unknown command line flag 'cuont'. Did you mean: count ?",
    ("extra",): "error: unexpected arguments ['extra']: every input is a --flag=value",
    ("--config.train.num_stepz=1",): "error: a --config override names no config field: "
    '\'num_stepz\' Did you mean "num_steps" instead of "num_stepz"?',
    ("--config", str(tmp_path / "no.py"), "--config.seed=2"): "error: config file: [Errno 2] "
    f"No such file or directory: '{tmp_path / 'no.py'}'",
    # A workdir's config.json is JSON, not a config file: what to do instead, no traceback.
    ("--config=workdirs/w/config.json",): "error: --config workdirs/w/config.json: a workdir's "
    "config.json is not a config file; continue its run with --workdir workdirs/w --resume (its "
    "config.json is the base, --config.a.b=V changes a field), or pass a config file (.py) or a "
    "built-in name",
  }
  for argv, want in cases.items():
    assert command_line.run(USAGE, _define, _seen({}), list(argv)) == 2, argv
    captured = capsys.readouterr()
    assert captured.err.splitlines() == [f"{want} (see --help)"], argv
    assert captured.out == ""


def test_program_name_repeats_how_the_tool_was_started(monkeypatch):
  cli_train = os.path.join(os.path.dirname(command_line.__file__), "cli", "train.py")
  for argv0, want in (
    ("train.py", "python train.py"),
    (cli_train, "python -m sphere_jax.cli.train"),
    ("sphere-jax train", "sphere-jax train"),
  ):
    monkeypatch.setattr("sys.argv", [argv0])
    assert command_line.program_name() == want
