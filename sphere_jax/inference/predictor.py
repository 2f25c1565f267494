"""Inference: RGB-D image + instance masks -> per-instance rotation, translation and size.

The pipeline of the paper (§3.3, Inference) with VI-Net's test-time conventions
(docs/conventions.md#points-and-normalisation):
  points centred at their centroid -> t/s network -> t_hat, s_hat (absolute, metres)
  -> p' = (p - t_hat) / ||s_hat|| -> rotation network -> NOCS O (M, 3)
  -> R from anchors A ~ R O by Umeyama inside RANSAC.
Point sampling is NumPy on the host (`data/eval_sampling.py`, the one test-time rule, shared
with `evaluate.py`); everything after it is one jitted, batched function of six arrays
(`INPUT_NAMES`), which `inference/export.py` also serialises.

  predictor = Predictor.from_checkpoint("workdirs/synthetic")    # live: builds the Flax model
  predictor = load_exported("model.jaxexport")                   # the exported function
  poses = predictor.predict(rgb, depth, intrinsics, masks, class_ids)

Compiled once per bucket: a call's instances run in chunks of `eval.batch_size`, each padded to
the smallest of `bucket_sizes(eval.batch_size)` that holds it, so images with any number of
instances reuse a handful of executables (JAX's persistent cache keeps them across runs).
"""

import functools
import os

import jax
import ml_collections
import numpy as np

from sphere_jax import config as config_lib
from sphere_jax.data import depth_units, eval_sampling
from sphere_jax.data import sample as sample_lib
from sphere_jax.data.types import Batch, InstanceRecord, Sample
from sphere_jax.models.pose_estimation import PosePrediction, infer

# The jitted / exported function's inputs, in order (all with a leading instance axis B).
INPUT_NAMES = ("points", "rgb", "pixel_index", "image", "category", "seed")


def bucket_sizes(batch_size: int) -> tuple[int, ...]:
  """The padded batch sizes a predictor compiles: powers of two up to 32, and batch_size."""
  return tuple(sorted({b for b in (1, 2, 4, 8, 16, 32) if b < batch_size} | {batch_size}))


def model_inputs(samples: list[Sample], seed: int) -> tuple[np.ndarray, ...]:
  """The six `INPUT_NAMES` arrays of some samples (RANSAC seeds by `eval_sampling`)."""
  return (
    np.stack([s.points for s in samples]).astype(np.float32),
    np.stack([s.rgb for s in samples]).astype(np.float32),
    np.stack([s.pixel_index for s in samples]).astype(np.int32),
    np.stack([s.image for s in samples]).astype(np.uint8),
    np.stack([s.category for s in samples]).astype(np.int32),
    eval_sampling.ransac_seeds(samples, seed),
  )


