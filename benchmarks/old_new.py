"""Old code beside new code in one process: the switches that select each, interleaved timing.

The benchmark reports every speed change as a ratio measured in the same process and in the
same minutes, so a loaded or throttled machine moves both sides alike. The old code is not a
checkout: it is this code with the speed switches off.

* 'old': the code before the speed switches existed: the encoder unrolled
  (`model.scan_layers=False`), DINOv2's blocks as a Python loop, dense ball-query grouping in
  both PointNet++ (the CPU default's grouping, and the paper configs' t/s net's);
* 'scan': 'old' with the encoder and DINOv2's blocks each one `scan` over stacked weights;
* 'segment': 'old' with `grouping='segment'` in both PointNet++ (exact pairs, segment_max);
* 'knn': 'old' with `grouping='knn'` in both PointNet++ (k nearest neighbours as packed pairs,
  segment_max: the paper configs' ColorPointNet++ grouping);
* 'knn_dense': 'old' with `grouping='knn_dense'` in both (the same neighbours as a top-k table,
  max over k).
"""

import time
from collections.abc import Callable

import numpy as np

VARIANTS = ("old", "scan", "segment", "knn", "knn_dense")
_GROUPING = {"segment": "segment", "knn": "knn", "knn_dense": "knn_dense"}  # else dense


def variant_config(config, name: str):
  """A copy of `config` with the switches of variant `name` (see the module docstring)."""
  if name not in VARIANTS:
    raise ValueError(f"old_new: unknown variant {name!r}; choose from {VARIANTS}")
  c = config.copy_and_resolve_references()
  m = c.model
  m.scan_layers = name == "scan"
  m.pointnet2.grouping = m.tsnet.grouping = _GROUPING.get(name, "dense")
  return c


def apply_variant_to_model(model, name: str) -> None:
  """What the config does not hold: only the 'scan' variant scans DINOv2's blocks (of the
  `nnx.Module` model)."""
  # Imported here: bench.py's --help imports this module and must not wait for JAX.
  from flax import nnx

  from sphere_jax.models import dinov2

  for _, module in nnx.iter_modules(model):
    if isinstance(module, dinov2.DinoV2):
      module.scan = name == "scan"


def interleaved(fns: dict[str, Callable[[], None]], rounds: int, warmup: int = 1) -> dict:
  """Median seconds per call of each blocking fn, timed in turns (a, b, c, a, b, c, ...)."""
  for _ in range(warmup):
    for fn in fns.values():
      fn()
  times = {name: [] for name in fns}
  for _ in range(rounds):
    for name, fn in fns.items():
      start = time.perf_counter()
      fn()
      times[name].append(time.perf_counter() - start)
  return {name: float(np.median(t)) for name, t in times.items()}


def compiled_in_turns(fns: dict[str, Callable[[], dict]], repeats: int) -> dict[str, dict]:
  """Each fn compiles and returns figures with 'compile_s'; run `repeats` rounds, every other
  round in reverse order (a b, b a, ...), since a process's later compiles ran slower here
  (the same pair measured 1.43x one way round and 0.77x the other). Returns each fn's last
  figures with 'compile_s' the median over rounds and 'compile_s_all' every value."""
  names, runs = list(fns), {name: [] for name in fns}
  for r in range(repeats):
    for name in names if r % 2 == 0 else names[::-1]:
      runs[name].append(fns[name]())
  return {
    name: runs[name][-1]
    | {
      "compile_s": float(np.median([f["compile_s"] for f in runs[name]])),
      "compile_s_all": [f["compile_s"] for f in runs[name]],
    }
    for name in names
  }


# (label, key in a variant's figures, format, higher is better)
TRAIN_FIGURES = (
  ("step (s)", "step_s", ".3f", False),
  ("steps/s", "steps_per_s", ".2f", True),
  # XLA counts a scan body once: the scanned variants' FLOPs and bytes are per loop body.
  ("XLA GFLOP / step (scan body once)", "gflop", ".1f", False),
  ("bytes accessed / step (GB, idem)", "gbytes", ".2f", False),
  ("fraction of matmul peak (old's FLOPs)", "fraction_of_matmul_peak", ".2f", True),
  ("XLA temp memory (MiB)", "temp_mb", ".0f", False),
  ("compile (s)", "compile_s", ".1f", False),
)
INFER_FIGURES = (
  ("batch (s)", "batch_s", ".3f", False),
  ("instances/s", "instances_per_s", ".1f", True),
  ("XLA GFLOP / batch (scan body once)", "gflop", ".1f", False),
  ("bytes accessed / batch (GB, idem)", "gbytes", ".2f", False),
  ("compile (s)", "compile_s", ".1f", False),
)


def comparison_table(title: str, per_variant: dict[str, dict], figures) -> str:
  """Markdown: one row per figure, a column per variant, then each variant's ratio to 'old'."""
  names = list(per_variant)
  others = [n for n in names if n != "old"] if "old" in names else []
  head = [title, *names, *(f"{n} / old" for n in others)]
  lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
  for label, key, fmt, _ in figures:
    values = [per_variant[n].get(key) for n in names]
    if all(v is None for v in values):
      continue
    cells = ["" if v is None else format(v, fmt) for v in values]
    old = per_variant.get("old", {}).get(key)
    for n in others:
      v = per_variant[n].get(key)
      cells.append("" if v is None or not old else f"{v / old:.2f}x")
    lines.append("| " + " | ".join([label, *cells]) + " |")
  return "\n".join(lines)


def baseline_table(title: str, now: dict, then: dict, figures, peaks=(None, None)) -> str:
  """Markdown: this run's figures beside a recorded run's (`--baseline`, another checkout on
  the same machine), variant by variant, with now / then ratios. `peaks` (now, then) are the
  two runs' matmul peaks: a time ratio divided by the peak ratio corrects for a machine that
  was busier in one run than in the other (a memory-bound step is corrected only in part)."""
  head = [title, "then", "now", "now / then", "now / then, per matmul peak"]
  lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
  scale = peaks[0] / peaks[1] if all(peaks) else None
  for name in [n for n in now if n in then]:
    for label, key, fmt, higher in figures:
      a, b = now[name].get(key), then[name].get(key)
      if a is None or b is None:
        continue
      ratio = a / b if b else float("nan")
      timed = key in ("step_s", "steps_per_s", "batch_s", "instances_per_s")
      fair = (
        "" if scale is None or not timed else f"{ratio / scale if higher else ratio * scale:.2f}x"
      )
      cells = [f"{name}: {label}", format(b, fmt), format(a, fmt), f"{ratio:.2f}x", fair]
      lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines)
