"""The tiny training setup shared by the training tests, and their subprocess entry point.

As a module (imported by tests/test_train_*.py, test_checkpoint_resume.py, test_inference.py):
  tiny_config(root, workdir)   default_config() shrunk to compile in seconds on a 2-core CPU
  synthetic_root(base)         the tiny synthetic dataset, generated once per process
  write_config_file(...)       a --config file for train.py that returns tiny_config
  subprocess_env(...)          the environment of a worker subprocess (devices, compile cache)

As a script (the subprocess tests):
  python tests/train_worker.py train --config FILE --workdir DIR [--resume] [--slow_after K[:S]]
      train.py's own main(); --slow_after K sleeps (S s) before every step after the K-th (a
      deterministic window in which the test can SIGKILL the run); --fail_writes makes every
      checkpoint save raise OSError(ENOSPC) and curves.png raise OSError(EROFS) (a full or
      read-only disk mid-run). Both faults are scripts/fault_injection.py's.
  python tests/train_worker.py distributed CONFIG_FILE WORKDIR PORT PROCESS_ID OUT_NPZ STEPS
      one process of a 2-process run on 127.0.0.1 (gloo collectives, SPHERE_JAX_* variables):
      `loop.train` for STEPS steps, then this process's copy of the parameters into OUT_NPZ.
"""

import functools
import os
import subprocess
import sys
import tempfile

TESTS_DIR = os.path.dirname(os.path.abspath(__file__))
REPO_ROOT = os.path.dirname(TESTS_DIR)
if REPO_ROOT not in sys.path:
  sys.path.insert(0, REPO_ROOT)

# The synthetic set every test trains on: 8 train and 4 test images, seed 0.
NUM_TRAIN, NUM_TEST, DATA_SEED = 8, 4, 0


def tiny_config(root: str, workdir: str = "", **train_overrides):
  """`default_config()` with the `size=tiny` preset (nside 2: 48 cells, N = 128), on `root`."""
  from sphere_jax.config import default_config, variants

  c = default_config()
  variants.tiny(c)
  c.workdir = workdir
  c.data.name = "synthetic"
  c.data.root = root
  # The preset's data set is this module's (tests compare against these constants).
  assert (c.data.synthetic.num_train, c.data.synthetic.num_test) == (NUM_TRAIN, NUM_TEST)
  assert c.data.synthetic.seed == DATA_SEED
  for key, value in train_overrides.items():
    c.train[key] = value
  return c


@functools.cache
def synthetic_root(base: str | None = None) -> str:
  """Generates the tiny synthetic set once per process (under `base`, default a temp dir)."""
  root = os.path.join(base or tempfile.mkdtemp(prefix="sphere_jax_syn_"), "synthetic")
  subprocess.run(
    [
      sys.executable,
      "-m",
      "sphere_jax.cli.synthetic",
      *("--out", root, "--train", str(NUM_TRAIN), "--test", str(NUM_TEST)),
      *("--seed", str(DATA_SEED), "--workers", "1", "--train_models", "2", "--val_models", "2"),
    ],
    check=True,
    capture_output=True,
    cwd=REPO_ROOT,
  )
  return root


@functools.cache
def tiny_setup(root: str):
  """(config, ModelDef, initial TrainState, optimizer) of tiny_config(root), built once."""
  from sphere_jax.train import state as state_lib

  config = tiny_config(root)
  model_def, state, optimizer = state_lib.create_train_state(config, state_lib.build_model(config))
  return config, model_def, state, optimizer


@functools.cache
def tiny_step(root: str, num_devices: int):
  """(mesh over the first `num_devices` devices, jitted train step without donation)."""
  import jax

  from sphere_jax.train import parallel
  from sphere_jax.train import step as step_lib

  config, model_def, _, optimizer = tiny_setup(root)
  mesh = parallel.make_mesh(jax.devices()[:num_devices])
  return mesh, step_lib.make_train_step(model_def, optimizer, config, donate=False)


@functools.cache
def pipeline_batches(root: str, count: int, shard_index: int = 0, shard_count: int = 1):
  """The first `count` batches (NumPy) that process `shard_index` of `shard_count` reads."""
  from sphere_jax.data import datasets

  config = tiny_config(root)
  batch_size = config.train.batch_size // shard_count
  it = iter(
    datasets.train_dataset(
      config, batch_size=batch_size, shard_index=shard_index, shard_count=shard_count
    )
  )
  return tuple(next(it) for _ in range(count))


