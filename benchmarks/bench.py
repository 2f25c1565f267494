"""Performance figures of sphere-jax: compile time, throughput, memory, FLOPs, roofline.

  python benchmarks/bench.py --config paper --batch 8 --json bench.json --markdown bench.md
  python benchmarks/bench.py --config configs/synthetic.py --quick
  python benchmarks/bench.py --config paper --what attention --nsides 8,16,32

Parts (--what, comma separated; default all): matmul (float32 jnp.dot peak of this process),
train (jitted train step: compile s, steps/s, XLA FLOPs and memory, achieved fraction of the
matmul peak), infer (the `inference.Predictor` jitted path: t/s net, rotation network,
RANSAC-Umeyama), components (each part jitted alone on the step's shapes: forward + backward for
trained parts, forward for DINOv2, FPS/ball query and RANSAC), scaling (train step time and
memory over N and nside), attention (the encoder alone: compiled temp memory per attention kind
over nside, and a few chunked train steps at nside 16 and 32), pipeline (training samples/s on
one core, PNG reader vs record shards; needs --data or generates a small synthetic set).

Inputs are random but shaped and scaled like real instances (an object of ~0.2 m at ~0.8 m), so
no dataset is needed for the model parts. `--quick` shrinks every part to run in < 3 minutes on
a 2-core CPU; its figures are for smoke testing, not for the README.
"""

import argparse
import contextlib
import json
import os
import resource
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks import parts  # noqa: E402  (per-component, scaling and pipeline parts)
from sphere_jax import config as config_lib  # noqa: E402
from sphere_jax.data.types import Batch  # noqa: E402
from sphere_jax.models.spherepose import count_params  # noqa: E402
from sphere_jax.train import state as state_lib  # noqa: E402
from sphere_jax.train import step as step_lib  # noqa: E402

PARTS = ("matmul", "train", "infer", "components", "scaling", "attention", "pipeline")


def load_config(name: str):
  """'paper' (sphere_jax.config.default_config) or a config file with get_config()."""
  return config_lib.default_config() if name == "paper" else config_lib.load_config_file(name)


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
  n = 1024 if quick else (8192 if jax.default_backend() == "gpu" else 2048)
  a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
  dot = jax.jit(jnp.dot)
  sec = parts.timed(lambda: dot(a, a).block_until_ready(), 3 if quick else 10, warmup=2)
  return {"n": n, "seconds": sec, "flops_per_s": 2 * n**3 / sec}


def build(config, batch: int):
  model = state_lib.build_model(config)
  model_def, state, optimizer = state_lib.create_train_state(config, model)
  return model, model_def, state, optimizer, fake_batch(config, batch)


def bench_train(config, batch: int, steps: int, peak: float | None) -> dict:
  model, model_def, state, optimizer, data = build(config, batch)
  step = step_lib.make_train_step(model_def, optimizer, config)
  data = jax.device_put(data)
  start = time.perf_counter()
  compiled = step.lower(state, data).compile()
  out = {"compile_s": time.perf_counter() - start, **compiled_figures(compiled)}
  holder = [state]

  def one():
    holder[0], metrics = compiled(holder[0], data)
    jax.block_until_ready(metrics)

  sec = parts.timed(one, steps)
  out |= {
    "batch": batch,
    "step_s": sec,
    "steps_per_s": 1 / sec,
    "samples_per_s": batch / sec,
    "params": count_params(model),
    "trainable_params": sum(x.size for x in jax.tree.leaves(holder[0].params)),
    **rss_mb(),
  }
  out["flops_per_s"] = out["flops"] / sec
  if peak:
    out["fraction_of_matmul_peak"] = out["flops_per_s"] / peak
  return out


def bench_infer(config, batch: int, steps: int) -> dict:
  from sphere_jax.inference import Predictor

  config = config.copy_and_resolve_references()
  config.eval.batch_size = batch
  _, model_def, state, _, data = build(config, batch)
  predictor = Predictor(config, model_def, state.params, state.frozen, state.batch_stats)
  key = jax.random.PRNGKey(0)
  start = time.perf_counter()
  compiled = predictor._infer.lower(*predictor._weights, data, key).compile()
  out = {"compile_s": time.perf_counter() - start, **compiled_figures(compiled)}
  predictor._infer = compiled  # the same jitted path, without re-tracing
  sec = parts.timed(lambda: predictor.predict_batch(data, key), steps)  # includes device_get
  return out | {"batch": batch, "batch_s": sec, "instances_per_s": batch / sec}


