"""PointNet++ alone, per grouping: train-mode forward + backward time, compile, XLA memory.

  python benchmarks/bench_grouping.py --config=configs/real275.py --batch=4    # ColorPointNet++
  python benchmarks/bench_grouping.py --config=configs/synthetic.py --batch=16 --net=tsnet

Builds the config's PointNet++ (`--net`: `pointnet2`, the rotation branch's ColorPointNet++
layer table with RGB in; `tsnet`, the t/s network's backbone with [xyz, rgb] in and relative
xyz) once per grouping of `--groupings` (ball query 'dense' | 'segment', kNN 'knn' |
'knn_dense'), compiles the gradient of a scalar of its train-mode output (BatchNorm on batch
statistics, as in training) and times the compiled programs in interleaved rounds (a, b, c,
a, b, c, ...), so each ratio to the first grouping is measured in the same minutes. The whole
train step (`benchmarks/bench.py --variants=old,knn,knn_dense`) adds the encoder, DINOv2 and
the heads around this, and with them the noise of a shared machine; this isolates the part the
grouping changes. Inputs: random clouds of the config's points shaped like the branch's input
(a ball of radius 0.5 in normalised units for ColorPointNet++, 0.1 m centred for the t/s net).
"""

import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from absl import flags  # noqa: E402
from flax import nnx  # noqa: E402

from benchmarks import old_new  # noqa: E402
from benchmarks.bench import compiled_figures  # noqa: E402
from sphere_jax import command_line  # noqa: E402
from sphere_jax.models import build  # noqa: E402
from sphere_jax.models.pointnet2 import GROUPINGS, PointNet2MSG  # noqa: E402

USAGE = """\
Times one PointNet++ (forward + backward, train mode) per grouping, interleaved, with XLA memory.
usage: python benchmarks/bench_grouping.py [--config=FILE] [--net=pointnet2|tsnet] [--batch=B]"""
NETS = ("pointnet2", "tsnet")
# (label, key, format)
FIGURES = (
  ("forward + backward (ms)", "ms", ".1f"),
  ("compile (s)", "compile_s", ".1f"),
  ("XLA temp memory (MiB)", "temp_mb", ".1f"),
  ("bytes accessed (GB)", "gbytes", ".3f"),
)


def network(config, net: str, grouping: str) -> tuple[PointNet2MSG, int, float]:
  """(the module in train mode, its input feature width, the cloud's radius)."""
  m = config.model.copy_and_resolve_references()
  section = m[net]
  section.grouping = grouping
  tables = build._pointnet_tables(section)
  if net == "pointnet2":
    model, width, radius = PointNet2MSG(3, use_xyz=False, **tables, rngs=nnx.Rngs(0)), 3, 0.5
  else:
    model, width, radius = PointNet2MSG(6, use_xyz=True, **tables, rngs=nnx.Rngs(0)), 6, 0.1
  model.train()
  return model, width, radius


def cloud(batch: int, n: int, width: int, radius: float):
  rng = np.random.default_rng(0)
  d = rng.normal(size=(batch, n, 3))
  xyz = radius * d / np.linalg.norm(d, axis=-1, keepdims=True) * rng.uniform(0, 1, (batch, n, 1))
  rgb = rng.uniform(0, 1, (batch, n, 3))
  feats = np.concatenate([xyz, rgb], -1) if width == 6 else rgb
  return jnp.asarray(xyz, jnp.float32), jnp.asarray(feats, jnp.float32)


def compiled_gradient(model: PointNet2MSG, xyz, feats):
  """The compiled gradient of sum(sin(features)) w.r.t. the parameters, and its figures."""
  graphdef, params, rest = nnx.split(model, nnx.Param, ...)

  def loss(params, rest):
    return jnp.sum(jnp.sin(nnx.merge(graphdef, params, rest, copy=True)(xyz, feats)))

  start = time.perf_counter()
  compiled = jax.jit(jax.grad(loss)).lower(params, rest).compile()
  figures = {"compile_s": time.perf_counter() - start, **compiled_figures(compiled)}
  figures["gbytes"] = figures["bytes_accessed"] / 1e9
  return (lambda: jax.block_until_ready(compiled(params, rest))), figures


def bench(fv: flags.FlagValues) -> int:
  if fv.net not in NETS:
    print(f"error: --net={fv.net}: choose one of {', '.join(NETS)} (see --help)", file=sys.stderr)
    return 2
  if bad := set(fv.groupings) - set(GROUPINGS):
    print(f"error: --groupings: unknown {sorted(bad)}; choose from {GROUPINGS}", file=sys.stderr)
    return 2
  config = fv.config
  batch = fv.batch or config.train.batch_size
  load = os.getloadavg()
  runs, figures = {}, {}
  for grouping in fv.groupings:
    model, width, radius = network(config, fv.net, grouping)
    runs[grouping], figures[grouping] = compiled_gradient(
      model, *cloud(batch, config.data.num_points, width, radius)
    )
  seconds = old_new.interleaved(runs, fv.rounds)
  for grouping, sec in seconds.items():
    figures[grouping]["ms"] = 1e3 * sec
  names = list(fv.groupings)
  first = names[0]
  head = [f"{fv.net}, batch {batch}, N = {config.data.num_points}", *names]
  head += [f"{n} / {first}" for n in names[1:]]
  lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
  for label, key, fmt in FIGURES:
    cells = [format(figures[n][key], fmt) for n in names]
    cells += [f"{figures[n][key] / figures[first][key]:.2f}x" for n in names[1:]]
    lines.append("| " + " | ".join([label, *cells]) + " |")
  lines.append(f"\nload average (1, 5, 15 min) before {load}, after {os.getloadavg()}")
  print("\n".join(lines))
  return 0


def define_flags(fv: flags.FlagValues, argv: list[str] | None = None) -> None:
  from ml_collections import config_flags

  config_flags.DEFINE_config_file(
    "config", "configs/real275.py", "config file; --config.a.b=V overrides a field",
    flag_values=fv, sys_argv=argv,
  )  # fmt: skip
  flags.DEFINE_string("net", "pointnet2", "pointnet2 (ColorPointNet++) | tsnet", flag_values=fv)
  flags.DEFINE_integer("batch", None, "batch (default: config.train.batch_size)", 1, flag_values=fv)
  flags.DEFINE_integer("rounds", 10, "timed interleaved rounds", 1, flag_values=fv)
  flags.DEFINE_list(
    "groupings", "dense,knn,knn_dense", "the first is the reference", flag_values=fv
  )


def main(argv: list[str] | None = None) -> int:
  return command_line.run(USAGE, define_flags, bench, argv)


if __name__ == "__main__":
  main()
