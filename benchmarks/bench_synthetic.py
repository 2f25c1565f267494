"""Throughput of the synthetic dataset generator.

  .venv/bin/python benchmarks/bench_synthetic.py [--train=200] [--test=20] [--workers=2]

Generates a small dataset into a temporary folder (deleted afterwards) with the requested
workers, printing images/s as it goes, then the projected wall time of the default set (the
one `python train.py` generates, configs/synthetic.py's data.synthetic) and of 5000 images,
plus a single-process breakdown of one image's cost (render, labels, files).
"""

import shutil
import tempfile
import time

from absl import flags

from sphere_jax import command_line
from sphere_jax.cli import synthetic as synthetic_cli

USAGE = """\
Times the synthetic dataset generator (images/s) on a small set in a temporary folder.
usage: python benchmarks/bench_synthetic.py [--train=200] [--test=20] [--workers=2]"""


def _stage_breakdown(seed: int, count: int) -> None:
  from sphere_jax.synthetic import dataset, labels, scene, writer

  out = tempfile.mkdtemp(prefix="bench_synthetic_stages_")
  try:
    dataset.render_image(seed, "train", 0, 50)  # warm the caches (models, table texture)
    totals = {"render": 0.0, "labels": 0.0, "files": 0.0}
    cpu = time.process_time()
    for index in range(1, count + 1):
      t0 = time.perf_counter()
      frame = scene.sample_frame(seed, "train", index, 50)
      t1 = time.perf_counter()
      annotation = labels.annotate(frame)
      t2 = time.perf_counter()
      writer.write_frame(out, "train", index, frame, annotation)
      t3 = time.perf_counter()
      totals["render"] += t1 - t0
      totals["labels"] += t2 - t1
      totals["files"] += t3 - t2
    cpu = (time.process_time() - cpu) / count
    parts = ", ".join(f"{k} {1e3 * v / count:.0f} ms" for k, v in totals.items())
    print(
      f"one process, per image: {parts} (wall {1e3 * sum(totals.values()) / count:.0f} ms, "
      f"CPU {1e3 * cpu:.0f} ms)"
    )
    print(f"so with 2 otherwise idle cores: ~{2 / cpu:.0f} images/s (the machine's load decides)")
  finally:
    shutil.rmtree(out, ignore_errors=True)


def define_flags(fv: flags.FlagValues, argv: list[str] | None = None) -> None:
  del argv  # no config flag
  flags.DEFINE_integer("train", 200, "train images to time", 0, flag_values=fv)
  flags.DEFINE_integer("test", 20, "test images to time", 0, flag_values=fv)
  flags.DEFINE_integer("workers", 2, "processes (1: this process)", 1, flag_values=fv)
  flags.DEFINE_integer("seed", 0, "global seed", 0, flag_values=fv)
  flags.DEFINE_bool("depth_noise", False, "sensor-like depth noise and holes", flag_values=fv)


def bench(fv: flags.FlagValues) -> int:
  from sphere_jax import progress
  from sphere_jax.synthetic import dataset

  out = tempfile.mkdtemp(prefix="bench_synthetic_")
  total = fv.train + fv.test
  start = time.perf_counter()
  # The first image marks the end of start-up and model export (the reporter's `started`).
  reporter = progress.Reporter("synthetic", "image", every=20)
  try:
    dataset.generate(
      out,
      fv.train,
      fv.test,
      seed=fv.seed,
      depth_noise=fv.depth_noise,
      workers=fv.workers,
      progress=reporter,
    )
  finally:
    wall = time.perf_counter() - start
    reporter.close()
    shutil.rmtree(out, ignore_errors=True)
  setup = reporter.started - start
  rate = (total - 1) / max(wall - setup, 1e-9)
  print(
    f"{total} images with {fv.workers} workers in {wall:.1f} s: {rate:.1f} images/s "
    f"after {setup:.1f} s of start-up (pool spawn + 360 model point clouds)"
  )
  default_set = synthetic_cli.DEFAULT_TRAIN + synthetic_cli.DEFAULT_TEST
  for n in (default_set, 5000):
    print(f"projected for {n} images: {setup + n / rate:.0f} s ({(setup + n / rate) / 60:.1f} min)")
  _stage_breakdown(fv.seed, 10)
  return 0


def main(argv: list[str] | None = None) -> int:
  return command_line.run(USAGE, define_flags, bench, argv)


if __name__ == "__main__":
  main()
