"""Runs an exported sphere-jax model with JAX and NumPy alone (no Flax, no sphere-jax).

This file imports nothing of sphere_jax: copy it beside a `model.jaxexport` and

  import export_runtime
  model = export_runtime.load("model.jaxexport")
  out = model.run(points, rgb, pixel_index, image, category, seed)   # dict of NumPy arrays

`python -m sphere_jax.cli.export` writes the artefact; `sphere_jax.inference.load_exported` wraps
this runtime with the project's point sampling to offer `Predictor.predict`. What `run` takes is the
sampled instances (`metadata["inputs"]`: names, shapes with B the number of instances, dtypes);
what it returns is `metadata["outputs"]` (rotation, translation in metres, size in metres, the
predicted NOCS and the RANSAC inlier ratio).

The artefact is a NumPy .npz (read with allow_pickle=False: no code runs from it) of
  metadata     the JSON document written beside it as `<file>.json`, UTF-8 bytes
  function     `jax.export.Exported.serialize()`: StableHLO with a symbolic B, for the
               platforms in metadata["platforms"] (e.g. cpu and cuda)
  weight_NNNNN the model's weights, in the order of the function's first argument.
Deserialising needs jax's optional `flatbuffers` dependency. The function runs on any jax whose
export serialisation version reads it (jax keeps them readable for about six months).
"""

import json
import os

import jax
import numpy as np

FORMAT = "sphere-jax-export/1"


class ExportError(ValueError):
  """An artefact that cannot be used here, or inputs that do not fit it; names the file."""


class ExportedModel:
  """A loaded artefact: `metadata` (dict) and `run(...)`."""

  def __init__(self, path: str):
    self.path = os.fspath(path)
    try:
      with np.load(self.path, allow_pickle=False) as files:
        self.metadata = json.loads(bytes(files["metadata"]).decode("utf-8"))
        serialized = bytearray(files["function"].tobytes())
        count = int(self.metadata.get("num_weights", -1))
        weights = [files[f"weight_{i:05d}"] for i in range(count)]
    except FileNotFoundError:
      raise
    except Exception as e:  # noqa: BLE001 (a truncated zip, a garbled member: name the file)
      raise ExportError(
        f"{self.path} is not a sphere-jax exported model, or is damaged ({type(e).__name__}: "
        f"{e}); export it again"
      ) from e
    if not isinstance(self.metadata, dict) or self.metadata.get("format") != FORMAT:
      found = self.metadata.get("format") if isinstance(self.metadata, dict) else self.metadata
      raise ExportError(f"{self.path}: format {found!r}, expected {FORMAT!r}")
    try:  # the function's StableHLO parsed now, not at the first image
      self.exported = jax.export.deserialize(serialized)
      self.exported.mlir_module()
    except Exception as e:  # noqa: BLE001 (garbled bytes fail in many ways: name the file)
      raise ExportError(
        f"{self.path}: its serialized function does not read ({type(e).__name__}: "
        f"{str(e)[:200]}): the file is damaged; export it again"
      ) from e
    _check_weights(self.path, weights, self.exported.in_avals[: len(weights)])
    platform = jax.default_backend()
    if platform not in self.exported.platforms:
      raise ExportError(
        f"{self.path} was exported for {list(self.exported.platforms)}, not for this {platform} "
        "backend: export it again with --platforms including it"
      )
    self._weights = [jax.device_put(w) for w in weights]
    # One executable per distinct number of instances (callers pad to a few bucket sizes).
    self._call = jax.jit(self.exported.call)

  @property
  def input_names(self) -> list[str]:
    return [spec["name"] for spec in self.metadata["inputs"]]

  def run(self, *inputs: np.ndarray) -> dict[str, np.ndarray]:
    """The poses of B sampled instances; inputs in the order of `input_names`."""
    specs = self.metadata["inputs"]
    if len(inputs) != len(specs):
      raise ExportError(f"{self.path}: run takes {self.input_names}, got {len(inputs)} arrays")
    arrays, batch = [], None
    for spec, value in zip(specs, inputs):
      value = np.asarray(value)
      shape, dtype = spec["shape"], np.dtype(spec["dtype"])
      fits = value.ndim == len(shape) and all(
        want == "B" or want == got for want, got in zip(shape, value.shape)
      )
      batch = value.shape[0] if batch is None and value.ndim else batch
      if not fits or value.dtype != dtype or (value.ndim and value.shape[0] != batch):
        raise ExportError(
          f"{self.path}: input {spec['name']!r} must be {dtype.name} of shape {shape} "
          f"(B = instances, the same for every input), got {value.dtype.name} {value.shape}"
        )
      arrays.append(value)
    out = self._call(self._weights, *arrays)
    return {name: np.asarray(value) for name, value in jax.device_get(out).items()}


def _finite(w: np.ndarray) -> np.ndarray:
  try:
    return np.isfinite(w)
  except TypeError:  # a dtype without isfinite: nothing to check
    return np.ones(w.shape, bool)


def _check_weights(path: str, weights: list, avals) -> None:
  """Each weight has the shape and dtype the function takes, and finite values (NaN weights
  used to be posed silently: an identity rotation with score 0)."""
  if len(avals) != len(weights):
    raise ExportError(f"{path}: {len(weights)} weights, but its function takes {len(avals)}")
  for i, (w, aval) in enumerate(zip(weights, avals)):
    if tuple(w.shape) != tuple(aval.shape) or w.dtype != aval.dtype:
      raise ExportError(
        f"{path}: weight_{i:05d} is {w.dtype} {tuple(w.shape)}, but its function takes "
        f"{aval.dtype} {tuple(aval.shape)}: the file is damaged; export it again"
      )
    if w.dtype.kind not in "biu" and not np.all(_finite(w)):
      bad = int(np.count_nonzero(~_finite(w)))
      raise ExportError(
        f"{path}: weight_{i:05d} {tuple(w.shape)} holds {bad} NaN or inf values: the model is "
        "damaged (or its training diverged); it would pose nothing meaningful"
      )


def load(path: str) -> ExportedModel:
  """Reads an artefact written by `python -m sphere_jax.cli.export`."""
  return ExportedModel(path)
