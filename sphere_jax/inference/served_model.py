"""`predict.py --workdir`: the workdir's model, served from an exported copy in the cache.

A live `Predictor` pays, at every start, a trace of the Flax model's shapes and a trace and
lowering of the inference function before the compilation cache can answer (about 6 s of a
warm start of the CPU default, README "Using a trained model"); a `jax.export` artefact skips
both. So the first `--workdir` run exports the checkpoint it restored (`sphere_jax.export`,
this machine's platform only) into `<cache>/../exported/<key>.jaxexport` and every later run
loads that. The key hashes what decides the weights and the function: the workdir's real
path, its config.json bytes, the `--step` asked for, every checkpoint step folder with its
modification time (a new or damaged checkpoint changes it), and the jax version. Exported and
live predictions agree to 1e-5 (tests/test_export.py). With the compilation cache off
(`SPHERE_JAX_CACHE=off`) nothing is stored and the live Predictor serves.
"""

import hashlib
import os
import warnings

import jax

from sphere_jax import compile_cache, inference
from sphere_jax import config as config_lib
from sphere_jax.inference import export
from sphere_jax.io import checkpoint_reading


def exported_path(
  workdir: str, step: int | None, cache_dir: str, overrides: tuple[str, ...] = ()
) -> str | None:
  """Where the exported copy of `workdir`'s model lives in `cache_dir`'s sibling folder;
  None when the workdir has no config.json or no finished checkpoint (the live path then
  raises its own clear error)."""
  config_json = os.path.join(workdir, "config.json")
  checkpoints = os.path.join(workdir, "checkpoints")
  steps = checkpoint_reading.step_folders(checkpoints)
  if not os.path.isfile(config_json) or not steps:
    return None
  digest = hashlib.sha256()
  with open(config_json, "rb") as f:
    digest.update(f.read())
  folders = [(s, os.stat(os.path.join(checkpoints, str(s))).st_mtime_ns) for s in steps]
  for part in (os.path.realpath(workdir), step, folders, jax.__version__, *overrides):
    digest.update(repr(part).encode())
  folder = os.path.join(os.path.dirname(os.path.abspath(cache_dir)), "exported")
  return os.path.join(folder, digest.hexdigest()[:24] + ".jaxexport")


def load(workdir: str, step: int | None = None, overrides=()):
  """The workdir's model: the cached exported copy when there is one, else the live Predictor,
  exported into the cache for the next run (the live one answers this run). `overrides`:
  'a.b=V' texts laid over its config.json (part of the cache key)."""
  overrides = tuple(overrides)
  # The workdir's own config.json is read by from_checkpoint; overrides are laid over it here.
  config = config_lib.read_config(workdir, overrides=overrides) if overrides else None
  cache_dir = compile_cache.resolve_dir()
  path = None if cache_dir is None else exported_path(workdir, step, cache_dir, overrides)
  if path is not None and os.path.isfile(path):
    return inference.load_exported(path)
  predictor = inference.Predictor.from_checkpoint(workdir, step=step, config=config)
  if path is not None:
    # jax.export names CUDA 'cuda' where the backend says 'gpu'.
    platform = {"gpu": "cuda"}.get(jax.default_backend(), jax.default_backend())
    try:
      export.write(path, *export.export_predictor(predictor, (platform,)))
    except OSError as e:  # a full or read-only cache costs the next start time, not this run
      warnings.warn(f"could not keep an exported copy of {workdir} at {path}: {e}", stacklevel=2)
  return predictor
