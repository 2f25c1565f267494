"""Inference benchmark: instances/s over batch sizes and time to first pose, live vs exported.

  python benchmarks/bench_inference.py --workdir workdirs/synthetic
  python benchmarks/bench_inference.py --workdir W --batch_sizes 1,4,16 --repeats 3 --no-cold

Prints one markdown table per part:
- steady throughput: instances/s of `predict_samples` on test-set samples, per batch size, for
  the live `Predictor` and the exported model (`sphere_jax.export`, loaded by
  `inference.load_exported`), after one warm-up call per batch size (compiles excluded);
- time to first pose: a fresh Python process that imports sphere_jax, loads the model and
  poses one test image, timed from its start to the pose, with an empty compilation cache
  (cold) and again with the cache the cold run filled (warm); each row splits the time into
  imports, loading (restore or deserialise) and the first predict (compile or cache read, then
  run).
Timings share the machine with whatever else runs: say the load (`uptime`) beside them.
"""

import json
import os
import subprocess
import sys
import tempfile
import time

from absl import flags

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO not in sys.path:
  sys.path.insert(0, REPO)

from sphere_jax import command_line  # noqa: E402

USAGE = """\
Benchmarks inference: instances/s over batch sizes, time to first pose (cold/warm cache).
usage: python benchmarks/bench_inference.py --workdir=DIR [--batch_sizes=1,4,16] [--no-cold]"""


def define_flags(fv: flags.FlagValues, argv=None) -> None:
  flags.DEFINE_string("workdir", None, "A trained workdir.", flag_values=fv)
  flags.DEFINE_list(
    "batch_sizes", ["1", "4", "16"], "Batch sizes of the throughput table.", flag_values=fv
  )
  flags.DEFINE_integer(
    "repeats", 5, "Timed calls per batch size (after one warm-up).", flag_values=fv
  )
  flags.DEFINE_bool(
    "cold", True, "Also time first poses in fresh processes (cold and warm).", flag_values=fv
  )
  flags.DEFINE_bool("exported", True, "Also benchmark the exported model.", flag_values=fv)
  flags.DEFINE_string(
    "first_pose", None, "(internal) time one first pose: the image .npz.", flag_values=fv
  )
  flags.DEFINE_string(
    "model", None, "(internal) an exported model for --first_pose.", flag_values=fv
  )


def first_pose(image_npz: str, workdir: str | None, model: str | None) -> dict:
  """In a fresh process: imports, load, one predict; seconds of each (the child's part)."""
  start = time.perf_counter()
  import numpy as np

  from sphere_jax import compile_cache, inference

  compile_cache.enable()  # the directory comes from $SPHERE_JAX_CACHE (set by the parent)
  imported = time.perf_counter()
  if model:
    predictor = inference.load_exported(model)
  else:
    predictor = inference.Predictor.from_checkpoint(workdir)
  loaded = time.perf_counter()
  with np.load(image_npz) as f:
    image = {k: f[k] for k in f.files}
  poses = predictor.predict(
    image["rgb"], image["depth"], image["intrinsics"], image["masks"], image["class_ids"]
  )
  assert any(p is not None for p in poses)
  done = time.perf_counter()
  return {"imports_s": imported - start, "load_s": loaded - imported, "predict_s": done - loaded}


def _child(args: list[str], cache: str) -> dict:
  env = dict(os.environ, SPHERE_JAX_CACHE=cache, PYTHONPATH=REPO)
  start = time.perf_counter()
  done = subprocess.run(
    [sys.executable, os.path.abspath(__file__), *args],
    env=env,
    capture_output=True,
    text=True,
    check=False,
  )
  wall = time.perf_counter() - start
  if done.returncode:
    raise RuntimeError(f"first-pose child failed:\n{done.stderr[-3000:]}")
  parts = json.loads(done.stdout.strip().splitlines()[-1])
  return {"first_pose_s": wall, **parts}


def throughput(predictor, samples, batch_size: int, repeats: int) -> float:
  predictor.batch_size = batch_size
  chunk = (samples * (batch_size // len(samples) + 1))[:batch_size]
  predictor.predict_samples(chunk)  # compile (or cache read) and warm-up
  start = time.perf_counter()
  for _ in range(repeats):
    predictor.predict_samples(chunk)
  return batch_size * repeats / (time.perf_counter() - start)


def run_benchmark(fv: flags.FlagValues) -> int:
  if fv.first_pose:
    print(json.dumps(first_pose(fv.first_pose, fv.workdir, fv.model)))
    return 0
  if not fv.workdir:
    print("error: --workdir is required (see --help)", file=sys.stderr)
    return 2
  import numpy as np

  from sphere_jax import compile_cache, inference
  from sphere_jax.data import datasets, eval_sampling
  from sphere_jax.data.formats import detections
  from sphere_jax.inference import export

  compile_cache.enable()
  predictor = inference.Predictor.from_checkpoint(fv.workdir)
  source = datasets.test_source(predictor.config)
  image = source[0]
  samples = []
  for i in range(min(len(source), 4)):
    test_image = source[i]
    for j in np.flatnonzero(test_image.valid):
      record = detections.detection_record(test_image, int(j))
      s = eval_sampling.sample_for_eval(record, predictor.num_points, predictor.crop_size, 0)
      if s is not None:
        samples.append(s)
  scratch = tempfile.mkdtemp(prefix="bench_inference_")
  model_path = os.path.join(scratch, "model.jaxexport")
  exported = None
  if fv.exported:
    export.write(model_path, *export.export_predictor(predictor, ("cpu", "cuda")))
    exported = inference.load_exported(model_path)
  import jax

  print(f"device: {jax.devices()[0].device_kind}, load average {os.getloadavg()[0]:.1f}")
  if exported:
    print(f"artefact: {os.path.getsize(model_path) / 2**20:.2f} MiB ({model_path})")
  print("\n| batch | live instances/s | exported instances/s |\n|---|---|---|")
  for b in (int(x) for x in fv.batch_sizes):
    live = throughput(predictor, samples, b, fv.repeats)
    exp = throughput(exported, samples, b, fv.repeats) if exported else float("nan")
    print(f"| {b} | {live:.1f} | {exp:.1f} |")
  if not fv.cold:
    return 0
  image_npz = os.path.join(scratch, "image.npz")
  keep = image.valid
  np.savez(
    image_npz,
    rgb=image.rgb,
    depth=image.depth,
    intrinsics=np.asarray(image.intrinsics, np.float32),
    masks=image.masks[keep],
    class_ids=image.class_ids[keep],
  )
  print("\n| model | cache | first pose s | imports s | load s | first predict s |")
  print("|---|---|---|---|---|---|")
  kinds = [("live", ["--workdir", fv.workdir])]
  if exported:
    kinds.append(("exported", ["--model", model_path]))
  for name, args in kinds:
    cache = os.path.join(scratch, f"cache_{name}")  # empty: a cold start
    for state in ("cold", "warm"):
      r = _child(["--first_pose", image_npz, *args], cache)
      print(
        f"| {name} | {state} | {r['first_pose_s']:.1f} | {r['imports_s']:.1f} | "
        f"{r['load_s']:.1f} | {r['predict_s']:.1f} |"
      )
  return 0


def main(argv: list[str] | None = None) -> int:
  return command_line.run(USAGE, define_flags, run_benchmark, argv)


if __name__ == "__main__":
  main()
