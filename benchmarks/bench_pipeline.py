"""Training input throughput: samples/s per core from PNGs and from record shards, with the image
augmentation on the host or on the device, and the device-side cost of that augmentation.

    taskset -c 0 python benchmarks/bench_pipeline.py --root=data/synthetic \
        --config.data.num_workers=0                         # the paper config, one core
    python benchmarks/bench_pipeline.py --config=configs/synthetic.py --root=data/synthetic
    PYTHONPATH=OLD python benchmarks/bench_pipeline.py ...  # another checkout's package

Rows (`--what=pipeline`): each source of `--sources` (png: `NocsTrainSource(root, 'camera')`
as training reads it; records: `RecordSource(--records)`, written from the PNGs first when the
folder has none) with each placement of `--image_ops` (host: colour jitter and image noise in the
data pipeline; device: left to the train step), through `pipeline.make_train_dataset` with the
config's points, crop, batch, workers and augmentation. "per core" is samples/s divided by the
processes that made them (the workers, or 1 with num_workers=0: pin that one with taskset).
`--what=augment`: the jitted `device_augment.augment_batch` alone on a real batch of
`--augment_batch` crops, ms per batch (the augmentation's cost inside the step).
`--what=step`: the config's train step with the image ops on the device against the same step
with them on the host, in alternating rounds (what the device augmentation adds to a step).
`--fake_batch`: those two on random crops, with no dataset (benchmarks/gpu_bench.sh).

Run against an older checkout's package (PYTHONPATH), it times what that code has: no device
ops (host rows only), its own record format and reader.
"""

import inspect
import os
import time

import numpy as np
from absl import flags
from ml_collections import config_flags

from sphere_jax import command_line

USAGE = """\
Times the training input (samples/s per core) and the device augmentation's cost.
usage: python benchmarks/bench_pipeline.py [--config=FILE[:ARG]] [--root=DIR] [--records=DIR]
       [--sources=png,records] [--image_ops=host,device] [--what=pipeline,augment] [--batches=N]"""
PAPER_CONFIG = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "configs",
                            "real275.py")  # fmt: skip


def define_flags(fv: flags.FlagValues, argv: list[str] | None = None) -> None:
  config_flags.DEFINE_config_file(
    "config", PAPER_CONFIG, "config file (default: the paper's); --config.a.b=V overrides",
    flag_values=fv, sys_argv=argv,
  )  # fmt: skip
  flags.DEFINE_string("root", "data/synthetic", "NOCS-layout dataset (its camera/ source)",
                      flag_values=fv)  # fmt: skip
  flags.DEFINE_string("records", "", "record shards (default: <root>_bench_records_<crop>)",
                      flag_values=fv)  # fmt: skip
  flags.DEFINE_list("sources", ["png", "records"], "png, records", flag_values=fv)
  flags.DEFINE_list("image_ops", ["host", "device"], "host, device", flag_values=fv)
  flags.DEFINE_list("what", ["pipeline", "augment"], "pipeline, augment, step", flag_values=fv)
  flags.DEFINE_integer("batches", 10, "timed batches per row", 1, flag_values=fv)
  flags.DEFINE_integer("warmup", 2, "untimed batches per row (worker start-up)", 0, flag_values=fv)
  flags.DEFINE_integer("augment_batch", 64, "crops per timed augmentation batch", 1,
                       flag_values=fv)  # fmt: skip
  flags.DEFINE_integer("repeats", 5, "timed augmentation batches / step rounds", 1,
                       flag_values=fv)  # fmt: skip
  flags.DEFINE_bool("fake_batch", False, "augment / step: random crops (benchmarks/bench.py "
                    "fake_batch) instead of a batch of --root (no dataset, no OpenCV: the GPU "
                    "image of benchmarks/gpu_bench.sh)", flag_values=fv)  # fmt: skip


def has_device_ops() -> bool:
  """Whether the package on the path has the device image ops (older code has none)."""
  try:
    from sphere_jax.data import device_augment  # noqa: F401
  except ImportError:
    return False
  return True


def png_source(root: str):
  from sphere_jax.data.formats.nocs import NocsTrainSource

  # The training reader: crop windows where the code has them (datasets.train_sources).
  windows = "windows" in inspect.signature(NocsTrainSource).parameters
  return NocsTrainSource(root, "camera", **({"windows": True} if windows else {}))


def record_source(root: str, folder: str, crop_size: int):
  from sphere_jax.data import records

  if not os.path.isfile(os.path.join(folder, records.INFO_FILE)):
    stored = "crop_size" in inspect.signature(records.write_records).parameters
    start = time.perf_counter()
    info = records.write_records(
      png_source(root), folder, **({"crop_size": crop_size} if stored else {})
    )
    print(f"wrote {info['num_records']} records to {folder} in {time.perf_counter() - start:.1f} s")
  return records.RecordSource(folder)