def write_config_file(path: str, root: str, workdir: str = "", **train_overrides) -> str:
  """A config file for `--config` whose get_config() is tiny_config(root, ...)."""
  with open(path, "w") as f:
    f.write(
      f"import sys\nsys.path.insert(0, {TESTS_DIR!r})\nimport train_worker\n\n\n"
      "def get_config():\n"
      f"  return train_worker.tiny_config({root!r}, {workdir!r}, **{train_overrides!r})\n"
    )
  return path


def subprocess_env(cache_dir: str, num_devices: int = 4, **extra: str) -> dict[str, str]:
  """Environment of a worker: CPU devices and a compilation cache the workers share.

  The persistent cache lets the runs of one test reuse a single compile; an executable
  loaded from it is the one compiled, so bitwise comparisons between runs stay valid.
  """
  env = dict(os.environ)
  env.update(
    JAX_PLATFORMS="cpu",
    JAX_NUM_CPU_DEVICES=str(num_devices),
    JAX_COMPILATION_CACHE_DIR=cache_dir,
    JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
    JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
    PYTHONPATH=os.pathsep.join([REPO_ROOT, env.get("PYTHONPATH", "")]).rstrip(os.pathsep),
    PYTHONUNBUFFERED="1",
  )
  env.update(extra)
  return env


def run_train(
  base: str, workdir: str, *flags: str, timeout: float = 400, config: bool = True, check=True
) -> subprocess.CompletedProcess:
  """Runs the `train` mode (config and compile cache under `base`); returns the process.

  config=False leaves --config out (a resume then reads the workdir's config.json);
  check=False returns a failed process instead of raising.
  """
  config_file = os.path.join(base, "tiny_config.py")
  if not os.path.exists(config_file):
    write_config_file(config_file, synthetic_root(base))
  config_flags = ["--config", config_file] if config else []
  done = subprocess.run(
    [sys.executable, __file__, "train", *config_flags, "--workdir", workdir, *flags],
    env=subprocess_env(os.path.join(base, "compile_cache")),
    capture_output=True,
    text=True,
    timeout=timeout,
    cwd=base,
  )
  if check and done.returncode:
    raise RuntimeError(f"train_worker train {workdir} failed:\n{done.stdout}\n{done.stderr}")
  return done


@functools.cache
def trained_workdir(base: str) -> str:
  """A workdir of the whole tiny run (8 steps, checkpoints 4 and 8), trained once."""
  workdir = os.path.join(base, "trained")
  run_train(base, workdir)
  return workdir


def _run_train(argv: list[str]) -> None:
  """train.py's command line as the shell runs it, after the worker's own two flags:
  --slow_after=K[:S] (sleep S seconds, default 2, before each step after the K-th) and
  --fail_writes (checkpoint and curve writes fail)."""
  sys.path.insert(0, os.path.join(REPO_ROOT, "scripts"))
  import fault_injection  # scripts/fault_injection.py, shared with the fault drill

  from sphere_jax.cli import train as train_cli

  rest, args = [], iter(argv)
  for arg in args:
    if arg == "--slow_after" or arg.startswith("--slow_after="):
      after, _, seconds = (arg.split("=", 1)[1] if "=" in arg else next(args)).partition(":")
      fault_injection.slow_batches(after=int(after), seconds=float(seconds or 2.0))
    elif arg == "--fail_writes":
      fault_injection.break_writes()
    else:
      rest.append(arg)
  sys.argv = [os.path.join(REPO_ROOT, "train.py"), *rest]
  train_cli.main()


def _run_distributed(
  config_file: str, workdir: str, port: str, process_id: str, out: str, steps: str
) -> None:
  import jax

  jax.config.update("jax_cpu_collectives_implementation", "gloo")
  os.environ.update(
    SPHERE_JAX_COORDINATOR=f"127.0.0.1:{port}",
    SPHERE_JAX_NUM_PROCESSES="2",
    SPHERE_JAX_PROCESS_ID=process_id,
  )
  import numpy as np

  from sphere_jax.config import load_config_file
  from sphere_jax.train import loop

  state = loop.train(load_config_file(config_file), workdir, stop_after=int(steps), progress=False)
  leaves = jax.tree_util.tree_leaves_with_path(state.params)
  np.savez(
    out,
    process_count=jax.process_count(),
    device_count=jax.device_count(),
    **{jax.tree_util.keystr(k): np.asarray(v.addressable_data(0)) for k, v in leaves},
  )


if __name__ == "__main__":
  mode, rest = sys.argv[1], sys.argv[2:]
  if mode == "train":
    _run_train(rest)
  elif mode == "distributed":
    _run_distributed(*rest)
  else:
    raise SystemExit(f"unknown mode {mode!r}: train | distributed")