def main(argv=None):
  parser = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  parser.add_argument("--config", default="paper", help="'paper' or a config file")
  parser.add_argument("--batch", type=int, default=None, help="default: config.train.batch_size")
  parser.add_argument("--steps", type=int, default=5, help="timed steps per measurement")
  parser.add_argument("--what", default=",".join(PARTS), help=f"comma list of {PARTS}")
  parser.add_argument("--json", default=None, help="write all figures here")
  parser.add_argument("--markdown", default=None, help="write the summary table here")
  parser.add_argument("--quick", action="store_true", help="small shapes, < 3 minutes on CPU")
  parser.add_argument("--dtype", default=None, help="override config.model.dtype")
  parser.add_argument("--attention", default=None, help="override config.model.attention")
  parser.add_argument("--points", default="1024,2048,4096", help="scaling: N values")
  parser.add_argument("--nsides", default="4,8,16", help="scaling: nside values")
  parser.add_argument("--attention-nsides", default="8,16,32", help="attention part: nside values")
  parser.add_argument("--data", default=None, help="pipeline: dataset root (CAMERA layout)")
  args = parser.parse_args(argv)

  config = load_config(args.config)
  if args.dtype:
    config.model.dtype = args.dtype
  if args.attention:
    config.model.attention = args.attention
  batch = args.batch or config.train.batch_size
  steps = args.steps
  what = [w for w in args.what.split(",") if w]
  if args.quick and args.what == parser.get_default("what"):
    what.remove("scaling")  # a full train-step compile per point: --what scaling asks for it
  if bad := set(what) - set(PARTS):
    parser.error(f"--what: unknown {sorted(bad)}; choose from {PARTS}")
  points = [int(v) for v in args.points.split(",")]
  nsides = [int(v) for v in args.nsides.split(",")]
  attn_nsides = [int(v) for v in args.attention_nsides.split(",")]
  if args.quick:
    config = parts.quick_config(config)
    batch, steps = min(batch, 2), min(steps, 2)
    points, nsides, attn_nsides = [256, 512], [2, 4], [4, 8]

  results = {
    "config": args.config,
    "quick": args.quick,
    "device": str(jax.devices()[0]),
    "backend": jax.default_backend(),
    "device_count": jax.device_count(),
    "cpu_count": os.cpu_count(),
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
    results["matmul"] = bench_matmul(args.quick)
    peak = results["matmul"]["flops_per_s"]
    log("matmul", results["matmul"])
  if "train" in what:
    results["train"] = bench_train(config, batch, steps, peak)
    log("train", results["train"])
  if "infer" in what:
    results["infer"] = bench_infer(config, batch, steps)
    log("infer", results["infer"])
  if "components" in what:
    results["components"] = parts.components(config, batch, steps, fake_batch(config, batch))
    log("components", results["components"])
  if "scaling" in what:
    results["scaling"] = parts.scaling(config, batch, steps, points, nsides, fake_batch)
    log("scaling", results["scaling"])
  if "attention" in what:
    results["attention"] = parts.attention_memory(
      config, batch, attn_nsides, args.quick, fake_batch
    )
    log("attention", results["attention"])
  if "pipeline" in what:
    with contextlib.ExitStack() as stack:
      root = args.data or stack.enter_context(tempfile.TemporaryDirectory())
      results["pipeline"] = parts.pipeline(
        config, root, generate=args.data is None, quick=args.quick
      )
    log("pipeline", results["pipeline"])
  results["process"] = rss_mb()

  table = parts.markdown(results)
  print(table)
  if args.json:
    with open(args.json, "w") as f:
      json.dump(results, f, indent=1, default=float)
  if args.markdown:
    with open(args.markdown, "w") as f:
      f.write(table + "\n")


if __name__ == "__main__":
  main()