def time_pipeline(config, source, image_ops: str, fv) -> dict:
  from sphere_jax.data import pipeline

  augment = config.augment.copy_and_resolve_references()
  if has_device_ops():
    augment.image_ops = image_ops
  ds = pipeline.make_train_dataset(
    [source],
    num_points=config.data.num_points,
    crop_size=config.model.crop_size,
    batch_size=config.train.batch_size,
    seed=0,
    augment_cfg=augment,
    num_workers=config.data.num_workers,
    draw=config.data.draw,
    synthetic=[True],
  )
  it = iter(ds)
  try:
    for _ in range(fv.warmup):
      next(it)
    start = time.perf_counter()
    for _ in range(fv.batches):
      batch = next(it)
    seconds = time.perf_counter() - start
  finally:
    it.close()
  rate = fv.batches * config.train.batch_size / seconds
  return {"rate": rate, "per_core": rate / max(1, config.data.num_workers), "batch": batch}


def _device(config):
  c = config.copy_and_resolve_references()
  c.augment.image_ops = "device"
  return c


def time_augment(config, batch, fv) -> float:
  """ms per jitted `augment_batch` of `--augment_batch` crops (tiled from `batch`)."""
  import jax

  from sphere_jax.data import device_augment
  from sphere_jax.data.types import Batch

  cfg = config.augment.copy_and_resolve_references()
  cfg.image_ops = "device"
  reps = -(-fv.augment_batch // batch.image.shape[0])
  big = Batch(*(np.concatenate([x] * reps)[: fv.augment_batch] for x in batch))
  big = jax.device_put(big)
  run = jax.jit(lambda k, b: device_augment.augment_batch(k, b, cfg))
  key = jax.random.key(0)
  jax.block_until_ready(run(key, big))  # compile
  times = []
  for i in range(fv.repeats):
    start = time.perf_counter()
    jax.block_until_ready(run(jax.random.fold_in(key, i), big))
    times.append(time.perf_counter() - start)
  return 1000 * float(np.median(times))


def time_step(config, batch, fv) -> dict:
  """Median seconds of the train step with the image ops on the device and on the host."""
  import jax

  from sphere_jax.train import parallel
  from sphere_jax.train import state as state_lib
  from sphere_jax.train import step as step_lib

  mesh = parallel.make_mesh()
  model_def, state, optimizer = state_lib.create_train_state(config, state_lib.build_model(config))
  state = parallel.replicate(state, mesh)
  batch = parallel.shard_batch(batch, mesh)
  steps = {}
  for where in ("device", "host"):
    c = config.copy_and_resolve_references()
    c.augment.image_ops = where
    steps[where] = step_lib.make_train_step(model_def, optimizer, c, donate=False)
    jax.block_until_ready(steps[where](state, batch))  # compile
  times = {"device": [], "host": []}
  for _ in range(fv.repeats):  # alternating rounds: both sides see the same load
    for where, step in steps.items():
      start = time.perf_counter()
      jax.block_until_ready(step(state, batch))
      times[where].append(time.perf_counter() - start)
  return {k: float(np.median(v)) for k, v in times.items()}


def bench(fv: flags.FlagValues) -> int:
  from sphere_jax.config import validate

  config = fv.config
  validate(config)
  device_ops = has_device_ops()
  s, n, b, workers = (config.model.crop_size, config.data.num_points, config.train.batch_size,
                      config.data.num_workers)  # fmt: skip
  print(f"config: points={n} crop={s} batch={b} workers={workers} "
        f"color_jitter={tuple(config.augment.color_jitter)} rgb_noise={config.augment.rgb_noise}"
        f"{'' if device_ops else ' (this package has no device image ops)'}")  # fmt: skip
  print(f"load average: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
  batch = None
  if "pipeline" in fv.what:
    folder = fv.records or f"{fv.root.rstrip('/')}_bench_records_{s}"
    print("| source | image ops | samples/s | samples/s per core |")
    print("|---|---|:-:|:-:|")
    for name in fv.sources:
      source = png_source(fv.root) if name == "png" else record_source(fv.root, folder, s)
      for where in fv.image_ops:
        if where == "device" and not device_ops:
          continue
        row = time_pipeline(config, source, where, fv)
        batch = row["batch"] if where == "device" else batch
        print(f"| {name} | {where} | {row['rate']:.1f} | {row['per_core']:.1f} |", flush=True)
  if device_ops and ("augment" in fv.what or "step" in fv.what):
    if fv.fake_batch:
      import sys

      sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
      from benchmarks.bench import fake_batch

      batch = fake_batch(config, config.train.batch_size)
    elif batch is None:
      batch = time_pipeline(config, png_source(fv.root), "device", fv)["batch"]
    from sphere_jax.data import device_augment

    active = device_augment.device_active(_device(config).augment)
    if not active:
      print("device augmentation: none configured (every strength 0, rgb_noise none): the step "
            "is the same program either way")  # fmt: skip
    elif "augment" in fv.what:
      ms = time_augment(config, batch, fv)
      print(f"device augmentation (jitted augment_batch, {fv.augment_batch} crops of {s} x {s}, "
            f"{n} points): {ms:.2f} ms per batch")  # fmt: skip
    if active and "step" in fv.what:
      t = time_step(config, batch, fv)
      print(f"train step, batch {b}: image ops on the device {t['device']:.4f} s, on the host "
            f"{t['host']:.4f} s: {t['device'] / t['host']:.3f}x")  # fmt: skip
  return 0


def main(argv: list[str] | None = None) -> int:
  return command_line.run(USAGE, define_flags, bench, argv)


if __name__ == "__main__":
  main()
