"""The whole inference path as a function of the model: t/s net, rotation net, RANSAC-Umeyama.

Paper §3.3 (Inference) with VI-Net's test-time conventions (JiehongLin/VI-Net
`utils/solver.py` `test_func`): the t/s network sees the points centred at their centroid and
gives t_hat (relative to it) and s_hat; the rotation network sees (p - t_hat) / ||s_hat||; the
rotation is the RANSAC-Umeyama fit of the anchors A to the predicted NOCS O (A ~ R O). Plain
jnp over a batch, one jax.random key per instance from its own seed; `sphere_jax.inference`
jits it and `sphere_jax.export` serialises it.
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sphere_jax.geometry import procrustes
from sphere_jax.models.nocs_frame import normalize_for_rotation


class PosePrediction(NamedTuple):
  """Per-instance outputs, leading axis B."""

  rotation: np.ndarray  # (B, 3, 3) object -> camera
  translation: np.ndarray  # (B, 3) metres
  size: np.ndarray  # (B, 3) metric box dimensions
  nocs: np.ndarray  # (B, M, 3) predicted unit NOCS vectors
  inlier_ratio: np.ndarray  # (B,) RANSAC inlier fraction


def rotation_input(model, points, rgb, category) -> tuple[jax.Array, jax.Array, jax.Array]:
  """(normalised points (B, N, 3), translation (B, 3), size (B, 3)): the t/s net's estimate
  and the rotation network's input p' = (p - t_hat) / ||s_hat||."""
  centroid = jnp.mean(points, axis=1)
  t_rel, size = model.ts(points - centroid[:, None], rgb, category)
  translation = t_rel + centroid
  # ||s_hat|| is clamped so a degenerate size prediction cannot blow the points up.
  safe_size = jnp.where(jnp.linalg.norm(size, axis=-1, keepdims=True) > 1e-3, size, 1e-3)
  return normalize_for_rotation(points, translation, safe_size), translation, size


def solve_rotations(nocs, anchors, seed, *, num_hypotheses, sample_size):
  """(rotation (B, 3, 3), inliers (B, M)): RANSAC-Umeyama of A ~ R O, one key per seed."""
  anchors = jnp.broadcast_to(anchors, nocs.shape)
  solve = functools.partial(
    procrustes.ransac_umeyama, num_hypotheses=num_hypotheses, sample_size=sample_size
  )
  keys = jax.vmap(jax.random.PRNGKey)(seed)  # one key per instance: its own seed
  _, rotation, _, inliers = jax.vmap(solve)(keys, nocs, anchors)  # A ~ R O
  return rotation, inliers


def estimate_poses(
  model, points, rgb, pixel_index, image, category, seed, *, num_hypotheses, sample_size
) -> PosePrediction:
  """The pose of each instance from its sampled arrays; `model` in eval mode (jnp, batched)."""
  normalised, translation, size = rotation_input(model, points, rgb, category)
  nocs = model.rotation(normalised, rgb, pixel_index, image, category)
  rotation, inliers = solve_rotations(
    nocs, model.rotation.anchors, seed, num_hypotheses=num_hypotheses, sample_size=sample_size
  )
  return PosePrediction(rotation, translation, size, nocs, jnp.mean(inliers, axis=-1))


def infer(weights, inputs, *, model_def, num_hypotheses, sample_size) -> PosePrediction:
  """`estimate_poses` of the model rebuilt from (params, frozen, batch_stats)."""
  # Imported here (once, at trace time): this module must not import Flax, so that an
  # exported model (`inference.load_exported`) starts without paying for it.
  from sphere_jax.models import functional

  model = functional.merge_model(model_def, *weights)
  model.eval()
  return estimate_poses(model, *inputs, num_hypotheses=num_hypotheses, sample_size=sample_size)
