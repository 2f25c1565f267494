"""The command lines' shared convention: absl flags, a short `--help`, one-line flag errors.

Every command (the tools of `sphere_jax/cli/`, run as `python -m sphere_jax.cli.<tool>` or
`sphere-jax <tool>`; train.py, evaluate.py and predict.py at the top of a checkout; the benchmarks)
reads `--flag=value` (or `--flag value`) with absl; a tool that takes a config takes it as `--config
path[:arg]` (ml_collections' `config_flags`, which passes `arg` to `get_config(arg)`) with
`--config.a.b=value` overrides. A built-in config is named by its name alone, `--config
real275:loss=l2` (`sphere_jax/configs/real275.py`, shipped inside the package, so the tools run from
a wheel); a path is taken as a path. `--out` is the output folder (created if needed) of every tool
that writes files, and each tool's help says what goes under it; the one exception is `python -m
sphere_jax.cli.export`, whose `--out` names its single artefact file.

`--help` prints a one-line description, a usage line and one line per flag (absl's own `--help`
prints the whole module docstring, three lines per flag, and exits with status 1);
`--helpfull` is absl's, listing its own flags too. A bad flag value ends the program with one
line, `error: <absl's message> (see --help)`, and exit status 2.

A module tool hands `run` its flags (`define(flag_values, argv)`) and its work
(`body(flag_values) -> exit status`). From the shell (`argv=None`) the flags live in absl's
global FLAGS under `app.run`, so `--flagfile` and `-v` work as in train.py; from Python
(`main([...])`: the tests) a private FlagValues parses `argv`, so tools imported into one
process never collide over a flag name (absl refuses a name defined by two modules).
"""

import os
import sys
import textwrap
from collections.abc import Callable, Sequence

from absl import app, flags

# The built-in configs (`sphere_jax/configs/*.py`), selectable by name: `--config real275`.
CONFIGS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "configs")
# What a config flag's definition (config_flags parses its default and overrides there) and
# absl's parse raise for a bad command line; ValueError: a config file's get_config(arg) refused
# its arg (`:size=tinyy`), which otherwise escapes as a traceback.
_PARSE_ERRORS = (flags.Error, AttributeError, OSError, ValueError)


def builtin_configs() -> list[str]:
  """The names of the built-in configs: synthetic, real275, camera25, housecat6d."""
  return sorted(
    name[:-3] for name in os.listdir(CONFIGS_DIR) if name.endswith(".py") and name[0] != "_"
  )


def resolve_config_spec(spec: str) -> str:
  """`NAME[:ARG]` of a built-in config -> `<package>/configs/NAME.py[:ARG]`; anything else
  (a path, with or without `:ARG`) is returned as it is."""
  name, sep, arg = spec.partition(":")
  if os.sep in name or name.endswith(".py") or os.path.exists(name):
    return spec
  if name not in builtin_configs():
    return spec  # a missing file: the loader names it
  return os.path.join(CONFIGS_DIR, f"{name}.py") + sep + arg


def _refuse_json_config(name: str, spec: str) -> None:
  """A workdir's config.json handed to --config (it is JSON, not a config file's Python)."""
  path = spec.partition(":")[0]
  if path.endswith(".json"):
    folder = os.path.dirname(path) or "."
    raise ValueError(
      f"--{name} {spec}: a workdir's config.json is not a config file; continue its run with "
      f"--workdir {folder} --resume (its config.json is the base, --config.a.b=V changes a "
      "field), or pass a config file (.py) or a built-in name"
    )


def resolve_config_names(argv: list[str], names: Sequence[str] = ("config",)) -> list[str]:
  """argv with each `--NAME=SPEC` / `--NAME SPEC` config flag's built-in name resolved.

  Raises ValueError for a `.json` spec (a workdir's config.json is read with --workdir)."""
  out, i = list(argv), 0
  while i < len(out):
    for name in names:
      if out[i].startswith(f"--{name}="):
        _refuse_json_config(name, out[i].split("=", 1)[1])
        out[i] = f"--{name}=" + resolve_config_spec(out[i].split("=", 1)[1])
      elif out[i] == f"--{name}" and i + 1 < len(out):
        _refuse_json_config(name, out[i + 1])
        out[i + 1] = resolve_config_spec(out[i + 1])
        i += 1
    i += 1
  return out

