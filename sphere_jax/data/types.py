"""Typed containers that cross module boundaries: one instance, and a batch of them.

`Sample` holds NumPy arrays for one object instance (what `data.sample` produces and
`data.pipeline` batches); `Batch` is the same fields with a leading batch axis, as NumPy or
jax arrays. Both are NamedTuples, so they are pytrees that `jax.jit` and `jax.device_put`
take as they are.
"""

from typing import NamedTuple

import numpy as np


class Sample(NamedTuple):
  """One object instance, camera frame, metres. N = number of points, S = crop size."""

  points: np.ndarray  # (N, 3) float32: back-projected masked depth, camera frame, metres
  rgb: np.ndarray  # (N, 3) float32 in [0, 1]: colour of each point's pixel
  pixel_index: np.ndarray  # (N,) int32: flat index row * S + col into the S x S crop
  image: np.ndarray  # (S, S, 3) uint8 RGB: the square crop resized to S x S
  category: np.ndarray  # () int32, 0-based class id
  rotation: np.ndarray  # (3, 3) float32: object -> camera (ground truth, or identity at test)
  translation: np.ndarray  # (3,) float32 metres
  size: np.ndarray  # (3,) float32: metric box dimensions (metres)
  symmetric: np.ndarray  # () bool: y-axis symmetric category
  handle_visible: np.ndarray  # () bool: mug handle visible (True for other classes)


class Batch(NamedTuple):
  """A batch of instances: every field of `Sample` with a leading batch axis B."""

  points: np.ndarray  # (B, N, 3)
  rgb: np.ndarray  # (B, N, 3)
  pixel_index: np.ndarray  # (B, N)
  image: np.ndarray  # (B, S, S, 3) uint8
  category: np.ndarray  # (B,)
  rotation: np.ndarray  # (B, 3, 3)
  translation: np.ndarray  # (B, 3)
  size: np.ndarray  # (B, 3)
  symmetric: np.ndarray  # (B,)
  handle_visible: np.ndarray  # (B,)


def stack(samples: list[Sample]) -> Batch:
  """Stacks samples along a new leading axis."""
  return Batch(*(np.stack(field) for field in zip(*samples)))
