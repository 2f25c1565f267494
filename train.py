"""Trains SpherePose.

  python train.py                                   # the CPU default: built-in synthetic data
  python train.py --config configs/real275.py --config.train.batch_size=32
  python train.py --config configs/synthetic.py --workdir workdirs/exp1 --resume

Multi-host: run the same command on every host (TPU pods, Slurm and Open MPI are detected; or
set SPHERE_JAX_COORDINATOR, SPHERE_JAX_NUM_PROCESSES and SPHERE_JAX_PROCESS_ID).
"""

import os

from absl import app, flags, logging
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file(
  "config",
  os.path.join(os.path.dirname(os.path.abspath(__file__)), "configs", "synthetic.py"),
  "Experiment config file (get_config()); fields can be overridden as --config.a.b=value.",
  lock_config=True,
)
_WORKDIR = flags.DEFINE_string("workdir", None, "Output directory (default: config.workdir).")
_RESUME = flags.DEFINE_bool("resume", False, "Continue from the latest checkpoint in --workdir.")


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  from sphere_jax.data import datasets
  from sphere_jax.train import loop

  config = _CONFIG.value
  workdir = _WORKDIR.value or config.workdir
  checkpoints = os.path.join(workdir, "checkpoints")
  if not _RESUME.value and os.path.isdir(checkpoints) and os.listdir(checkpoints):
    raise app.UsageError(
      f"{checkpoints} already holds checkpoints: pass --resume to continue that run, "
      "or choose another --workdir (nothing is overwritten)"
    )
  datasets.prepare(config)
  logging.info("training %s in %s", config.data.name, workdir)
  loop.train(config, workdir, resume=_RESUME.value)
  print(f"trained; checkpoints in {checkpoints}")


if __name__ == "__main__":
  app.run(main)
