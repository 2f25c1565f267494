"""Neighbourhoods as packed (centre, neighbour) pairs, pooled with segment ops.

Two neighbourhoods: ball query (`ball_query_pairs`, the predecessors' CUDA kernel) and k
nearest neighbours (`knn_pairs`, the grouping of the paper's text). Ball query first:

The dense PointNet++ path (`pointops.ball_query` + `pointops.group` + max over the k axis) keeps
a padded (S, k) table: a centre with c < k hits repeats its first hit k - c + 1 times, and a
centre with no hit holds index 0 in every slot (the CUDA output buffer is zero-initialised,
`ball_query.cpp` / `ball_query_gpu.cu` in JiehongLin/VI-Net `lib/pointnet2/_ext_src/src/`).
Here each neighbourhood is exact instead: the first min(c, k) hits in index order, each once,
as pairs in a static capacity of S * k slots (slot s * k + j is centre s's j-th hit; slots past
a centre's last hit are unused). Pooling is `jax.ops.segment_max` over the pairs' centre ids.

Equality with the dense path, including the predecessor's semantics:
* max-pooling: the padded copies repeat a member of the neighbourhood, so the dense max over k
  equals the segment max over the exact pairs;
* an empty ball keeps the predecessor's pair (centre, point 0), so no segment is empty and no
  -inf appears (segment_max of an empty segment is -inf);
* BatchNorm inside the grouped MLP sees the dense table's rows, copies included: `weight` is each
  pair's multiplicity in that table (k - c + 1 for the first hit of a short ball, k for the
  pair of an empty ball, 0 for unused slots), so weighted batch statistics equal the dense ones.

Unused slots carry centre id S (out of range: segment ops drop them) and neighbour 0 (a valid
gather, so every computed value is finite). Plain jnp over one example; callers vmap.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from sphere_jax.geometry import pointops


class PointPairs(NamedTuple):
  """Packed neighbourhoods of S centres in S * k slots (P = S * k).

  centre: (P,) int32 segment id of each pair; S marks an unused slot.
  neighbour: (P,) int32 index into the N points; 0 in unused slots.
  weight: (P,) float32 the pair's multiplicity in the dense padded table; 0 in unused slots.
  """

  centre: jax.Array
  neighbour: jax.Array
  weight: jax.Array


def ball_query_pairs(sq_dists: jax.Array, radius: float, k: int) -> PointPairs:
  """Exact ball-query neighbourhoods (the first k hits, d^2 < r^2 strict) as packed pairs.

  Args:
    sq_dists: (S, N) squared distances from S centres to N points.
    radius: ball radius.
    k: the most neighbours kept per centre, a static int >= 1.

  Returns:
    PointPairs with P = S * k; see the module docstring for the layout.
  """
  padded = pointops.ball_query_from_sq_dists(sq_dists, radius, k)  # (S, k), validates arguments
  s = sq_dists.shape[0]
  r2 = jnp.square(jnp.asarray(radius, sq_dists.dtype))
  hits = jnp.minimum(jnp.sum(sq_dists < r2, axis=1, dtype=jnp.int32), k)  # (S,)
  members = jnp.maximum(hits, 1)  # an empty ball keeps its one (centre, 0) pair
  slot = jnp.arange(k, dtype=jnp.int32)
  used = slot[None, :] < members[:, None]  # (S, k)
  weight = jnp.where(slot[None, :] == 0, (k - members + 1)[:, None], 1) * used
  centre = jnp.where(used, jnp.arange(s, dtype=jnp.int32)[:, None], s)
  neighbour = jnp.where(used, padded, 0)
  return PointPairs(
    centre.reshape(-1), neighbour.reshape(-1), weight.reshape(-1).astype(jnp.float32)
  )


def knn_pairs(idx: jax.Array) -> PointPairs:
  """k-nearest-neighbour neighbourhoods as packed pairs.

  A kNN neighbourhood always holds exactly k distinct points (k <= N), so no slot is unused,
  no pair is repeated and every weight is 1: the pairs are the dense (S, k) table's rows in
  order (slot s * k + j is centre s's j-th nearest), centre ids sorted.

  Args:
    idx: (S, k) int indices of each centre's k nearest points (`pointops.knn_from_sq_dists`).

  Returns:
    PointPairs with P = S * k.
  """
  if idx.ndim != 2:
    raise ValueError(f"segment_groups.knn_pairs: `idx` must be (S, k), got {idx.shape}")
  s, k = idx.shape
  centre = jnp.repeat(jnp.arange(s, dtype=jnp.int32), k)
  return PointPairs(centre, idx.reshape(-1).astype(jnp.int32), jnp.ones((s * k,), jnp.float32))


def neighbourhood_sizes(pairs: PointPairs, num_centres: int) -> jax.Array:
  """(S,) int32 number of distinct pairs per centre (segment_sum of the used slots)."""
  used = (pairs.centre < num_centres).astype(jnp.int32)
  return jax.ops.segment_sum(used, pairs.centre, num_segments=num_centres)


def segment_max_pool(
  values: jax.Array, pairs: PointPairs, num_centres: int, *, sorted_centres: bool = False
) -> jax.Array:
  """Max over each centre's pairs.

  Args:
    values: (P, C) per-pair values (unused slots are dropped whatever they hold).
    pairs: from `ball_query_pairs` or `knn_pairs`, P = num_centres * k.
    num_centres: S, static.
    sorted_centres: the centre ids do not decrease (`knn_pairs`; not `ball_query_pairs`, whose
      unused slots carry id S between the centres): passed to XLA as `indices_are_sorted`.

  Returns:
    (S, C). Every centre has at least one pair, so no -inf. Gradient: to the maximal pair;
    tied maxima split it equally (as `jnp.max` does over the dense copies, so the gradient
    reaching each point's features is the same in both paths).
  """
  if values.ndim != 2 or values.shape[0] != pairs.centre.shape[0]:
    raise ValueError(
      f"segment_groups.segment_max_pool: values must be (P={pairs.centre.shape[0]}, C), got "
      f"{values.shape}"
    )
  return jax.ops.segment_max(
    values, pairs.centre, num_segments=num_centres, indices_are_sorted=sorted_centres
  )
