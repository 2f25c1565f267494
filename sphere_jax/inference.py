"""Inference: RGB-D image + instance masks -> per-instance rotation, translation and size.

The pipeline of the paper (§3.3, Inference) with VI-Net's test-time conventions
(docs/conventions.md#points-and-normalisation):
  points centred at their centroid -> t/s network -> t_hat, s_hat (absolute, metres)
  -> p' = (p - t_hat) / ||s_hat|| -> rotation network -> NOCS O (M, 3)
  -> R from anchors A ~ R O by Umeyama inside RANSAC.
Everything after point sampling is one jitted, batched function.

  predictor = Predictor.from_checkpoint("workdirs/synthetic")
  poses = predictor.predict(rgb, depth, intrinsics, masks, class_ids)
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from sphere_jax.data import sample as sample_lib
from sphere_jax.data.types import Batch, InstanceRecord, Sample, stack
from sphere_jax.geometry import procrustes
from sphere_jax.train import checkpoint as ckpt_lib
from sphere_jax.train import state as state_lib
from sphere_jax.train.step import normalize_for_rotation


class PosePrediction(NamedTuple):
  """Per-instance outputs, leading axis B."""

  rotation: np.ndarray  # (B, 3, 3) object -> camera
  translation: np.ndarray  # (B, 3) metres
  size: np.ndarray  # (B, 3) metric box dimensions
  nocs: np.ndarray  # (B, M, 3) predicted unit NOCS vectors
  inlier_ratio: np.ndarray  # (B,) RANSAC inlier fraction


def _infer(
  params, frozen, batch_stats, batch: Batch, key, *, model_def, num_hypotheses, sample_size
):
  model = state_lib.merge_model(model_def, params, frozen, batch_stats)
  model.eval()
  centroid = jnp.mean(batch.points, axis=1)
  t_rel, size = model.ts(batch.points - centroid[:, None], batch.rgb, batch.category)
  translation = t_rel + centroid
  # ||s_hat|| is clamped so a degenerate size prediction cannot blow the points up.
  safe_size = jnp.where(jnp.linalg.norm(size, axis=-1, keepdims=True) > 1e-3, size, 1e-3)
  points = normalize_for_rotation(batch.points, translation, safe_size)
  nocs = model.rotation(points, batch.rgb, batch.pixel_index, batch.image, batch.category)
  anchors = jnp.broadcast_to(model.rotation.anchors, nocs.shape)
  solve = functools.partial(
    procrustes.ransac_umeyama, num_hypotheses=num_hypotheses, sample_size=sample_size
  )
  keys = jax.random.split(key, nocs.shape[0])
  _, rotation, _, inliers = jax.vmap(solve)(keys, nocs, anchors)  # A ~ R O
  return PosePrediction(rotation, translation, size, nocs, jnp.mean(inliers, axis=-1))


class Predictor:
  """A trained SpherePose, ready for images. Build it with `from_checkpoint`."""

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
    self._weights = (params, frozen, batch_stats)
    self._infer = jax.jit(
      functools.partial(
        _infer,
        model_def=model_def,
        num_hypotheses=int(config.eval.ransac_hypotheses),
        sample_size=int(config.eval.ransac_sample_size),
      )
    )

  @classmethod
  def from_checkpoint(
    cls,
    workdir: str,
    *,
    step: int | None = None,
    config: ml_collections.ConfigDict | None = None,
    seed: int = 0,
  ):
    """Loads the model of a training workdir (its config.json and a checkpoint).

    Args:
      workdir: a directory written by `train.py`.
      step: which checkpoint (default: the latest).
      config: build this config's model instead of the workdir's (it must match the
        checkpoint; a mismatch raises ValueError naming the checkpoint).
    """
    config = ckpt_lib.read_config(workdir) if config is None else config
    # The frozen DINOv2 comes from the checkpoint (TrainState.frozen), not the .pth the run was
    # trained from: a copied workdir evaluates without it.
    model = state_lib.build_model(config, pretrained=False)
    model_def, state, _ = state_lib.create_train_state(config, model)
    sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    checkpointer = ckpt_lib.Checkpointer(f"{workdir}/checkpoints", every=1, keep=1, with_data=False)
    try:
      restored = checkpointer.restore(ckpt_lib.abstract_like(state, sharding), step=step)
    finally:
      checkpointer.close()
    return cls(config, model_def, restored.params, restored.frozen, restored.batch_stats, seed=seed)

  def predict_batch(self, batch: Batch, key=None) -> PosePrediction:
    """Poses for a full batch of samples (any B; each distinct B compiles once)."""
    key = jax.random.PRNGKey(self.seed) if key is None else key
    return jax.device_get(self._infer(*self._weights, batch, key))

  def predict_samples(self, samples: list[Sample]) -> PosePrediction:
    """Poses for any number of samples, run in fixed-size (padded) batches."""
    if not samples:
      raise ValueError("predict_samples: no samples")
    pad = sample_lib.empty_sample(len(samples[0].points), samples[0].image.shape[0])
    outputs = []
    for start in range(0, len(samples), self.batch_size):
      chunk = samples[start : start + self.batch_size]
      chunk = chunk + [pad] * (self.batch_size - len(chunk))
      key = jax.random.fold_in(jax.random.PRNGKey(self.seed), start)
      outputs.append(self.predict_batch(stack(chunk), key))
    merged = PosePrediction(*(np.concatenate(f) for f in zip(*outputs)))
    return PosePrediction(*(f[: len(samples)] for f in merged))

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
      class_ids: (K,) 0-based class indices, in 0..config.model.num_classes - 1.
      symmetric: optional (K,) bool.
      depth_scale: metres per depth unit: 0.001 for raw uint16 millimetre PNGs. A masked depth
        whose median is above MAX_MEDIAN_DEPTH metres is refused as unscaled millimetres.
    Returns:
      one entry per mask: a PosePrediction without batch axis, or None when the mask has 16
      valid depth pixels or fewer.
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
      num_classes=int(self.config.model.num_classes),
      depth_scale=depth_scale,
    )
    samples, slots = [], []
    for j, mask in enumerate(masks):
      ys, xs = np.nonzero(mask)
      if ys.size == 0:
        slots.append(None)
        continue
      record = InstanceRecord(
        source="<predict>",
        rgb=rgb,
        depth=depth,
        mask=mask,
        intrinsics=intrinsics,
        bbox=np.array([ys.min(), xs.min(), ys.max() + 1, xs.max() + 1], np.int32),
        category=int(class_ids[j]),
        rotation=np.eye(3, dtype=np.float32),
        translation=np.zeros(3, np.float32),
        size=np.zeros(3, np.float32),
        symmetric=bool(symmetric[j]),
        handle_visible=True,
      )
      s = sample_lib.sample_for_test(
        record, self.config.data.num_points, self.config.model.crop_size, self.seed, j
      )
      slots.append(None if s is None else len(samples))
      if s is not None:
        samples.append(s)
    if not samples:
      return [None] * len(slots)
    out = self.predict_samples(samples)
    return [None if i is None else PosePrediction(*(f[i] for f in out)) for i in slots]


# A masked depth whose median is above this many metres is not metric: raw uint16 millimetres
# (an object at 0.5 m reads 500). NOCS, REAL275 and HouseCat6D objects lie within ~0.3-5 m.
MAX_MEDIAN_DEPTH = 20.0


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
  with np.errstate(invalid="ignore", over="ignore"):
    depth = depth.astype(np.float32) * np.float32(depth_scale)
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0))  # invalid -> 0
  measured = depth[np.any(masks, axis=0) & (depth > 0)]
  if measured.size and np.median(measured) > MAX_MEDIAN_DEPTH:
    raise ValueError(
      f"depth looks like millimetres: its median under the masks is {np.median(measured):.0f} m "
      f"(> {MAX_MEDIAN_DEPTH:.0f} m); divide it by 1000 or pass depth_scale=0.001"
    )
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


def pose_matrices(pred: PosePrediction) -> tuple[np.ndarray, np.ndarray]:
  """The result-pickle encoding: RTs (B, 4, 4) with 3x3 = R ||s||, and scales s / ||s||."""
  norm = np.linalg.norm(pred.size, axis=-1, keepdims=True)
  norm = np.where(norm > 0, norm, 1.0)
  rts = np.tile(np.eye(4, dtype=np.float32), (len(pred.size), 1, 1))
  rts[:, :3, :3] = pred.rotation * norm[:, :, None]
  rts[:, :3, 3] = pred.translation
  return rts, (pred.size / norm).astype(np.float32)
