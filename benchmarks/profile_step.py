"""Where a train step's time goes: XLA's executed ops, grouped by model module, forward/backward.

  python benchmarks/profile_step.py --config=configs/synthetic.py --batch=16
  python benchmarks/profile_step.py --config=configs/real275.py --batch=4 --top=40

Runs the jitted train step under `jax.profiler` and reads the trace back
(`jax.profiler.ProfileData`): every executed XLA op (on CPU, a thunk: a fusion, a GEMM, a
loop) with its duration, summed over both of XLA's worker threads and averaged over the timed
steps. Each op is mapped to the model module that emitted it through its HLO `op_name`: the
modules below are wrapped in `jax.named_scope` for the run (a `TSNet.__call__ >
SetAbstractionMSG.__call__` prefix), and ops under `transpose(...)` are the backward pass.
The table names the three costliest ops of each group with their output shapes, which is what
an optimisation needs to know (a vmapped row gather inside FPS's loop, found this way, cost
39 ms of a 0.5 s step; planar coordinates made it 2.6 ms).

Times are wall times of ops on a shared machine: on a loaded one they include preemption, so
compare groups within one run rather than runs with each other.
"""

import collections
import contextlib
import functools
import glob
import os
import re
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from absl import flags  # noqa: E402

from benchmarks.bench import fake_batch  # noqa: E402
from sphere_jax import command_line  # noqa: E402

USAGE = """\
Per-module profile of the jitted train step (forward and backward), from a jax.profiler trace.
usage: python benchmarks/profile_step.py [--config=FILE[:ARG]] [--batch=B] [--steps=S] [--top=K]"""

def scoped_methods() -> tuple:
  """(class, method): the scopes ops are grouped by (imported here: --help imports no JAX)."""
  from sphere_jax.models import encoder, pointnet2, spherepose, tsnet

  return (
    (spherepose.SpherePose, "__call__"),
    (spherepose.SpherePose, "point_features"),
    (encoder.EncoderLayer, "__call__"),
    (pointnet2.SetAbstractionMSG, "__call__"),
    (pointnet2.FeaturePropagation, "__call__"),
    (tsnet.Head, "__call__"),
    (tsnet.TSNet, "__call__"),
  )


@contextlib.contextmanager
def named_scopes():
  """Wraps each scoped method in `jax.named_scope('Class.method')` while the step is traced."""
  import jax

  saved = []
  for cls, name in scoped_methods():
    original = getattr(cls, name)

    @functools.wraps(original)
    def scoped(self, *args, _f=original, _label=f"{cls.__name__}.{name}", **kwargs):
      with jax.named_scope(_label):
        return _f(self, *args, **kwargs)

    saved.append((cls, name, original))
    setattr(cls, name, scoped)
  try:
    yield
  finally:
    for cls, name, original in saved:
      setattr(cls, name, original)


def scope_of(op_name: str) -> str:
  """'Outer.call > Inner.call fwd|bwd' of an HLO op_name; '(outside the scoped modules) ..'."""
  labels = re.findall(r"([A-Z]\w*\.\w+)", op_name)
  direction = "bwd" if "transpose(" in op_name else "fwd"
  if not labels:
    return f"(outside the scoped modules) {direction}"
  return " > ".join(dict.fromkeys(labels)) + " " + direction


def op_table(hlo_text: str) -> dict[str, tuple[str, str]]:
  """Instruction name -> (op_name, output shape) from a compiled module's text."""
  out = {}
  for m in re.finditer(
    r"^\s*(?:ROOT )?%?([\w.\-]+) = (\S+) [^\n]*?op_name=\"([^\"]*)\"", hlo_text, re.M
  ):
    out.setdefault(m.group(1), (m.group(3), m.group(2)))
  return out


def thunk_times(trace_dir: str) -> collections.Counter:
  """Total ns per executed op name on XLA's CPU worker threads (both threads summed)."""
  import jax

  paths = sorted(glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True))
  if not paths:
    raise RuntimeError(f"profile_step: no trace written under {trace_dir}")
  totals = collections.Counter()
  for plane in jax.profiler.ProfileData.from_file(paths[-1]).planes:
    for line in plane.lines:
      if "XLAEigen" not in line.name and "/device:" not in plane.name:
        continue
      for event in line.events:
        if not event.name.startswith(("ThunkExecutor", "SlinkyThreadPool")):
          totals[event.name] += event.duration_ns
  return totals