class UsageError(ValueError):
  """A command line that asks for something impossible (`--resume` of a folder holding no run):
  the message alone, one line, no traceback hint (`logs.run_main` reads `one_line`)."""

  one_line = True


def program_name() -> str:
  """How this tool was started, to repeat in a message: 'python train.py', 'sphere-jax train'
  or 'python -m sphere_jax.cli.train'."""
  program = sys.argv[0] if sys.argv and sys.argv[0] else "train.py"
  if program.startswith("sphere-jax "):
    return program
  here = os.path.dirname(os.path.abspath(__file__))
  if os.path.dirname(os.path.abspath(program)) == os.path.join(here, "cli"):
    return f"python -m sphere_jax.cli.{os.path.splitext(os.path.basename(program))[0]}"
  return f"python {program}"


# absl's spellings of --help (absl/app.py HelpFlag, HelpshortFlag): answered before absl sees them.
HELP_FLAGS = ("--help", "-help", "--helpshort", "-helpshort", "-?", "--help=true", "--help=1")
_WIDTH = 100


def _flag_line(flag: flags.Flag) -> str:
  """`  --name=DEFAULT  help` for one flag (`--[no]name` for a boolean)."""
  # absl's own rendering of the default ("'1200'", "'a,b'"; a config flag's: its file's path).
  default = (flag.default_as_str or "").strip("'")
  if isinstance(flag, flags.BooleanFlag):
    name = f"--[no]{flag.name}" + ("" if not flag.default else " (default: on)")
  elif flag.default is None or default in ("", "[]"):
    name = f"--{flag.name}"
  else:
    if os.path.dirname(os.path.normpath(default)) == CONFIGS_DIR:  # a built-in config's name
      default = os.path.basename(default).removesuffix(".py")
    elif os.path.isabs(default) and os.path.exists(default):  # a config file: say it short
      default = os.path.relpath(os.path.normpath(default))
    name = f"--{flag.name}={default}"
  text = " ".join(flag.help.split())  # absl's enum help already starts with "<a|b>: "
  if flag.name == OVERRIDES_FLAG:  # filled from the --config.a.b=V arguments by `run`
    name, text = "--config.a.b=V", "override a field of the workdir's config.json"
  first = f"  {name}  "
  if len(first) > 34:
    first = first.rstrip() + "\n" + " " * 34
  else:
    first = first.ljust(34)
  lines = textwrap.wrap(text, _WIDTH - 34) or [""]
  return first + ("\n" + " " * 34).join(lines)


def help_text(usage: str, flag_list: Sequence[flags.Flag]) -> str:
  """The short help: `usage` (a description line and a usage line), then a line per flag."""
  lines = [usage.strip(), "", "flags (--helpfull: absl's own too):"]
  lines += [_flag_line(f) for f in flag_list]
  return "\n".join(lines)


def main_module_flags(flag_values: flags.FlagValues = flags.FLAGS) -> list[flags.Flag]:
  """The flags the running script defined (absl files `__main__`'s flags under sys.argv[0])."""
  return list(flag_values.flags_by_module_dict().get(sys.argv[0], []))


def wants_help(argv: Sequence[str]) -> bool:
  return any(a in HELP_FLAGS for a in argv[1:])


