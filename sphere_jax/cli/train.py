"""Trains SpherePose: `python -m sphere_jax.cli.train` (`sphere-jax train`, or train.py).

  python train.py                                   # the CPU default: built-in synthetic data
  python train.py --config real275 --config.train.batch_size=32
  python train.py --workdir workdirs/exp1 --resume [--config.train.num_steps=8000] [--step 4000]

--resume continues the run recorded in --workdir: its config.json is the base, and only what
is given on the command line changes it (printed as a diff; a change to the model's shape is
refused). The whole config is checked before anything runs. Errors end with one short
message (--traceback for the full trace); library INFO logs are off unless -v 0 is given.

Multi-host: run the same command on every host (TPU pods, Slurm and Open MPI are detected; or
set SPHERE_JAX_COORDINATOR, SPHERE_JAX_NUM_PROCESSES and SPHERE_JAX_PROCESS_ID).
"""

import os

from absl import flags

from sphere_jax import command_line, logs

USAGE = """\
Trains SpherePose into --workdir: config.json, checkpoints/, metrics.jsonl, TensorBoard events.
usage: python train.py [--config=NAME|FILE[:ARG]] [--config.a.b=V] [--workdir=DIR] [--resume]"""


def define_flags(fv: flags.FlagValues, argv: list[str] | None = None) -> None:
  command_line.define_config_flag(
    fv,
    argv,
    default=os.path.join(command_line.CONFIGS_DIR, "synthetic.py"),
    help_text="config: a built-in name (synthetic, real275, camera25, housecat6d) or a file, "
    "[:ARG] its variants; --config.a.b=V overrides a field. With --resume the workdir's "
    "config.json is the base instead.",
  )
  flags.DEFINE_string("workdir", None, "output folder (default: config.workdir)", flag_values=fv)
  flags.DEFINE_bool(
    "resume", False, "continue from the latest checkpoint in --workdir", flag_values=fv
  )
  flags.DEFINE_integer(
    "step", None, "with --resume: continue from this checkpoint (default: newest intact)",
    flag_values=fv,
  )  # fmt: skip
  flags.DEFINE_bool(
    "skip_bad_labels", False, "train on the other images when label files cannot train (the "
    "skipped ones go to <workdir>/skipped_labels.txt); --config.data.skip_bad_labels=True",
    flag_values=fv,
  )  # fmt: skip


def resolve_config(fv: flags.FlagValues):
  """(config, workdir) of this command line, checked; raises before anything is written."""
  from ml_collections import config_flags

  from sphere_jax import config as config_lib
  from sphere_jax.train import resume as resume_lib

  config = fv.config
  workdir = fv.workdir or config.workdir
  checkpoints = os.path.join(workdir, "checkpoints")
  has_checkpoints = os.path.isdir(checkpoints) and bool(os.listdir(checkpoints))
  if fv.step is not None and not fv.resume:
    raise ValueError("--step picks the checkpoint a --resume starts from: pass --resume too")
  if not fv.resume and has_checkpoints:
    raise ValueError(
      f"{checkpoints} already holds checkpoints: pass --resume to continue that run, "
      "or choose another --workdir (nothing is overwritten)"
    )
  if fv.resume and not os.path.exists(os.path.join(workdir, "config.json")):
    raise command_line.UsageError(
      f"--resume: {os.path.join(workdir, 'config.json')} not found, so {workdir} holds no run "
      "to continue (is --workdir right?); leave --resume out to start a new run there"
    )
  if fv.resume:
    saved = config_lib.read_config(workdir, unknown="refuse")  # migrated and validated
    file_config = config if fv["config"].present else None
    overrides = config_flags.get_override_values(fv["config"])
    changes = resume_lib.requested_changes(saved, file_config, overrides)
    config = resume_lib.resumed_config(saved, changes, workdir=workdir)
    config_lib.validate(config)
    print(f"resuming {workdir} with its config.json", end="")
    print(":\n" + "\n".join(resume_lib.describe_changes(saved, changes)) if changes else "")
  else:
    config_lib.import_extensions(config, where=f"--config {fv['config'].config_filename}")
    config_lib.extensions.record(config)  # config.json names the modules the run needs
    config_lib.validate(config)
  if fv.skip_bad_labels:
    config.data.skip_bad_labels = True
  config_lib.check_registered(config)  # the loss, the grid and the image backbone
  return config, workdir


LOCK_FILE = "train.lock"


def lock_workdir(workdir: str):
  """The workdir's lock for this run (process 0 of a multi-host run takes it; the others get
  None): a second run into it stops naming this one's pid. Taken before anything is written."""
  from sphere_jax.io import workdir_lock
  from sphere_jax.train import parallel

  if not parallel.is_lead_by_environment():
    return None
  lock = workdir_lock.acquire(workdir, LOCK_FILE, what="training run", remove=True)
  if lock.previous:
    print(
      f"note: took over the lock of {workdir_lock.describe(lock.previous)}, which ended "
      "without releasing it (killed?)"
    )
  return lock


def resume_note(workdir: str) -> str:
  """What an interrupted run says to continue it (`logs.interrupt_note`)."""
  import shlex

  from sphere_jax.config import files

  if not os.path.isfile(os.path.join(workdir, files.CONFIG_JSON)):
    return f"nothing was saved in {workdir}: run the same command again"
  return f"resume with: {command_line.program_name()} --workdir {shlex.quote(workdir)} --resume"


def train_from_flags(fv: flags.FlagValues) -> int:
  from sphere_jax import compile_cache
  from sphere_jax.data import datasets
  from sphere_jax.models import image_features
  from sphere_jax.train import loop

  compile_cache.enable()  # $SPHERE_JAX_CACHE=off disables it
  config, workdir = resolve_config(fv)
  image_features.require_pretrained(config)  # before data preparation (minutes on real data)
  lock = lock_workdir(workdir)
  try:
    with logs.interrupt_note(lambda: resume_note(workdir)):
      datasets.prepare(config)
      print(f"training {config.data.name} in {workdir}")
      loop.train(config, workdir, resume=fv.resume, step=fv.step)
  finally:
    if lock is not None:
      lock.release()
  print(f"trained; checkpoints in {os.path.join(workdir, 'checkpoints')}")
  return 0


def main(argv: list[str] | None = None) -> int:
  """The shell's command line (argv None: exits with the status) or these flags from Python."""
  return command_line.run(USAGE, define_flags, train_from_flags, argv)


if __name__ == "__main__":
  main()