def group(totals: collections.Counter, ops: dict, steps: int, top: int) -> list[dict]:
  """Rows of ms per step by scope, each with its three costliest ops."""
  by_scope = collections.defaultdict(collections.Counter)
  for name, ns in totals.items():
    op_name, _ = ops.get(name, (name, ""))
    by_scope[scope_of(op_name)][name] += ns
  rows = []
  for scope, members in by_scope.items():
    worst = [(n, ops.get(n, ("", ""))[1], t / steps / 1e6) for n, t in members.most_common(3)]
    rows.append({"scope": scope, "ms": sum(members.values()) / steps / 1e6, "worst": worst})
  return sorted(rows, key=lambda r: -r["ms"])[:top]


def define_flags(fv: flags.FlagValues, argv: list[str] | None = None) -> None:
  from ml_collections import config_flags

  config_flags.DEFINE_config_file(
    "config", "configs/synthetic.py", "config file; --config.a.b=V overrides a field",
    flag_values=fv, sys_argv=argv,
  )  # fmt: skip
  flags.DEFINE_integer("batch", None, "batch size (default: the config's)", 1, flag_values=fv)
  flags.DEFINE_integer("steps", 5, "profiled steps (after 3 warm-up steps)", 1, flag_values=fv)
  flags.DEFINE_integer("top", 25, "rows printed", 1, flag_values=fv)


def scoped_step(config, batch: int):
  """(the train step compiled with the scoped modules' named scopes, a state, a batch)."""
  import jax

  from sphere_jax.train import state as state_lib
  from sphere_jax.train import step as step_lib

  config = config.copy_and_resolve_references()
  config.model.dinov2.allow_random = True  # timing only
  model = state_lib.build_model(config)
  model_def, state, optimizer = state_lib.create_train_state(config, model)
  data = jax.device_put(fake_batch(config, batch))
  with named_scopes():
    compiled = step_lib.make_train_step(model_def, optimizer, config).lower(state, data).compile()
  return compiled, state, data


def program_scopes(compiled) -> set[str]:
  """The scopes the compiled program's ops carry in their metadata: what the profile can
  attribute, whatever a trace happens to catch on a loaded machine."""
  return {scope_of(op_name) for op_name, _ in op_table(compiled.as_text()).values()}


def report(compiled, state, data, steps: int, top: int, label: str) -> bool:
  """Runs `steps` profiled steps (after 3 warm-up ones) and prints the table; whether the
  loss stayed finite."""
  import jax

  for _ in range(3):
    state, metrics = compiled(state, data)
  jax.block_until_ready(metrics)
  with tempfile.TemporaryDirectory() as trace_dir:
    start = time.perf_counter()
    with jax.profiler.trace(trace_dir):
      for _ in range(steps):
        state, metrics = compiled(state, data)
      jax.block_until_ready(metrics)
    step_ms = (time.perf_counter() - start) / steps * 1e3
    totals = thunk_times(trace_dir)
  rows = group(totals, op_table(compiled.as_text()), steps, top)
  total = sum(totals.values()) / steps / 1e6
  print(f"{label}: {step_ms:.0f} ms per step (profiled), "
        f"{total:.0f} ms of XLA ops per step over all threads; load {os.getloadavg()}")  # fmt: skip
  print("| ms / step | share | module (fwd / bwd) | costliest ops (output shape: ms) |")
  print("|---:|---:|---|---|")
  for r in rows:
    worst = ", ".join(f"{n} {s[:32]}: {ms:.1f}" for n, s, ms in r["worst"])
    print(f"| {r['ms']:.1f} | {100 * r['ms'] / max(total, 1e-9):.1f}% | {r['scope']} | {worst} |")
  return bool(np.isfinite(float(metrics["loss"])))


def profile(fv: flags.FlagValues) -> int:
  batch = fv.batch or fv.config.train.batch_size
  compiled, state, data = scoped_step(fv.config, batch)
  label = f"{fv['config'].config_filename}, batch {batch}"
  return 0 if report(compiled, state, data, fv.steps, fv.top, label) else 1


def main(argv: list[str] | None = None) -> int:
  return command_line.run(USAGE, define_flags, profile, argv)


if __name__ == "__main__":
  main()
