"""Command line: python -m sphere_jax.data.synthetic --out DIR --train N --test M --seed S."""

import argparse
import sys
import time

from sphere_jax.data.synthetic.dataset import generate


def main(argv: list[str] | None = None) -> None:
  parser = argparse.ArgumentParser(
    prog="python -m sphere_jax.data.synthetic",
    description="Procedural NOCS-category scenes written in the CAMERA25 layout.",
  )
  parser.add_argument("--out", required=True, help="dataset root")
  parser.add_argument("--train", type=int, default=2000, help="train images (camera/train)")
  parser.add_argument("--test", type=int, default=100, help="test images (camera/val)")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--depth-noise", action="store_true", help="sensor-like depth noise, holes")
  parser.add_argument(
    "--difficulty",
    choices=("standard", "hard"),
    default="standard",
    help="hard: extra occluders, Kinect-like depth noise and holes, imperfect "
    "segmentation-results masks (GT labels and masks stay exact)",
  )
  parser.add_argument("--workers", type=int, default=2)
  parser.add_argument("--train-models", type=int, default=50, help="models per category, train")
  parser.add_argument("--val-models", type=int, default=10, help="models per category, val")
  args = parser.parse_args(argv)
  start = time.time()
  first = []

  def progress(done, total):
    now = time.time()
    if not first:
      first.append(now)  # start-up (worker spawn, model export) ends with the first image
    if done == total or done % 50 == 0:
      rate = (done - 1) / max(now - first[0], 1e-9)
      print(f"\r{done}/{total} images, {rate:.1f} images/s", end="", file=sys.stderr, flush=True)

  info = generate(
    args.out,
    args.train,
    args.test,
    seed=args.seed,
    depth_noise=args.depth_noise,
    workers=args.workers,
    train_models=args.train_models,
    val_models=args.val_models,
    progress=progress,
    difficulty=args.difficulty,
  )
  print(file=sys.stderr)
  print(
    f"wrote {args.out}: {info['num_images']} images, labelled instances "
    f"{info['labelled_instances']} in {time.time() - start:.1f} s"
  )


if __name__ == "__main__":
  main()
