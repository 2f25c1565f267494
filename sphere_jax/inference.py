"""Inference: RGB-D image + instance masks -> per-instance rotation, translation and size.

The pipeline of the paper (§3.4) with VI-Net's test-time conventions (predecessors §1.2):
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
    model = state_lib.build_model(config)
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
  ) -> list[PosePrediction | None]:
    """Poses of the masked instances of one RGB-D image.

    Args:
      rgb: (H, W, 3) uint8 RGB. depth: (H, W) float metres (0 = invalid).
      intrinsics: (fx, fy, cx, cy). masks: (K, H, W) bool. class_ids: (K,) 0-based.
    Returns:
      one entry per mask: a PosePrediction without batch axis, or None when the mask has 16
      valid depth pixels or fewer.
    """
    rgb, depth, masks = np.asarray(rgb), np.asarray(depth, np.float32), np.asarray(masks, bool)
    if rgb.ndim != 3 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
      raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if depth.shape != rgb.shape[:2] or masks.shape[1:] != rgb.shape[:2]:
      raise ValueError(
        f"depth {depth.shape} and masks {masks.shape} must match the image {rgb.shape[:2]}"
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
        intrinsics=np.asarray(intrinsics, np.float32),
        bbox=np.array([ys.min(), xs.min(), ys.max() + 1, xs.max() + 1], np.int32),
        category=int(class_ids[j]),
        rotation=np.eye(3, dtype=np.float32),
        translation=np.zeros(3, np.float32),
        size=np.zeros(3, np.float32),
        symmetric=bool(symmetric[j]) if symmetric is not None else False,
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


def pose_matrices(pred: PosePrediction) -> tuple[np.ndarray, np.ndarray]:
  """The result-pickle encoding: RTs (B, 4, 4) with 3x3 = R ||s||, and scales s / ||s||."""
  norm = np.linalg.norm(pred.size, axis=-1, keepdims=True)
  norm = np.where(norm > 0, norm, 1.0)
  rts = np.tile(np.eye(4, dtype=np.float32), (len(pred.size), 1, 1))
  rts[:, :3, :3] = pred.rotation * norm[:, :, None]
  rts[:, :3, 3] = pred.translation
  return rts, (pred.size / norm).astype(np.float32)
