"""A study's plan: which variants x seeds run, under which workdir names, from which base.

A variant is a tuple of config overrides (`key=value`, key a full config path such as
`loss.name`, or one of the short ALIASES). `--vary` flags combine into a grid (every
combination) or, one at a time, into rows that each change one switch from the base (plus the
base row itself). Every (variant, seed) is one run; its workdir is `<out>/<variant>/seed<k>`.

The plan is written to `<out>/study.json`. A re-invocation must produce the same plan (the same
base file, bytes included, the same fixed overrides, and runs that are all in the stored plan:
it then resumes the whole stored plan); with `extend` it may add runs, but never change the
base or the fixed overrides, so every run of a table stays comparable with every other.
"""

import hashlib
import itertools
import json
import os
import re
from typing import NamedTuple

import ml_collections

from sphere_jax import config as config_lib
from sphere_jax.config import overrides as overrides_lib
from sphere_jax.io import atomic_write

# The paper's switches by short name (the config variants' table, one place for both), plus
# a few budget knobs.
ALIASES = {
  **{name: switch.field for name, switch in config_lib.variants.SWITCHES.items()},
  "nside": "model.nside",
  "width": "model.width",
  "steps": "train.num_steps",
  "lr": "train.learning_rate",
  "batch": "train.batch_size",
}
# Set by the study itself, never by an override.
RESERVED = ("seed", "workdir")
PLAN_FORMAT = 1
_NAME_CHARS = re.compile(r"[^A-Za-z0-9._,=-]")


class Override(NamedTuple):
  key: str  # full config path, e.g. "loss.name"
  value: str  # the command-line text, passed as --config.<key>=<value>

  def flag(self) -> str:
    return f"--config.{self.key}={self.value}"


class RunSpec(NamedTuple):
  variant: str  # "base" or "loss.name=l2+model.grid=healpix"
  overrides: tuple[Override, ...]
  seed: int

  @property
  def name(self) -> str:
    """Workdir path relative to the study folder."""
    return f"{self.variant}/seed{self.seed}"

  def to_json(self) -> dict:
    return {
      "name": self.name,
      "variant": self.variant,
      "overrides": [list(o) for o in self.overrides],
      "seed": self.seed,
    }

  @classmethod
  def from_json(cls, d: dict) -> "RunSpec":
    return cls(d["variant"], tuple(Override(k, v) for k, v in d["overrides"]), int(d["seed"]))


def split_values(text: str) -> list[str]:
  """Splits 'a,b,(1,2)' on the commas outside brackets: ['a', 'b', '(1,2)']."""
  values, depth, current = [], 0, ""
  for ch in text:
    if ch in "([{":
      depth += 1
    elif ch in ")]}":
      depth -= 1
    if ch == "," and depth == 0:
      values.append(current)
      current = ""
    else:
      current += ch
  values.append(current)
  values = [v.strip() for v in values]
  if depth != 0 or any(not v for v in values):
    raise ValueError(f"cannot split {text!r} into values (empty value or unbalanced bracket)")
  return values


def resolve_key(key: str, config: ml_collections.ConfigDict, what: str) -> str:
  """Full config path of `key` (an alias or a path); ValueError naming `what` if unknown."""
  key = ALIASES.get(key.strip(), key.strip())
  if key in RESERVED:
    raise ValueError(f"{what}: {key!r} is set by the study itself (use --seeds for seeds)")
  try:
    return overrides_lib.resolve_field(key, config, what)
  except ValueError as e:
    raise ValueError(f"{e} (aliases: {', '.join(sorted(ALIASES))})") from None


field_value = overrides_lib.field_value
coerce = overrides_lib.coerce


def check_value(key: str, value: str, config: ml_collections.ConfigDict, what: str) -> None:
  """Type-checks a value; loss names are checked against the loss registry."""
  coerce(value, field_value(config, key), what)
  if key == "loss.name":
    from sphere_jax import losses  # a fork's loss is registered on import of sphere_jax.losses

    if value not in losses.names():
      raise ValueError(f"{what}: unknown loss {value!r}; registered: {', '.join(losses.names())}")


def parse_assignment(text: str, config, what: str) -> tuple[str, str]:
  if "=" not in text:
    raise ValueError(f"{what}: expected KEY=VALUE, got {text!r}")
  key, value = text.split("=", 1)
  return resolve_key(key, config, what), value.strip()


def variant_name(overrides: tuple[Override, ...]) -> str:
  if not overrides:
    return "base"
  return "+".join(f"{o.key}={_NAME_CHARS.sub('_', o.value)}" for o in overrides)


