"""Inference: a trained model, live or exported, applied to RGB-D images and instance masks.

  predictor.py       Predictor (a workdir's config + weights), ExportedPredictor, load_exported:
                     RGB-D + masks -> per-instance R, t, size (the paper's §3.3)
  export.py          the jax.export artefact of a Predictor (`python -m sphere_jax.cli.export`)
  export_runtime.py  runs that artefact with jax + numpy alone
  served_model.py    predict.py's model: a workdir's cached export, built once per checkpoint

Weights come from a checkpoint through `sphere_jax.io.checkpoint_reading.restore_weights` (the
weights alone, no optimizer), which training's rotation-only mode shares.
"""

from sphere_jax.inference.predictor import (
  INPUT_NAMES,
  MAX_OBJECT_DEPTH,
  MIN_OBJECT_DEPTH,
  ExportedPredictor,
  ImagePoser,
  PosePrediction,
  Predictor,
  bucket_sizes,
  check_finite_weights,
  check_image_inputs,
  class_names_of_config,
  load_exported,
  model_inputs,
  pose_matrices,
)

__all__ = [
  "INPUT_NAMES",
  "MAX_OBJECT_DEPTH",
  "MIN_OBJECT_DEPTH",
  "ExportedPredictor",
  "ImagePoser",
  "PosePrediction",
  "Predictor",
  "bucket_sizes",
  "check_finite_weights",
  "check_image_inputs",
  "class_names_of_config",
  "load_exported",
  "model_inputs",
  "pose_matrices",
]
