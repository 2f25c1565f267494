"""Derives the label and list files the NOCS readers need: `python -m sphere_jax.cli.prepare`.

  python -m sphere_jax.cli.prepare --root data/NOCS [--splits camera_train,real_train]

What it derives and how: sphere_jax/data/prepare.py; the steps from the official archives:
docs/data.md.
"""

import sys

from absl import flags

from sphere_jax import command_line

# data.prepare.SPLITS and DEFAULT_SPLITS, repeated so that --help imports no OpenCV (the test
# of this module keeps them equal).
SPLITS = ("camera_train", "camera_val", "real_train", "real_test")
DEFAULT_SPLITS = ("camera_train", "real_train")

USAGE = """\
Derives the *_label.pkl and list files the NOCS readers need, in place under --root.
usage: python -m sphere_jax.cli.prepare --root=DIR [--splits=camera_train,real_train]"""


def define_flags(fv: flags.FlagValues, argv: list[str] | None = None) -> None:
  del argv  # no config flag
  flags.DEFINE_string("root", None, "folder holding camera/, real/, obj_models/ (required)",
                      flag_values=fv)  # fmt: skip
  flags.DEFINE_enum("dataset", "nocs", ["nocs"], "the dataset: CAMERA25 / REAL275", flag_values=fv)
  flags.DEFINE_list(
    "splits", list(DEFAULT_SPLITS), f"comma list of {'|'.join(SPLITS)}", flag_values=fv
  )
  flags.DEFINE_integer("seed", 0, "RANSAC seed", 0, flag_values=fv)
  flags.DEFINE_integer("workers", 1, "processes (1: this process)", 1, flag_values=fv)
  flags.DEFINE_bool("quiet", False, "no progress bar", flag_values=fv)
  flags.mark_flag_as_required("root", flag_values=fv)
  flags.register_validator(
    "splits",
    lambda names: bool(names) and set(names) <= set(SPLITS),
    f"expected a comma list of {'|'.join(SPLITS)}",
    flag_values=fv,
  )


def prepare_from_flags(fv: flags.FlagValues) -> int:
  from sphere_jax.data.prepare import prepare_split

  for name in fv.splits:
    summary = prepare_split(fv.root, name, fv.seed, fv.workers, not fv.quiet)
    print(
      f"{name}: {summary.labelled}/{summary.images} images labelled, "
      f"{summary.instances} instances; skipped:\n{summary.skips.summary()}"
    )
  return 0


def main(argv: list[str] | None = None) -> int:
  """`python -m sphere_jax.cli.prepare` (argv None) or the same flags from Python."""
  return command_line.run(USAGE, define_flags, prepare_from_flags, argv)


if __name__ == "__main__":
  sys.exit(main())
