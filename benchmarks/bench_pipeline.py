"""Training-pipeline throughput: samples/s through `make_train_dataset` (decode, sample, augment).

Reads a NOCS-layout folder (e.g. the synthetic dataset) with `NocsTrainSource` when --root
holds <root>/<source>/; otherwise it times in-memory 640 x 480 records (no PNG decoding, so the
figure is the sampling + augmentation cost alone).

    .venv/bin/python benchmarks/bench_pipeline.py --root data/synthetic --workers 2
    .venv/bin/python benchmarks/bench_pipeline.py --root /nonexistent --batches 10
"""

import argparse
import os
import time

import numpy as np

from sphere_jax.data import pipeline
from sphere_jax.data import sample as sample_lib
from sphere_jax.data.types import InstanceRecord

HEIGHT, WIDTH = 480, 640
INTRINSICS = np.array([577.5, 577.5, 319.5, 239.5], np.float32)  # CAMERA


def in_memory_records(num_scenes: int = 8, per_scene: int = 4, seed: int = 0):
  """Ellipsoid instances on a table plane; the instances of a scene share its rgb/depth arrays
  (pickled once per worker)."""
  rng = np.random.default_rng(seed)
  rows, cols = np.mgrid[0:HEIGHT, 0:WIDTH]
  records = []
  for _ in range(num_scenes):
    depth = np.full((HEIGHT, WIDTH), 1.2, np.float32) - 0.0005 * rows.astype(np.float32)
    rgb = rng.integers(40, 200, (1, 1, 3)) + 30 * np.sin(cols / 17.0)[..., None]
    rgb = np.clip(rgb + rng.normal(0, 5, (HEIGHT, WIDTH, 3)), 0, 255).astype(np.uint8)
    objects = []
    for k in range(per_scene):
      cy, cx = rng.integers(80, HEIGHT - 80), rng.integers(80, WIDTH - 80)
      ry, rx = rng.integers(30, 90, 2)
      e = ((rows - cy) / ry) ** 2 + ((cols - cx) / rx) ** 2
      z = 0.8 - 0.05 * np.sqrt(np.clip(1 - e, 0, 1))
      inside = (e < 1) & (z < depth)
      depth[inside] = z[inside]
      objects.append((k, inside, (cy - ry, cx - rx, cy + ry, cx + rx)))
    holes = rng.random((HEIGHT, WIDTH)) < 0.05
    depth[holes] = 0.0
    for k, inside, (y1, x1, y2, x2) in objects:
      records.append(
        InstanceRecord(
          source=f"memory/scene/{k}",
          rgb=rgb,
          depth=depth,
          mask=inside,
          intrinsics=INTRINSICS,
          bbox=np.array([max(y1, 0), max(x1, 0), min(y2, HEIGHT), min(x2, WIDTH)], np.int32),
          category=int(rng.integers(0, 6)),
          rotation=np.eye(3, dtype=np.float32),
          translation=np.array([0.0, 0.0, 0.8], np.float32),
          size=np.array([0.1, 0.1, 0.1], np.float32),
          symmetric=bool(k % 2),
          handle_visible=True,
        )
      )
  return records


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--root", default="data/synthetic")
  parser.add_argument("--source", default="camera", help="NOCS source folder: camera | real")
  parser.add_argument("--num-points", type=int, default=2048)
  parser.add_argument("--crop-size", type=int, default=224)
  parser.add_argument("--batch-size", type=int, default=64)
  parser.add_argument("--workers", type=int, default=2)
  parser.add_argument("--batches", type=int, default=20, help="timed batches")
  parser.add_argument("--warmup", type=int, default=2, help="untimed batches (worker start-up)")
  args = parser.parse_args()

  if os.path.isdir(os.path.join(args.root, args.source)):
    from sphere_jax.data.formats.nocs import NocsTrainSource  # only needed for on-disk data

    source = NocsTrainSource(args.root, args.source)
    what = f"NocsTrainSource({args.root!r}, {args.source!r}): {len(source)} instances"
  else:
    source = in_memory_records()
    what = f"{len(source)} in-memory 640x480 records (no decoding)"

  skips = sample_lib.SkipCounter()
  ds = pipeline.make_train_dataset(
    [source],
    num_points=args.num_points,
    crop_size=args.crop_size,
    batch_size=args.batch_size,
    seed=0,
    num_workers=args.workers,
    skip_counter=skips,
  )
  it = iter(ds)
  try:
    start = time.perf_counter()
    for _ in range(args.warmup):
      next(it)
    warm = time.perf_counter()
    for _ in range(args.batches):
      next(it)
    end = time.perf_counter()
  finally:
    it.close()
  rate = args.batches * args.batch_size / (end - warm)
  print(f"data: {what}")
  print(
    f"workers={args.workers} batch={args.batch_size} points={args.num_points} "
    f"crop={args.crop_size}: start-up + {args.warmup} batches {warm - start:.2f} s"
  )
  print(f"train samples/s: {rate:.1f}  ({args.batches} batches in {end - warm:.2f} s); {skips}")


if __name__ == "__main__":
  main()
