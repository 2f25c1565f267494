"""HP-PPF point features (SecondPose, CVPR 2024), plain jnp over one point cloud.

The paper's point-feature ablation tries HP-PPF in place of ColorPointNet++: "HP-PPF samples
300 points from 2048 observed points to estimate point-wise normal vectors". What it computes,
from SecondPose `model/VI_Net_geodino.py` (`cal_normal`, `calc_ppf`, `calc_ppf_gpu`,
`hierachical_knn_query_list`):

1. The first 300 of the (randomly ordered) sampled points, `pts[:, :300]`.
2. A normal per point from its 10 nearest neighbours (itself included): Open3D's
   `estimate_normals(KDTreeSearchParamHybrid(radius=4, max_nn=10))`, whose radius 4 never binds
   on normalised points, i.e. the eigenvector of the smallest eigenvalue of the neighbours'
   covariance.
3. Hierarchical kNN rings over the 300 points: neighbours of rank [0, 10), [10, 20), [20, 40),
   [40, 80), [80, 160), [160, 300) (the first ring holds the point itself).
4. For each pair (p_i, p_j) with d = p_j - p_i: the point-pair feature
   (|d|, angle(n_i, d), angle(n_j, d), angle(n_i, n_j)), angles as atan2(|a x b|, a . b) / pi;
   averaged over each ring: 4 numbers per ring, 24 per point.

Two choices are ours, both because the rotation network's features must be SO(3)-invariant
functions of the normalised points alone:
* Normal signs: SecondPose orients them towards the camera (`orient_normals_towards_camera_
  location`), which the rotation network does not see; here each normal points away from the
  object centre (n . p >= 0, p centred by the translation estimate). For the visible surface of
  a roughly convex object both agree. Either sign rule is rotation-equivariant when the
  reference point rotates with the object; only the centre is available here.
* Features at all N points: SecondPose projects only the 300 sampled points' features onto its
  sphere; SpherePose concatenates every point feature before projection, so the 300 points'
  features are carried to all N points by PointNet++'s 3-NN inverse-distance interpolation.

Gradients: the features are parameter-free functions of the input points, which are data, so
`hp_ppf` stops gradients at its input; the eigen-decomposition (whose gradient is undefined
at repeated eigenvalues) is never differentiated.
"""

import jax
import jax.numpy as jnp

from sphere_jax.geometry import pointops

# SecondPose `model/VI_Net_geodino.py`: `self.ppf_nn`, `max_nn=10`, `pts[:, :300, :]`.
RINGS = (10, 20, 40, 80, 160, 300)
NORMAL_NEIGHBORS = 10
NUM_POINTS = 300


def estimate_normals(points: jax.Array, k: int = NORMAL_NEIGHBORS) -> jax.Array:
  """Unit normals from the k nearest neighbours, pointing away from the origin.

  Args:
    points: (P, 3) points, centred on the object (the origin is its centre).
    k: neighbours per point, itself included (Open3D's max_nn).

  Returns:
    (P, 3) unit normals with n . p >= 0 (a degenerate neighbourhood, e.g. all points equal,
    still gives a finite unit vector).
  """
  idx, _ = pointops.knn(points, points, k)
  nbrs = points[idx]  # (P, k, 3)
  centred = nbrs - jnp.mean(nbrs, axis=1, keepdims=True)
  cov = jnp.einsum("pki,pkj->pij", centred, centred) / k
  _, vecs = jnp.linalg.eigh(cov)  # ascending eigenvalues
  normals = vecs[:, :, 0]
  sign = jnp.where(jnp.sum(normals * points, axis=-1) < 0, -1.0, 1.0)
  return normals * sign[:, None].astype(normals.dtype)


def _angle(a: jax.Array, b: jax.Array) -> jax.Array:
  """Angle between vectors in [0, 1] (radians / pi), atan2(|a x b|, a . b); 0 for a zero vector."""
  cross = jnp.linalg.norm(jnp.cross(a, b), axis=-1)
  return jnp.arctan2(cross, jnp.sum(a * b, axis=-1)) / jnp.pi


def point_pair_features(
  points: jax.Array, normals: jax.Array, rings: tuple[int, ...] = RINGS
) -> jax.Array:
  """Ring-averaged point-pair features of every point.

  Args:
    points: (P, 3) points.
    normals: (P, 3) their unit normals.
    rings: increasing neighbour ranks ending each ring; rings[-1] <= P.

  Returns:
    (P, 4 * len(rings)): per ring, the means of (|d|, angle(n_i, d), angle(n_j, d),
    angle(n_i, n_j)) over its neighbours j, rings in order.
  """
  num = points.shape[0]
  if list(rings) != sorted(set(rings)) or rings[0] < 1 or rings[-1] > num:
    raise ValueError(f"ppf rings {tuple(rings)} must increase from >= 1 to <= P = {num}")
  idx, _ = pointops.knn(points, points, rings[-1])  # (P, K) nearest first
  d = points[idx] - points[:, None, :]  # (P, K, 3)
  ni = jnp.broadcast_to(normals[:, None, :], d.shape)
  nj = normals[idx]
  pair = jnp.stack(
    [jnp.linalg.norm(d, axis=-1), _angle(ni, d), _angle(nj, d), _angle(ni, nj)], axis=-1
  )  # (P, K, 4)
  bounds = (0, *rings)
  means = [jnp.mean(pair[:, lo:hi], axis=1) for lo, hi in zip(bounds[:-1], bounds[1:])]
  return jnp.concatenate(means, axis=-1)


def hp_ppf(
  points: jax.Array,
  num_points: int = NUM_POINTS,
  normal_neighbors: int = NORMAL_NEIGHBORS,
  rings: tuple[int, ...] = RINGS,
) -> jax.Array:
  """HP-PPF features of every point of one cloud.

  Args:
    points: (N, 3) normalised points (p - t) / ||s||, in random order (the first `num_points`
      are the sample, as SecondPose's `pts[:, :300]`).
    num_points: how many points get normals and PPFs (capped at N).
    normal_neighbors: neighbours per normal.
    rings: kNN ring ends (rings[-1] <= the sample size).

  Returns:
    (N, 4 * len(rings)) features, SO(3)-invariant: rotating `points` about the origin leaves
    them unchanged. No gradient flows to `points`.
  """
  points = jax.lax.stop_gradient(points)
  sample = points[: min(num_points, points.shape[0])]
  if rings[-1] > sample.shape[0]:
    raise ValueError(
      f"config.model.ppf.rings ends at {rings[-1]} neighbours but only {sample.shape[0]} points "
      "are sampled (model.ppf.num_points, data.num_points)"
    )
  normals = estimate_normals(sample, normal_neighbors)
  feats = point_pair_features(sample, normals, rings)
  return pointops.three_nn_interpolate(sample, feats, points)