def parse_error(error: Exception) -> str:
  """The one-line message of a command line absl or config_flags refused."""
  if isinstance(error, AttributeError):  # config_flags: --config.a.b names no config field
    text = str(error).strip("'\"").replace("\\'", "'").replace("\\n", " ")
    return f"error: a --config override names no config field: {text} (see --help)"
  if isinstance(error, OSError):  # config_flags: the config file does not load
    reasons = [line.strip() for line in str(error).splitlines() if "Errno" in line]
    return f"error: config file: {reasons[-1] if reasons else error} (see --help)"
  text = str(error)
  if "Traceback (most recent call last)" in text:  # config_flags: get_config(arg) raised
    last = [line.strip() for line in text.splitlines() if line.strip()][-1]
    last = last.removesuffix("(see --help)").strip()
    name, sep, message = last.partition(": ")  # 'pkg.module.ConfigError: message'
    flag = text.split(":", 1)[0].removeprefix("flag ").strip()
    return f"error: {flag.split('=', 1)[0]}: {message if sep else last} (see --help)"
  return f"error: {error} (see --help)"


def flags_parser(
  usage: str, tool_flags: Sequence[flags.Flag] | None = None
) -> Callable[[list[str]], list[str]]:
  """An `app.run(main, flags_parser=...)` parser: the short help with exit status 0, one-line
  flag errors, no positional arguments. `tool_flags`: the flags `--help` lists (default: those
  the running script defined at import, as train.py and evaluate.py do)."""

  def parse(argv: list[str]) -> list[str]:
    if wants_help(argv):
      print(help_text(usage, main_module_flags() if tool_flags is None else tool_flags))
      sys.exit(0)
    try:
      rest = flags.FLAGS(argv)
    except _PARSE_ERRORS as e:
      print(parse_error(e), file=sys.stderr)
      sys.exit(2)
    if len(rest) > 1:  # before absl's UsageError, which prints the whole module docstring
      print(_positional_error(rest[1:]), file=sys.stderr)
      sys.exit(2)
    return rest

  return parse


def define_config_file(name: str, default: str | None, help_text: str, **kwargs):
  """`config_flags.DEFINE_config_file` for a script's module level (train.py): a default file
  is parsed with its `--config.a.b=V` overrides as it is defined, so a misspelt field ends the
  program here with the one-line error instead of a traceback."""
  from ml_collections import config_flags

  try:
    return config_flags.DEFINE_config_file(name, default, help_text, **kwargs)
  except _PARSE_ERRORS as e:
    print(parse_error(e), file=sys.stderr)
    sys.exit(2)


def define_config_flag(
  fv: flags.FlagValues,
  argv: list[str] | None,
  *,
  default: str | None = None,
  help_text: str = "config: a built-in name or a file, [:ARG] its variants; --config.a.b=V "
  "overrides a field",
  name: str = "config",
) -> None:
  """A tool's `--config` flag on `fv` (config_flags, locked: an override must name a field).

  `argv` is what `run` hands `define` (None: sys.argv): config_flags parses a default file and
  its overrides as the flag is defined.
  """
  from ml_collections import config_flags

  config_flags.DEFINE_config_file(
    name, default, help_text, flag_values=fv, sys_argv=argv, lock_config=True
  )


def _defined(flag_values: flags.FlagValues, define, argv) -> list[flags.Flag] | None:
  """The flags `define` added; None (the error printed) when a default config's overrides fail:
  a config flag's default file is parsed, overrides and all, as it is defined."""
  before = set(flag_values)
  try:
    define(flag_values, argv)
  except _PARSE_ERRORS as e:
    print(parse_error(e), file=sys.stderr)
    return None
  return [flag_values[n] for n in flag_values if n not in before and flag_values[n].name == n]


def _positional_error(rest: Sequence[str]) -> str:
  return f"error: unexpected arguments {list(rest)}: every input is a --flag=value (see --help)"


OVERRIDES_FLAG = "config_overrides"