class ImagePoser:
  """`predict` / `predict_samples` over a batched pose function; see Predictor, load_exported.

  Subclasses set num_points, crop_size, num_classes, batch_size, seed, class_names and
  implement `_run(inputs) -> PosePrediction` for one padded batch of `model_inputs`.
  """

  num_points: int
  crop_size: int
  num_classes: int
  batch_size: int
  seed: int
  class_names: tuple[str, ...]

  def _run(self, inputs: tuple[np.ndarray, ...]) -> PosePrediction:
    raise NotImplementedError

  def predict_samples(self, samples: list[Sample]) -> PosePrediction:
    """Poses for any number of samples: chunks of batch_size, each padded to a bucket size."""
    if not samples:
      raise ValueError("predict_samples: no samples")
    pad = sample_lib.empty_sample(len(samples[0].points), samples[0].image.shape[0])
    buckets = bucket_sizes(self.batch_size)
    outputs = []
    for start in range(0, len(samples), self.batch_size):
      chunk = samples[start : start + self.batch_size]
      size = next(b for b in buckets if b >= len(chunk))
      out = self._run(model_inputs(chunk + [pad] * (size - len(chunk)), self.seed))
      outputs.append(PosePrediction(*(np.asarray(f)[: len(chunk)] for f in out)))
    return PosePrediction(*(np.concatenate(f) for f in zip(*outputs)))

  def predict(
    self,
    rgb: np.ndarray,
    depth: np.ndarray,
    intrinsics,
    masks: np.ndarray,
    class_ids,
    *,
    symmetric=None,
    depth_scale: float = 1.0,
    bboxes=None,
  ) -> list[PosePrediction | None]:
    """Poses of the masked instances of one RGB-D image.

    Args:
      rgb: (H, W, 3) uint8 RGB.
      depth: (H, W) depth; depth * depth_scale is metres. Pixels that are 0, negative, NaN or
        inf carry no measurement and are dropped (a pixel with inf depth gives the same pose as
        one with 0).
      intrinsics: (fx, fy, cx, cy) in pixels, finite, fx and fy > 0.
      masks: (K, H, W) bool, one mask per instance (a single (H, W) mask is refused: pass
        mask[None]).
      class_ids: (K,) 0-based class indices, in 0..num_classes - 1.
      symmetric: optional (K,) bool.
      depth_scale: metres per depth unit: 0.001 for raw uint16 millimetre PNGs. Masked objects
        whose median depth is outside MIN_OBJECT_DEPTH..MAX_OBJECT_DEPTH (0.1..10 m), or mostly
        negative (behind the camera), are refused: a wrong depth_scale.
      bboxes: optional (K, 4) int boxes y1, x1, y2, x2 (exclusive ends), as detection files
        store them; they place each crop window (default: the mask's bounding box). Pass the
        detection file's boxes to get exactly `evaluate.py`'s poses.
    Returns:
      one entry per mask: a PosePrediction without batch axis, or None when the mask has 16
      valid depth pixels or fewer. Each instance's pose depends on its own inputs only
      (`data/eval_sampling.py`), not on the other masks.
    Raises:
      ValueError: naming the argument for any of the above that does not hold.
    """
    rgb, depth, intrinsics, masks, class_ids, symmetric = check_image_inputs(
      rgb,
      depth,
      intrinsics,
      masks,
      class_ids,
      symmetric,
      num_classes=self.num_classes,
      depth_scale=depth_scale,
    )
    if bboxes is not None:
      bboxes = np.asarray(bboxes)
      if bboxes.shape != (len(masks), 4) or bboxes.dtype.kind not in "iu":
        raise ValueError(
          f"bboxes must be ({len(masks)}, 4) integers y1, x1, y2, x2, got {bboxes.shape} "
          f"{bboxes.dtype}"
        )
    samples, slots = [], []
    for j, mask in enumerate(masks):
      ys, xs = np.nonzero(mask)
      if ys.size == 0:
        slots.append(None)
        continue
      if bboxes is None:
        box = np.array([ys.min(), xs.min(), ys.max() + 1, xs.max() + 1], np.int32)
      else:
        box = bboxes[j].astype(np.int32)
      record = InstanceRecord(
        source="<predict>",
        rgb=rgb,
        depth=depth,
        mask=mask,
        intrinsics=intrinsics,
        bbox=box,
        category=int(class_ids[j]),
        rotation=np.eye(3, dtype=np.float32),
        translation=np.zeros(3, np.float32),
        size=np.zeros(3, np.float32),
        symmetric=bool(symmetric[j]),
        handle_visible=True,
      )
      s = eval_sampling.sample_for_eval(record, self.num_points, self.crop_size, self.seed)
      slots.append(None if s is None else len(samples))
      if s is not None:
        samples.append(s)
    if not samples:
      return [None] * len(slots)
    out = self.predict_samples(samples)
    return [None if i is None else PosePrediction(*(f[i] for f in out)) for i in slots]


def class_names_of_config(config: ml_collections.ConfigDict) -> tuple[str, ...]:
  """Class names by 0-based id: the dataset's categories (HouseCat6D's or NOCS's)."""
  if config.data.name == "housecat6d":
    return tuple(config_lib.HOUSECAT6D_CATEGORIES)
  return tuple(config_lib.NOCS_CATEGORIES)


