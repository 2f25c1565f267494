"""Performance figures of sphere-jax, old code beside new: step time, FLOPs, bytes, compile.

  python benchmarks/bench.py --batch=4 --out=bench/paper          # configs/real275.py
  python benchmarks/bench.py --config=configs/synthetic.py --batch=16 --what=matmul,train
  python benchmarks/bench.py --config=configs/synthetic.py:size=quick --steps=2
  python benchmarks/bench.py --what=attention --attention_nsides=8,16,32 --variants=old

Parts (--what, comma separated; default matmul,train,infer): matmul (float32 jnp.dot peak of
this process), train (the jitted train step: compile s, step s, steps/s, XLA GFLOP and bytes
accessed per step, XLA temp memory, achieved fraction of the matmul peak), infer (the
`inference.Predictor` jitted path: t/s net, rotation network, RANSAC-Umeyama), components (each
part jitted alone on the step's shapes), scaling (train step over N and nside), attention (the
encoder's compiled temp memory per attention kind over nside), pipeline (training samples/s on
one core, PNG reader vs record shards; needs --data or generates a small synthetic set).

train and infer run once per variant (--variants, `old_new.VARIANTS`): 'old' is this code with
the speed switches off (encoder and DINOv2 unrolled, dense ball-query grouping), 'scan' the
encoder and DINOv2 scanned, 'segment' segment-op ball query, 'knn' / 'knn_dense' kNN grouping
as segment-op pairs / a top-k table (in both PointNet++). The variants are compiled in
turn and timed in interleaved rounds in one process; the tables give each figure's ratio to
'old'.

Inputs are random but shaped and scaled like real instances (an object of ~0.2 m at ~0.8 m), so
no dataset is needed for the model parts, and DINOv2 keeps random weights unless the config
names a checkpoint. `--quick` applies the `size=quick` preset and shrinks every part to run in
< 3 minutes on a 2-core CPU; its figures are for smoke testing, not for the README.
"""

import contextlib
import json
import os
import resource
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from absl import flags  # noqa: E402

from benchmarks import old_new  # noqa: E402  (the variants; imports no JAX)
from sphere_jax import command_line  # noqa: E402
from sphere_jax.data.types import Batch  # noqa: E402

# JAX, Flax and the model are imported inside the functions that run them, so `--help` answers
# in a fraction of a second instead of after JAX's 3-10 s import (tests/test_cli.py holds it).

PARTS = ("matmul", "train", "infer", "components", "scaling", "attention", "pipeline")
PAPER_CONFIG = os.path.join(os.path.dirname(os.path.dirname(__file__)), "configs", "real275.py")
USAGE = """\
Speed and memory of the train step and inference, old code beside new, as ratios.
usage: python benchmarks/bench.py [--config=FILE[:ARG]] [--config.a.b=V] [--batch=B] [--out=DIR]"""