def split_workdir_overrides(argv: Sequence[str]) -> tuple[list[str], list[str]]:
  """(argv without its `--config.a.b=V` / `--config.a.b V` overrides, those as 'a.b=V' texts).

  For the tools that read a workdir's config.json (no config file to lay overrides on); a
  `--config FILE` there is refused, naming the form that works.
  """
  rest, overrides, i = [], [], 0
  argv = list(argv)
  while i < len(argv):
    arg = argv[i]
    if arg == "--config" or arg.startswith("--config="):
      raise ValueError(
        f"{arg}: this command reads the workdir's config.json (the run's whole config); "
        "override one of its fields with --config.a.b=V"
      )
    if arg.startswith("--config."):
      key, sep, value = arg[len("--config.") :].partition("=")
      if not sep:
        if i + 1 >= len(argv):
          raise ValueError(f"{arg}: expected --config.a.b=V")
        value, i = argv[i + 1], i + 1
      overrides.append(f"{key}={value}")
    else:
      rest.append(arg)
    i += 1
  return rest, overrides


def _with_overrides_flag(define, workdir_overrides: bool):
  if not workdir_overrides:
    return define

  def define_both(fv: flags.FlagValues, argv) -> None:
    define(fv, argv)
    flags.DEFINE_multi_string(
      OVERRIDES_FLAG, [], "--config.a.b=V: override a field of the workdir's config.json",
      flag_values=fv,
    )  # fmt: skip

  return define_both


def run(
  usage: str,
  define: Callable[[flags.FlagValues, list[str] | None], None],
  body: Callable[[flags.FlagValues], int | None],
  argv: Sequence[str] | None = None,
  *,
  workdir_overrides: bool = False,
) -> int:
  """Parses the command line and runs `body`; returns its exit status (argv given) or exits.

  Args:
    usage: a one-line description, then a usage line (`--help` prints them as they are).
    define: defines the tool's flags on the FlagValues it is given; its second argument is
      the full argv to hand `config_flags.DEFINE_config_file(sys_argv=...)` (None: sys.argv).
    body: the tool's work, reading the parsed flags from the FlagValues it is given.
    argv: the arguments after the program name, from Python; None: this process's sys.argv.
    workdir_overrides: the tool reads a workdir's config.json: `--config.a.b=V` arguments
      are taken off the command line and handed to `body` as the 'a.b=V' texts of the
      `config_overrides` flag (`config.read_config(workdir, overrides=...)` applies them).
  """
  define = _with_overrides_flag(define, workdir_overrides)
  if argv is not None:
    args, overrides = list(argv), []
    try:  # a workdir tool refuses any --config (first: its message says what to do instead)
      if workdir_overrides and not wants_help(["python", *args]):
        args, overrides = split_workdir_overrides(args)
      args = resolve_config_names(args)
    except ValueError as e:
      print(parse_error(e), file=sys.stderr)
      return 2
    full = ["python", *args]
    flag_values = flags.FlagValues()
    tool_flags = _defined(flag_values, define, full)
    if tool_flags is None:
      return 2
    if wants_help(full):
      print(help_text(usage, tool_flags))
      return 0
    try:
      rest = flag_values(full)
    except _PARSE_ERRORS as e:
      print(parse_error(e), file=sys.stderr)
      return 2
    if len(rest) > 1:
      print(_positional_error(rest[1:]), file=sys.stderr)
      return 2
    if workdir_overrides:
      flag_values[OVERRIDES_FLAG].value = overrides
    return int(body(flag_values) or 0)

  from sphere_jax import logs  # its --traceback flag joins absl's global FLAGS

  overrides = []
  try:
    if workdir_overrides and not wants_help(sys.argv):
      sys.argv[1:], overrides = split_workdir_overrides(sys.argv[1:])
    sys.argv[1:] = resolve_config_names(sys.argv[1:])
  except ValueError as e:
    print(parse_error(e), file=sys.stderr)
    sys.exit(2)
  tool_flags = _defined(flags.FLAGS, define, None)
  if tool_flags is None:
    sys.exit(2)
  status = []

  def main(rest: list[str]) -> None:
    del rest  # the parser refused positional arguments
    if workdir_overrides:
      flags.FLAGS[OVERRIDES_FLAG].value = overrides
    logs.run_main(lambda: status.append(body(flags.FLAGS)))
    sys.exit(int(status[0] or 0) if status else 0)

  app.run(main, flags_parser=flags_parser(usage, tool_flags))
  return 0  # not reached: app.run exits