class Predictor(ImagePoser):
  """A trained SpherePose, ready for images. Build it with `from_checkpoint`."""

  step: int | None = None  # the training step of the checkpoint `from_checkpoint` read

  def __init__(
    self,
    config: ml_collections.ConfigDict,
    model_def,
    params,
    frozen,
    batch_stats,
    *,
    seed: int = 0,
  ):
    self.config = config
    self.seed = seed
    self.batch_size = int(config.eval.batch_size)
    self.num_points = int(config.data.num_points)
    self.crop_size = int(config.model.crop_size)
    self.num_classes = int(config.model.num_classes)
    self.class_names = class_names_of_config(config)
    self.model_def = model_def
    self._weights = (params, frozen, batch_stats)
    self._infer = jax.jit(self.pose_function())

  def pose_function(self):
    """The pure function (weights, inputs) -> PosePrediction that is jitted and exported."""
    return functools.partial(
      infer,
      model_def=self.model_def,
      num_hypotheses=int(self.config.eval.ransac_hypotheses),
      sample_size=int(self.config.eval.ransac_sample_size),
    )

  @property
  def weights(self):
    """(params, frozen, batch_stats) State pytrees."""
    return self._weights

  @property
  def anchors(self) -> np.ndarray:
    """(M, 3) the model's grid anchors A (the NOCS targets are R^T A)."""
    from sphere_jax.models import build

    return np.asarray(build.grid(self.config.model).anchors)

  @classmethod
  def from_checkpoint(
    cls,
    workdir: str,
    *,
    step: int | None = None,
    config: ml_collections.ConfigDict | None = None,
    seed: int = 0,
  ):
    """Loads the model of a training workdir (its config.json and a checkpoint's weights).

    Only the parameters, frozen parameters and batch statistics are read (no optimizer is
    built, no Adam moments read), into the shapes of the config's model traced abstractly
    (`nnx.eval_shape`: no weight is initialised only to be overwritten).

    Args:
      workdir: a directory written by `train.py`.
      step: which checkpoint (default: the newest that reads).
      config: build this config's model instead of the workdir's (it must match the
        checkpoint; a mismatch raises ValueError naming the checkpoint).
    """
    # Imported here, not at the top: Flax (the model) and orbax (the reader) cost seconds of
    # start-up that an exported model (`load_exported`) does not need.
    from sphere_jax.io import checkpoint_reading
    from sphere_jax.models import functional

    config = config_lib.read_config(workdir) if config is None else config
    config_lib.check_registered(config, config_lib.extensions.MODEL_FIELDS)  # not the loss
    if config.train.get("stage", "both") == "ts":
      raise ValueError(
        f"{workdir}: a t/s-only run (train.stage='ts') has no rotation network to estimate "
        f"poses with; train one on it with --config.train.ts_from={workdir} and use that workdir"
      )
    # The frozen DINOv2 comes from the checkpoint (TrainState.frozen), not the .pth the run was
    # trained from: a copied workdir evaluates without it.
    model_def, abstract = functional.abstract_model(config.model)
    sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = dict(zip(checkpoint_reading.WEIGHT_ENTRIES, abstract))
    target = checkpoint_reading.abstract_like(target, sharding)
    checkpoints = os.path.join(workdir, "checkpoints")
    weights, found = checkpoint_reading.restore_weights(checkpoints, target, step=step)
    check_finite_weights(weights, f"checkpoint {checkpoints}/{found}")
    entries = (weights[name] for name in checkpoint_reading.WEIGHT_ENTRIES)
    predictor = cls(config, model_def, *entries, seed=seed)
    predictor.step = int(found)
    return predictor

  def lower(self, batch: Batch) -> jax.stages.Lowered:
    """The jitted function lowered for `batch`'s shapes (for benchmarks' compile figures)."""
    return self._infer.lower(self._weights, self._batch_inputs(batch))

  def _batch_inputs(self, batch: Batch) -> tuple[np.ndarray, ...]:
    samples = [Sample(*fields) for fields in zip(*batch)]
    return model_inputs(samples, self.seed)

  def predict_batch(self, batch: Batch) -> PosePrediction:
    """Poses for one full batch of samples (each distinct B compiles once)."""
    return self._run(self._batch_inputs(batch))

  def _run(self, inputs) -> PosePrediction:
    return PosePrediction(*jax.device_get(self._infer(self._weights, inputs)))


class ExportedPredictor(ImagePoser):
  """An exported model (`python -m sphere_jax.cli.export`): the same `predict`, no Flax model.

  Its metadata (the JSON written beside the artefact, also stored inside it) gives the
  sampling settings; `config` is None.
  """

  config = None

  def __init__(self, path: str, *, seed: int | None = None):
    from sphere_jax.inference import export_runtime  # jax + numpy only

    self.model = export_runtime.load(path)
    meta = self.model.metadata
    self.metadata = meta
    self.num_points = int(meta["num_points"])
    self.crop_size = int(meta["crop_size"])
    self.num_classes = len(meta["class_names"])
    self.class_names = tuple(meta["class_names"])
    self.batch_size = int(meta["eval"]["batch_size"])
    self.seed = int(meta["seed"]) if seed is None else seed
    self.fill_holes = bool(meta.get("fill_holes", False))

  def _run(self, inputs) -> PosePrediction:
    out = self.model.run(*inputs)
    return PosePrediction(*(out[name] for name in PosePrediction._fields))


def load_exported(path: str, *, seed: int | None = None) -> ExportedPredictor:
  """An exported model as a predictor with `Predictor.predict`'s signature (jax + numpy only
  underneath: the deserialised `jax.export` function, no Flax model is built)."""
  return ExportedPredictor(path, seed=seed)


