"""Exports a trained model's whole inference path as one serialised `jax.export` artefact.

  python -m sphere_jax.cli.export --workdir workdirs/synthetic --out model.jaxexport
  python -m sphere_jax.cli.export --workdir W --out M.jaxexport --platforms cpu --step 3600

What is exported: the function of `sphere_jax.inference` (t/s network, rotation network,
RANSAC-Umeyama, pose composition) from the six sampled-instance arrays to the poses, with the number
of instances B symbolic (one artefact for any B), lowered for every platform of `--platforms`
(default cpu and cuda: lowering for CUDA needs no GPU here). The weights travel as the function's
first argument, stored beside it in the same .npz (see `export_runtime.py` for the layout);
`<out>.json` repeats the metadata for people and tools: input and output names, shapes and dtypes,
num_points, crop size, class names, the config's eval settings, the seed, the jax version.

Running it needs jax, numpy and flatbuffers only (`export_runtime.py` is
self-contained); `sphere_jax.inference.load_exported(path)` adds the NumPy point sampling and
gives `Predictor.predict`'s signature.
"""

import json
import os

import jax
import numpy as np

from sphere_jax.data import datasets
from sphere_jax.inference import export_runtime
from sphere_jax.inference.predictor import INPUT_NAMES
from sphere_jax.io import atomic_write

PLATFORMS = ("cpu", "cuda", "rocm", "tpu")


def _input_specs(predictor) -> list[dict]:
  n, s = predictor.num_points, predictor.crop_size
  shapes = {
    "points": (["B", n, 3], "float32"),
    "rgb": (["B", n, 3], "float32"),
    "pixel_index": (["B", n], "int32"),
    "image": (["B", s, s, 3], "uint8"),
    "category": (["B"], "int32"),
    "seed": (["B"], "uint32"),
  }
  return [{"name": k, "shape": shapes[k][0], "dtype": shapes[k][1]} for k in INPUT_NAMES]


def export_predictor(predictor, platforms=("cpu", "cuda")) -> tuple[bytes, list, dict]:
  """(serialised function, weight arrays, metadata) of a live `inference.Predictor`."""
  leaves, treedef = jax.tree.flatten(predictor.weights)
  pose = predictor.pose_function()

  def function(weights, *inputs):
    return pose(jax.tree.unflatten(treedef, weights), inputs)._asdict()

  specs = _input_specs(predictor)
  (b,) = jax.export.symbolic_shape("B")
  args = [
    jax.ShapeDtypeStruct(tuple(b if d == "B" else d for d in spec["shape"]), spec["dtype"])
    for spec in specs
  ]
  weight_specs = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves]
  exported = jax.export.export(jax.jit(function), platforms=tuple(platforms))(weight_specs, *args)
  cfg = predictor.config
  metadata = {
    "format": export_runtime.FORMAT,
    "inputs": specs,
    "outputs": [
      {"name": "rotation", "shape": ["B", 3, 3], "dtype": "float32", "means": "object -> camera"},
      {"name": "translation", "shape": ["B", 3], "dtype": "float32", "means": "metres"},
      {"name": "size", "shape": ["B", 3], "dtype": "float32", "means": "box, metres"},
      {"name": "nocs", "shape": ["B", int(exported.out_avals[3].shape[1]), 3], "dtype": "float32"},
      {"name": "inlier_ratio", "shape": ["B"], "dtype": "float32"},
    ],
    "num_points": predictor.num_points,
    "crop_size": predictor.crop_size,
    "class_names": list(predictor.class_names),
    "seed": predictor.seed,
    "eval": cfg.eval.to_dict(),
    "data": {"name": cfg.data.name},
    # Whether the model's own test reader fills depth holes, so predict.py's --fill_depth auto
    # does for the exported model what it does for the workdir.
    "fill_holes": datasets.fills_test_holes(predictor.config.data),
    "platforms": list(exported.platforms),
    "num_weights": len(leaves),
    "jax_version": jax.__version__,
    "serialization_version": int(exported.calling_convention_version),
  }
  weights = [np.asarray(jax.device_get(x)) for x in leaves]
  return bytes(exported.serialize()), weights, metadata


def write(path: str, serialized: bytes, weights: list, metadata: dict) -> tuple[str, str]:
  """Writes the artefact and `<path>.json`; returns both paths."""
  os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
  text = json.dumps(metadata, indent=2, sort_keys=True)
  arrays = {f"weight_{i:05d}": w for i, w in enumerate(weights)}
  arrays["metadata"] = np.frombuffer(text.encode("utf-8"), np.uint8)
  arrays["function"] = np.frombuffer(serialized, np.uint8)
  def write_npz(tmp):
    with open(tmp, "wb") as f:
      np.savez(f, **arrays)

  atomic_write.write_atomic(path, write_npz)
  atomic_write.write_text(path + ".json", text + "\n")
  return path, path + ".json"
