"""`python -m sphere_jax.cli.invariance`: the whole model's SO(3) equivariance, measured.

  python -m sphere_jax.cli.invariance --workdir workdirs/synthetic --out reports/invariance
  python -m sphere_jax.cli.invariance --config configs/synthetic.py --config.model.nside=8 \
      --out reports/random-nside8                      # random weights

Two modes (`--mode split|render|both`). 'split': every test instance of the config's test
split, its normalised cloud turned by `--rotations` Haar rotations and by each symmetry of the
grid (image kept): R(g P) against g R(P), each point feature's and the anchor features'
relative errors (`sphere_jax/eval/equivariance.py`). 'render': `--render_objects` synthetic
objects rendered again under `--render_turns` rotated poses (`--render_mode yaw|haar`), the
predicted change against the known one (`sphere_jax/eval/equivariance_render.py`). Writes
`invariance.json` (records and summary) and `invariance.png` under --out, and prints the
summary. The figures are docs/invariance.md's.
"""

import os
import sys
import time

from absl import flags
from ml_collections import config_flags

from sphere_jax import command_line
from sphere_jax.progress import format_number

USAGE = """\
Measures R(g P) against g R(P) for a trained workdir or a config's random weights.
usage: python -m sphere_jax.cli.invariance (--workdir=W | --config=FILE[:ARG]) --out=DIR
       [--mode=split|render|both] [--rotations=8] [--max_images=N] [--render_objects=12]"""


def define_flags(fv: flags.FlagValues, argv: list[str] | None = None) -> None:
  flags.DEFINE_string(
    "workdir", None, "a trained workdir (its config.json and weights)", flag_values=fv
  )
  config_flags.DEFINE_config_file(
    "config",
    None,
    "or a config file: its model with random weights; --config.a.b=V overrides",
    flag_values=fv,
    sys_argv=argv,
  )
  flags.DEFINE_integer(
    "step", None, "the workdir's checkpoint step (default: the newest)", flag_values=fv
  )
  flags.DEFINE_string(
    "out", None, "output folder: invariance.json, invariance.png (required)", flag_values=fv
  )
  flags.DEFINE_enum(
    "mode", "both", ["split", "render", "both"], "which measurements", flag_values=fv
  )
  flags.DEFINE_integer("rotations", 8, "Haar rotations per batch of test instances", flag_values=fv)
  flags.DEFINE_integer("max_images", None, "only the first N test images", flag_values=fv)
  flags.DEFINE_integer(
    "render_objects", 12, "objects rendered (categories in turn)", flag_values=fv
  )
  flags.DEFINE_integer("render_turns", 4, "rotated renders per object", flag_values=fv)
  flags.DEFINE_enum(
    "render_mode",
    "yaw",
    ["yaw", "haar"],
    "render turns: about the table's normal, or Haar",
    flag_values=fv,
  )
  flags.DEFINE_bool(
    "zero_position_embedding", False, "a control: the position embedding set to 0", flag_values=fv
  )
  flags.DEFINE_integer("seed", 0, "rotations' and random weights' seed", flag_values=fv)
  flags.mark_flags_as_required(["out"], flag_values=fv)


def _predictor(fv: flags.FlagValues):
  """The workdir's trained Predictor, or the config's model with random weights."""
  from sphere_jax.config import validate
  from sphere_jax.inference import Predictor

  if fv.workdir:
    return Predictor.from_checkpoint(fv.workdir, step=fv.step), f"workdir {fv.workdir}"
  from flax import nnx

  from sphere_jax.models import build, functional

  config = fv.config
  validate(config)
  rngs = nnx.Rngs(params=fv.seed, dropout=fv.seed + 1)
  model = build.pose_model(config.model, rngs=rngs, pretrained=False)
  model_def, params, frozen, batch_stats = functional.split_model(model)
  name = fv["config"].config_filename
  return Predictor(config, model_def, params, frozen, batch_stats), f"random weights, {name}"


def _line(name: str, stats: dict) -> str:
  parts = [f"{k} {format_number(v)}" for k, v in stats.items() if k != "count"]
  return f"  {name}: n {stats.get('count', 0)}, " + ", ".join(parts)


def run_measurement(fv: flags.FlagValues) -> int:
  if bool(fv.workdir) == (fv.config is not None):
    print("error: give exactly one of --workdir and --config (see --help)", file=sys.stderr)
    return 2
  from sphere_jax.config import read_config
  from sphere_jax.data import datasets
  from sphere_jax.eval import equivariance, equivariance_render, equivariance_report

  root = (read_config(fv.workdir) if fv.workdir else fv.config).data.root
  if fv.mode in ("split", "both") and not os.path.isdir(root):  # before building any model
    print(
      f"error: config.data.root={root!r} does not exist (the synthetic test split: "
      f"python -m sphere_jax.cli.synthetic --out {root} --train 0 --test 100)",
      file=sys.stderr,
    )
    return 2
  predictor, source_name = _predictor(fv)
  if fv.zero_position_embedding:
    predictor = equivariance.without_position_embedding(predictor)
    source_name += ", position embedding zeroed"
  config = predictor.config
  names = list(predictor.class_names)
  result = {"title": f"equivariance: {source_name}", "class_names": names, "source": source_name}
  split = render = instances = None
  start = time.perf_counter()
  if fv.mode in ("split", "both"):
    source = datasets.test_source(config)
    samples, instances = equivariance.test_samples(
      config, source, max_images=fv.max_images, seed=predictor.seed
    )
    if not samples:
      print("error: the test split holds no instance with enough depth pixels", file=sys.stderr)
      return 2
    split = equivariance.measure(
      predictor, samples, instances, num_rotations=fv.rotations, seed=fv.seed
    )
    split["instance_category"] = [i.category for i in instances]
    split["instance_image"] = [i.image for i in instances]
    result["split"] = split
  if fv.mode in ("render", "both"):
    render = equivariance_render.measure_renders(
      predictor,
      num_objects=fv.render_objects,
      rotations_per_object=fv.render_turns,
      mode=fv.render_mode,
      seed=fv.seed,
    )
    result["render"] = render
  result["summary"] = equivariance_report.summarise(split, instances, render, names)
  result["seconds"] = time.perf_counter() - start
  files = equivariance_report.write(fv.out, result)
  for set_name, per_category in result["summary"].items():
    if set_name == "grid" or not isinstance(per_category, dict):
      continue
    print(f"{set_name}:")
    for key, stats in per_category.get("all", {}).items():
      print(_line(key, stats))
  print("wrote " + ", ".join(files))
  return 0


def main(argv: list[str] | None = None) -> int:
  """`python -m sphere_jax.cli.invariance` (argv None) or the same flags from Python."""
  return command_line.run(USAGE, define_flags, run_measurement, argv)


if __name__ == "__main__":
  main()