# Masked objects whose median depth (metres) is outside these bounds are refused: a wrong
# depth_scale (raw millimetres read as metres lie at ~500 m, metres read as millimetres at ~1 mm).
MIN_OBJECT_DEPTH = depth_units.MIN_OBJECT_DEPTH
MAX_OBJECT_DEPTH = depth_units.MAX_OBJECT_DEPTH


def check_image_inputs(
  rgb, depth, intrinsics, masks, class_ids, symmetric, *, num_classes: int, depth_scale: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
  """`Predictor.predict`'s argument checks; returns (rgb, metric depth with 0 where invalid,
  intrinsics (4,) float32, masks (K, H, W) bool, class_ids (K,) int, symmetric (K,) bool)."""
  rgb, masks = np.asarray(rgb), np.asarray(masks, bool)
  if rgb.ndim != 3 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
    raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
  image = rgb.shape[:2]
  if masks.ndim != 3:
    raise ValueError(
      f"masks must be (num_instances, H, W) bool, got shape {masks.shape}"
      + ("; for one instance pass mask[None]" if masks.shape == image else "")
    )
  depth = np.asarray(depth)
  if depth.shape != image or masks.shape[1:] != image:
    raise ValueError(
      f"depth {depth.shape} and masks {masks.shape[1:]} must match the image {image}"
    )
  if not (np.isfinite(depth_scale) and depth_scale > 0):
    raise ValueError(f"depth_scale must be a positive number, got {depth_scale}")
  if depth.dtype.kind not in "iuf":
    raise ValueError(f"depth must be numbers, got dtype {depth.dtype}")
  with np.errstate(invalid="ignore", over="ignore"):
    depth = depth.astype(np.float32) * np.float32(depth_scale)
  problem = depth_units.object_depth_problem(depth, np.any(masks, axis=0))
  if problem:
    raise ValueError(
      f"depth * depth_scale ({depth_scale:g}): {problem}: is depth_scale the metres per depth "
      "unit? (0.001 for millimetres, 1.0 for metres)"
    )
  with np.errstate(invalid="ignore"):
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0))  # invalid -> 0
  k = np.asarray(intrinsics, np.float64)
  if k.shape != (4,) or not np.all(np.isfinite(k)) or k[0] <= 0 or k[1] <= 0:
    raise ValueError(
      f"intrinsics must be (fx, fy, cx, cy), finite, with fx, fy > 0; got {k.tolist()}"
    )
  num = len(masks)
  ids = np.asarray(class_ids)
  if ids.shape != (num,):
    raise ValueError(
      f"class_ids has shape {ids.shape} but masks has {num} instances: one class per mask"
    )
  if num and (ids.dtype.kind not in "iu" or ids.min() < 0 or ids.max() >= num_classes):
    raise ValueError(f"class_ids must be integers in 0..{num_classes - 1}, got {ids.tolist()}")
  sym = np.zeros(num, bool) if symmetric is None else np.asarray(symmetric, bool)
  if sym.shape != (num,):
    raise ValueError(f"symmetric has shape {sym.shape} but masks has {num} instances")
  return rgb, depth, k.astype(np.float32), masks, ids, sym


def check_finite_weights(weights, where: str) -> None:
  """Refuses weights holding NaN or inf, naming the first such parameter: a model with them
  used to pose every instance silently (an identity rotation with score 0)."""
  for path, leaf in jax.tree_util.tree_leaves_with_path(weights):
    value = np.asarray(leaf)
    if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
      bad = int(np.count_nonzero(~np.isfinite(value)))
      raise ValueError(
        f"{where}: parameter {jax.tree_util.keystr(path)} {value.shape} holds {bad} NaN or inf "
        "values: the checkpoint is damaged (or the run diverged); pick another with --step"
      )


def pose_matrices(pred: PosePrediction) -> tuple[np.ndarray, np.ndarray]:
  """The result-pickle encoding: RTs (B, 4, 4) with 3x3 = R ||s||, and scales s / ||s||."""
  norm = np.linalg.norm(pred.size, axis=-1, keepdims=True)
  norm = np.where(norm > 0, norm, 1.0)
  rts = np.tile(np.eye(4, dtype=np.float32), (len(pred.size), 1, 1))
  rts[:, :3, :3] = pred.rotation * norm[:, :, None]
  rts[:, :3, 3] = pred.translation
  return rts, (pred.size / norm).astype(np.float32)
