"""Command line of the synthetic dataset generator (`sphere_jax.synthetic.generate`).

The defaults make the set that `python train.py` (configs/synthetic.py) generates itself:
DEFAULT_TRAIN train and DEFAULT_TEST test images from seed DEFAULT_SEED, standard difficulty,
no depth noise (tests/test_cli.py keeps them equal to that config's data.synthetic).
"""

import time

from absl import flags

from sphere_jax import command_line

USAGE = """\
Renders procedural NOCS-category scenes in the CAMERA25 layout under --out.
usage: python -m sphere_jax.cli.synthetic --out=DIR [--train=N --test=M --seed=S ...]"""
# configs/synthetic.py's data.synthetic: what `python train.py` generates when data is absent.
DEFAULT_TRAIN, DEFAULT_TEST, DEFAULT_SEED = 1200, 100, 0


def define_flags(fv: flags.FlagValues, argv: list[str] | None = None) -> None:
  del argv  # no config flag
  flags.DEFINE_string(
    "out", None, "dataset root: camera/, obj_models/, segmentation_results/ (required)",
    flag_values=fv,
  )  # fmt: skip
  flags.DEFINE_integer("train", DEFAULT_TRAIN, "train images (camera/train)", 0, flag_values=fv)
  flags.DEFINE_integer("test", DEFAULT_TEST, "test images (camera/val)", 0, flag_values=fv)
  flags.DEFINE_integer("seed", DEFAULT_SEED, "global seed of scenes and models", 0, flag_values=fv)
  flags.DEFINE_bool("depth_noise", False, "sensor-like depth noise and holes", flag_values=fv)
  flags.DEFINE_enum(
    "difficulty",
    "standard",
    ["standard", "hard"],
    "hard adds occluders, Kinect-like depth, imperfect segmentation masks",
    flag_values=fv,
  )
  flags.DEFINE_integer("workers", 2, "processes (1: this process)", 1, flag_values=fv)
  flags.DEFINE_integer("train_models", 50, "models per category, train split", 1, flag_values=fv)
  flags.DEFINE_integer("val_models", 10, "models per category, val split", 1, flag_values=fv)
  flags.mark_flag_as_required("out", flag_values=fv)


def generate_from_flags(fv: flags.FlagValues) -> int:
  from sphere_jax import progress
  from sphere_jax.synthetic.dataset import generate

  start = time.time()
  # The bar (plain lines where stderr is not a terminal); its rate starts at the first image,
  # after the start-up (worker spawn, model export).
  reporter = progress.Reporter("synthetic", "image", every=50)
  try:
    info = generate(
      fv.out,
      fv.train,
      fv.test,
      seed=fv.seed,
      depth_noise=fv.depth_noise,
      workers=fv.workers,
      train_models=fv.train_models,
      val_models=fv.val_models,
      progress=reporter,
      difficulty=fv.difficulty,
    )
  finally:
    reporter.close()
  print(
    f"wrote {fv.out}: {info['num_images']} images, labelled instances "
    f"{info['labelled_instances']} in {time.time() - start:.1f} s"
  )
  return 0


def main(argv: list[str] | None = None) -> int:
  """The shell's command line (argv None: exits with the status) or these flags from Python."""
  return command_line.run(USAGE, define_flags, generate_from_flags, argv)


if __name__ == "__main__":
  main()