def build_runs(config, vary: list[str], seeds: list[int], one_at_a_time: bool) -> list[RunSpec]:
  """Every (variant, seed) of the study, in plan order (variants outer, seeds inner)."""
  axes = []
  for text in vary:
    key, values = parse_assignment(text, config, f"--vary {text}")
    values = split_values(values)
    for v in values:
      check_value(key, v, config, f"--vary {text}")
    if key in [k for k, _ in axes]:
      raise ValueError(f"--vary {text}: {key} is varied twice")
    if len(set(values)) != len(values):
      raise ValueError(f"--vary {text}: repeated value")
    axes.append((key, values))
  if one_at_a_time:
    variants = [()]
    for key, values in axes:
      base_value = field_value(config, key)
      for v in values:
        if coerce(v, base_value, key) != base_value:  # equal to the base: that is the base row
          variants.append((Override(key, v),))
  else:
    variants = [
      tuple(Override(k, v) for k, v in zip([k for k, _ in axes], combo))
      for combo in itertools.product(*[vals for _, vals in axes])
    ]
  names = [variant_name(v) for v in variants]
  if len(set(names)) != len(names):
    raise ValueError(f"variants with the same workdir name: {names}")
  return [RunSpec(name, v, s) for name, v in zip(names, variants) for s in seeds]


def apply_overrides(config, overrides) -> ml_collections.ConfigDict:
  """A copy of `config` with the overrides applied (the parent's view of a run's config)."""
  return overrides_lib.apply(config, [(key, value) for key, value in overrides])


def make_plan(base: str, sets: list[str], vary: list[str], seeds: list[int], one_at_a_time: bool):
  """(plan dict, resolved base config with the fixed overrides) for these arguments.

  `base` is a `--config` spec, `path[:arg]`; `sets` are its `--config.KEY=VALUE` overrides as
  KEY=VALUE texts.
  """
  path, arg = config_lib.split_spec(base)
  if not os.path.isfile(path):
    raise FileNotFoundError(f"--config {base}: no such config file")
  if not seeds or any(s < 0 for s in seeds):
    raise ValueError(f"--seeds must name at least one seed >= 0, got {seeds}")
  config = config_lib.load_config_file(base)
  fixed = []
  for text in sets:
    key, value = parse_assignment(text, config, f"--config.{text}")
    check_value(key, value, config, f"--config.{text}")
    fixed.append(Override(key, value))
  config = apply_overrides(config, fixed)
  runs = build_runs(config, vary, seeds, one_at_a_time)
  with open(path, "rb") as f:
    digest = hashlib.sha256(f.read()).hexdigest()
  plan = {
    "format": PLAN_FORMAT,
    "base": os.path.abspath(path) + ("" if arg is None else f":{arg}"),
    "base_sha256": digest,
    "sets": [list(o) for o in fixed],
    "runs": [r.to_json() for r in runs],
  }
  return plan, config


def reconcile(out: str, plan: dict, extend: bool) -> dict:
  """The plan to run: `plan` itself for a new study, the stored one merged with it otherwise.

  Raises ValueError when the stored plan differs (and `extend` is off), or when even `extend`
  cannot merge them (another base file or other fixed overrides).
  """
  path = os.path.join(out, "study.json")
  if not os.path.exists(path):
    return plan
  with open(path) as f:
    stored = json.load(f)
  if stored.get("format") != PLAN_FORMAT:
    raise ValueError(f"{path}: plan format {stored.get('format')}, expected {PLAN_FORMAT}")
  for field in ("base", "base_sha256", "sets"):
    if stored[field] != plan[field]:
      raise ValueError(
        f"{path} was planned with another {field} ({stored[field]!r}, now {plan[field]!r}): "
        "its runs would not be comparable with new ones; use another --out"
      )
  if stored["runs"] == plan["runs"] or all(r in stored["runs"] for r in plan["runs"]):
    return stored  # the same runs, or some of them (e.g. the first command after an --extend)
  if not extend:
    raise ValueError(
      f"{path} holds another plan ({len(stored['runs'])} runs; these arguments make "
      f"{len(plan['runs'])}): re-invoke with the same arguments to resume, add --extend to "
      "add these runs to it, or use another --out"
    )
  merged = dict(stored)
  merged["runs"] = list(stored["runs"])
  known = {r["name"]: r for r in stored["runs"]}
  for run in plan["runs"]:
    if run["name"] in known and known[run["name"]] != run:
      raise ValueError(f"{path}: run {run['name']} is planned with other overrides")
    if run["name"] not in known:
      merged["runs"].append(run)
  return merged


def write_plan(out: str, plan: dict) -> str:
  return atomic_write.write_json(os.path.join(out, "study.json"), plan)


def runs_of(plan: dict) -> list[RunSpec]:
  return [RunSpec.from_json(r) for r in plan["runs"]]
