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
    except (OSError, KeyError, ValueError) as e:
      raise ExportError(f"{self.path} is not a sphere-jax exported model: {e}") from e
    if self.metadata.get("format") != FORMAT:
      raise ExportError(f"{self.path}: format {self.metadata.get('format')!r}, expected {FORMAT!r}")
    self.exported = jax.export.deserialize(serialized)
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


def load(path: str) -> ExportedModel:
  """Reads an artefact written by `python -m sphere_jax.cli.export`."""
  return ExportedModel(path)