def fake_batch(config, batch: int, seed: int = 0) -> Batch:
  """Random instances with real geometry: box-surface points of a ~0.2 m object at ~0.8 m."""
  rng = np.random.default_rng(seed)
  n, s = config.data.num_points, config.model.crop_size
  size = rng.uniform(0.08, 0.3, (batch, 3)).astype(np.float32)
  q = rng.normal(size=(batch, 4))
  q /= np.linalg.norm(q, axis=1, keepdims=True)
  w, x, y, z = q.T
  rot = np.stack(
    [
      [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
  ).transpose(2, 0, 1)
  local = rng.uniform(-0.5, 0.5, (batch, n, 3))
  face = rng.integers(0, 3, (batch, n))
  np.put_along_axis(local, face[..., None], np.sign(rng.normal(size=(batch, n, 1))) * 0.5, 2)
  trans = np.stack(
    [rng.uniform(-0.2, 0.2, batch), rng.uniform(-0.2, 0.2, batch), 0.8 + 0 * q[:, 0]], -1
  )
  points = np.einsum("bij,bnj->bni", rot, local * size[:, None]) + trans[:, None]
  return Batch(
    points=points.astype(np.float32),
    rgb=rng.uniform(0, 1, (batch, n, 3)).astype(np.float32),
    pixel_index=rng.integers(0, s * s, (batch, n)).astype(np.int32),
    image=rng.integers(0, 256, (batch, s, s, 3)).astype(np.uint8),
    category=rng.integers(0, config.model.num_classes, batch).astype(np.int32),
    rotation=rot.astype(np.float32),
    translation=trans.astype(np.float32),
    size=size,
    symmetric=np.zeros(batch, bool),
    handle_visible=np.ones(batch, bool),
  )


def rss_mb() -> dict:
  with open("/proc/self/statm") as f:
    current = int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
  return {
    "rss_mb": round(current, 1),
    "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
  }


def compiled_figures(compiled) -> dict:
  """XLA's FLOPs, bytes accessed and memory of a compiled executable."""
  cost = compiled.cost_analysis()
  cost = cost[0] if isinstance(cost, list | tuple) else cost or {}
  mem = compiled.memory_analysis()
  out = {
    "flops": float(cost.get("flops", 0.0)),
    "bytes_accessed": float(cost.get("bytes accessed", 0.0)),
  }
  if mem is not None:
    out |= {
      "temp_mb": mem.temp_size_in_bytes / 2**20,
      "args_mb": mem.argument_size_in_bytes / 2**20,
      "output_mb": mem.output_size_in_bytes / 2**20,
      "peak_mb": (mem.temp_size_in_bytes + mem.argument_size_in_bytes) / 2**20,
    }
  return out


def bench_matmul(quick: bool) -> dict:
  import jax
  import jax.numpy as jnp

  from benchmarks import parts

  n = 1024 if quick else (8192 if jax.default_backend() == "gpu" else 2048)
  a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
  dot = jax.jit(jnp.dot)
  sec = parts.timed(lambda: dot(a, a).block_until_ready(), 3 if quick else 10, warmup=2)
  return {"n": n, "seconds": sec, "flops_per_s": 2 * n**3 / sec}


class Variant:
  """One variant's model, train state, compiled train step and predictor."""

  def __init__(self, name: str, config, batch: int):
    import jax

    from sphere_jax.models.spherepose import count_params
    from sphere_jax.train import state as state_lib

    self.name = name
    self.config = old_new.variant_config(config, name)
    model = state_lib.build_model(self.config)
    old_new.apply_variant_to_model(model, name)
    self.params = count_params(model)
    self.model_def, self.state, self.optimizer = state_lib.create_train_state(self.config, model)
    self.data = jax.device_put(fake_batch(self.config, batch))
    self.batch = batch


def train_figures(v: Variant) -> dict:
  """Compiles v's train step; its XLA figures (the timing is `train_one_step`'s)."""
  import jax

  from sphere_jax.train import step as step_lib

  step = step_lib.make_train_step(v.model_def, v.optimizer, v.config)
  start = time.perf_counter()
  v.train_step = step.lower(v.state, v.data).compile()
  out = {"compile_s": time.perf_counter() - start, **compiled_figures(v.train_step)}
  return out | {
    "params": v.params,
    "trainable_params": sum(x.size for x in jax.tree.leaves(v.state.params)),
  }


def train_one_step(v: Variant) -> None:
  import jax

  v.state, metrics = v.train_step(v.state, v.data)
  jax.block_until_ready(metrics)


def infer_figures(v: Variant) -> dict:
  """Compiles v's `inference.Predictor` path on the same weights; its XLA figures."""
  from sphere_jax.inference import Predictor

  config = v.config.copy_and_resolve_references()
  config.eval.batch_size = v.batch
  s = v.state
  v.predictor = Predictor(config, v.model_def, s.params, s.frozen, s.batch_stats)
  start = time.perf_counter()
  compiled = v.predictor.lower(v.data).compile()
  out = {"compile_s": time.perf_counter() - start, **compiled_figures(compiled)}
  v.predictor._infer = compiled  # the same jitted path, without re-tracing
  return out


def run_variants(names, config, batch, steps, peak, what, compile_repeats=1) -> dict:
  """train / infer figures per variant: compiled in turns, timed interleaved."""
  variants = [Variant(n, config, batch) for n in names]
  out = {}
  if "train" in what:
    figs = old_new.compiled_in_turns(
      {v.name: lambda v=v: train_figures(v) for v in variants}, compile_repeats
    )
    sec = old_new.interleaved({v.name: lambda v=v: train_one_step(v) for v in variants}, steps)
    # XLA's cost analysis counts a while loop's body once, not once per trip, so a scanned
    # variant's FLOPs are undercounted; the arithmetic is the same in every variant, so the
    # unrolled 'old' count (when measured) is the work behind the achieved fraction of peak.
    work = figs["old"]["flops"] if "old" in figs else None
    for name, f in figs.items():
      f |= {"batch": batch, "step_s": sec[name], "steps_per_s": 1 / sec[name]}
      f |= {"samples_per_s": batch / sec[name], "work_flops": work or f["flops"]}
      f["flops_per_s"] = f["work_flops"] / sec[name]
      if peak:
        f["fraction_of_matmul_peak"] = f["flops_per_s"] / peak
    out["train"] = figs
  if "infer" in what:
    figs = old_new.compiled_in_turns(
      {v.name: lambda v=v: infer_figures(v) for v in variants}, compile_repeats
    )
    sec = old_new.interleaved(
      {v.name: lambda v=v: v.predictor.predict_batch(v.data) for v in variants}, steps
    )  # includes device_get
    for name, f in figs.items():
      f |= {"batch": batch, "batch_s": sec[name], "instances_per_s": batch / sec[name]}
    out["infer"] = figs
  for figs in out.values():
    for f in figs.values():
      f |= {"gflop": f["flops"] / 1e9, "gbytes": f["bytes_accessed"] / 1e9}
  return out


def define_flags(fv: flags.FlagValues, argv: list[str] | None = None) -> None:
  from ml_collections import config_flags

  config_flags.DEFINE_config_file(
    "config", PAPER_CONFIG, "config file; --config.a.b=V overrides a field",
    flag_values=fv, sys_argv=argv,
  )  # fmt: skip
  flags.DEFINE_integer(
    "batch", None, "batch size (default: config.train.batch_size)", 1, flag_values=fv
  )
  flags.DEFINE_integer("steps", 5, "timed rounds per measurement", 1, flag_values=fv)
  flags.DEFINE_list("what", "matmul,train,infer", f"parts: {','.join(PARTS)}", flag_values=fv)
  flags.DEFINE_list(
    "variants", ",".join(old_new.VARIANTS), "train/infer variants (old: speed switches off)",
    flag_values=fv,
  )  # fmt: skip
  flags.DEFINE_integer(
    "compile_repeats", 1, "compiles per variant, in alternating order (median)", 1, flag_values=fv
  )
  flags.DEFINE_string("out", None, "write bench.json and bench.md into this folder", flag_values=fv)
  flags.DEFINE_string(
    "baseline",
    None,
    "bench.json of another checkout's run on this machine: print now / then",
    flag_values=fv,
  )
  flags.DEFINE_bool(
    "quick", False, "size=quick preset, small shapes: < 3 min on CPU", flag_values=fv
  )
  flags.DEFINE_list("points", "1024,2048,4096", "scaling: N values", flag_values=fv)
  flags.DEFINE_list("nsides", "4,8,16", "scaling: nside values", flag_values=fv)
  flags.DEFINE_list("attention_nsides", "8,16,32", "attention part: nside values", flag_values=fv)
  flags.DEFINE_string("data", None, "pipeline: dataset root (CAMERA layout)", flag_values=fv)


def bench(fv: flags.FlagValues) -> int:
  import jax

  from benchmarks import parts

  config = fv.config.copy_and_resolve_references()
  if not config.model.dinov2.checkpoint:
    config.model.dinov2.allow_random = True  # timing only: random ViT weights cost the same
  batch = fv.batch or config.train.batch_size
  steps = fv.steps
  what = list(fv.what)
  if bad := set(what) - set(PARTS):
    print(
      f"error: --what: unknown {sorted(bad)}; choose from {PARTS} (see --help)", file=sys.stderr
    )
    return 2
  if bad := set(fv.variants) - set(old_new.VARIANTS):
    print(
      f"error: --variants: unknown {sorted(bad)}; choose from {old_new.VARIANTS}", file=sys.stderr
    )
    return 2
  points = [int(v) for v in fv.points]
  nsides = [int(v) for v in fv.nsides]
  attn_nsides = [int(v) for v in fv.attention_nsides]
  if fv.quick:
    config = parts.quick_config(config)
    batch, steps = min(batch, 2), min(steps, 2)
    points, nsides, attn_nsides = [256, 512], [2, 4], [4, 8]

  results = {
    "config": fv["config"].config_filename,
    "overrides": {k: str(v) for k, v in config_flags_overrides(fv).items()},
    "quick": fv.quick,
    "device": str(jax.devices()[0]),
    "backend": jax.default_backend(),
    "device_count": jax.device_count(),
    "cpu_count": os.cpu_count(),
    "load_average": os.getloadavg(),
    "jax": jax.__version__,
    "batch": batch,
    "model": {
      k: config.model[k]
      for k in ("dtype", "nside", "width", "num_layers", "attention", "image_features")
    },
    "num_points": config.data.num_points,
  }
  log = lambda name, value: print(f"[{name}] {json.dumps(value, default=float)}", flush=True)
  peak = None
  if "matmul" in what:
    results["matmul"] = bench_matmul(fv.quick)
    peak = results["matmul"]["flops_per_s"]
    log("matmul", results["matmul"])
  if {"train", "infer"} & set(what):
    results |= run_variants(list(fv.variants), config, batch, steps, peak, what, fv.compile_repeats)
    for part in ("train", "infer"):
      if part in results:
        log(part, results[part])
  if "components" in what:
    results["components"] = parts.components(config, batch, steps, fake_batch(config, batch))
    log("components", results["components"])
  if "scaling" in what:
    results["scaling"] = parts.scaling(config, batch, steps, points, nsides, fake_batch)
    log("scaling", results["scaling"])
  if "attention" in what:
    results["attention"] = parts.attention_memory(config, batch, attn_nsides, fv.quick, fake_batch)
    log("attention", results["attention"])
  if "pipeline" in what:
    with contextlib.ExitStack() as stack:
      root = fv.data or stack.enter_context(tempfile.TemporaryDirectory())
      results["pipeline"] = parts.pipeline(config, root, generate=fv.data is None, quick=fv.quick)
    log("pipeline", results["pipeline"])
  results["process"] = rss_mb()
  results["load_average_after"] = os.getloadavg()

  tables = [parts.markdown(results)]
  if "train" in results:
    tables.append(
      old_new.comparison_table(f"train, batch {batch}", results["train"], old_new.TRAIN_FIGURES)
    )
  if "infer" in results:
    tables.append(
      old_new.comparison_table(f"inference, batch {batch}", results["infer"], old_new.INFER_FIGURES)
    )
  if fv.baseline:
    tables += baseline_tables(results, fv.baseline)
  load = results["load_average"], results["load_average_after"]
  tables.append(f"load average (1, 5, 15 min) before {load[0]}, after {load[1]}")
  text = "\n\n".join(tables)
  print(text)
  if fv.out:
    os.makedirs(fv.out, exist_ok=True)
    with open(os.path.join(fv.out, "bench.json"), "w") as f:
      json.dump(results, f, indent=1, default=float)
    with open(os.path.join(fv.out, "bench.md"), "w") as f:
      f.write(text + "\n")
  return 0


def baseline_tables(results: dict, path: str) -> list[str]:
  """now / then tables against a recorded bench.json (the old code's run, same machine)."""
  with open(path) as f:
    then = json.load(f)
  peaks = (results.get("matmul", {}).get("flops_per_s"), then.get("matmul", {}).get("flops_per_s"))
  out = [f"baseline: {path} (jax {then.get('jax')}, load {then.get('load_average')})"]
  for part, figures in (("train", old_new.TRAIN_FIGURES), ("infer", old_new.INFER_FIGURES)):
    if part in results and part in then:
      out.append(old_new.baseline_table(part, results[part], then[part], figures, peaks))
  return out


def config_flags_overrides(fv: flags.FlagValues) -> dict:
  from ml_collections import config_flags

  return config_flags.get_override_values(fv["config"])


def main(argv: list[str] | None = None) -> int:
  return command_line.run(USAGE, define_flags, bench, argv)


if __name__ == "__main__":
  main()
