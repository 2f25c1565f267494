"""PointNet++ point operations in plain jnp, one point cloud at a time.

These replace the CUDA ops of the PointNet++ code that VI-Net, DPDN and AG-Pose ship
(`lib/pointnet2/_ext_src/src/*.cu` in JiehongLin/VI-Net, `model/pointnet2/_ext_src/src/*.cu` in
Leeiieeo/AG-Pose and JiehongLin/Self-DPDN) with the same index semantics, so weights and
behaviour carry over:

* farthest point sampling starts at index 0 and, optionally, skips points with squared norm
  <= 1e-3: AG-Pose's and DPDN's kernel keep `if (mag <= 1e-3) continue;`, VI-Net's has it
  commented out, so each network picks the rule of the code it comes from (config
  `model.pointnet2.fps_skip_origin`, `model.tsnet.fps_skip_origin`);
* ball query takes the first k points in index order with d^2 < r^2 (strict), pads with the
  first hit, and returns index 0 everywhere when there is no hit;
* k nearest neighbours (the grouping of the paper's text: "the kNN operation employed in the
  grouping and interpolation processes") take the k smallest distances, equal distances in
  index order; no radius, no padding;
* 3-NN interpolation weights by 1 / (d + 1e-8) with Euclidean d, normalised to sum 1.

Everything is brute force over dense distance matrices (about 2k points per object: brute force
beats trees on accelerators). Static sizes (`n`, `k`) are Python ints. Callers `jax.vmap` over the
batch.

Pooling. PointNet++ max-pools the grouped neighbours of each centre. Because ball query pads a
short neighbourhood with copies of its first hit, a plain `max` over the fixed k axis already
equals the max over the true, variable-size neighbourhood (and never sees a non-neighbour), so
the dense path needs no mask. `segment_groups` holds the other path: exact (centre, neighbour)
pairs pooled with `jax.ops.segment_max` (a scatter), with the same results.
"""

import jax
import jax.numpy as jnp
from jax import lax

from sphere_jax.geometry.safe_norm import safe_sqrt

# AG-Pose's / DPDN's CUDA FPS never selects points this close to the origin (squared norm).
FPS_SKIP_SQ_NORM = 1e-3
# Added to 3-NN distances before taking reciprocals, as the reference FP module does.
INTERPOLATION_EPS = 1e-8


def _check_points(name: str, arg: str, x: jax.Array) -> None:
  if x.ndim != 2 or x.shape[-1] != 3:
    raise ValueError(f"pointops.{name}: `{arg}` must have shape (N, 3), got {x.shape}")


def pairwise_sq_dists(x: jax.Array, y: jax.Array) -> jax.Array:
  """Squared Euclidean distances between two point sets.

  Computed as |x|^2 + |y|^2 - 2 x.y (one matmul) and clamped at 0, since cancellation can make
  the expansion slightly negative for coincident points. The matmul runs at HIGHEST precision:
  at DEFAULT precision XLA may use TF32 on NVIDIA GPUs (about 1e-3 relative error), which on
  |x|^2 ~ 0.25 would swamp the 1e-4 squared radius of the first ball query.

  Args:
    x: (N, 3) points.
    y: (K, 3) points.

  Returns:
    (N, K) squared distances, >= 0.
  """
  _check_points("pairwise_sq_dists", "x", x)
  _check_points("pairwise_sq_dists", "y", y)
  xx = jnp.sum(x * x, axis=-1)
  yy = jnp.sum(y * y, axis=-1)
  xy = jnp.matmul(x, y.T, precision=lax.Precision.HIGHEST)
  return jnp.maximum(xx[:, None] + yy[None, :] - 2.0 * xy, 0.0)


def farthest_point_sample(
  points: jax.Array, n: int, *, skip_sq_norm: float | None = FPS_SKIP_SQ_NORM
) -> jax.Array:
  """Farthest point sampling with the PointNet++ CUDA semantics.

  Index 0 is always the first sample. Each following sample is the point that maximises the
  distance to the samples chosen so far (a running minimum over iterations). Ties go to the
  lowest index (`argmax`), which makes the result deterministic; the CUDA kernel's tree
  reduction breaks ties by thread order instead. Points with squared norm <= `skip_sq_norm`
  are never chosen after the first sample, as in the kernel; if every point is skipped, the
  kernel's fallback index 0 is repeated. Not differentiable (integer output).

  Args:
    points: (N, 3) points.
    n: number of samples, a static int in [1, N].
    skip_sq_norm: the kernel's skip threshold; None disables the skip.

  Returns:
    (n,) int32 indices into `points`.
  """
  _check_points("farthest_point_sample", "points", points)
  num = points.shape[0]
  if not 1 <= n <= num:
    raise ValueError(f"pointops.farthest_point_sample: n={n} must be in [1, N={num}]")
  if skip_sq_norm is None:
    eligible = jnp.ones((num,), bool)
  else:
    eligible = jnp.sum(points * points, axis=-1) > skip_sq_norm

  # Distances on planar coordinates (three contiguous N-vectors): on (N, 3) rows XLA:CPU reduces
  # over a minor axis of 3, an order of magnitude slower for the same indices
  # (docs/performance.md, "Measured choices inside the code").
  px, py, pz = points.T

  def step(carry, _):
    min_d2, last = carry  # last: (3,) coordinates of the latest sample
    # Direct differences, as the kernel: exact 0 for the chosen points themselves.
    d2 = jnp.square(px - last[0]) + jnp.square(py - last[1]) + jnp.square(pz - last[2])
    min_d2 = jnp.minimum(min_d2, d2)
    nxt = jnp.argmax(jnp.where(eligible, min_d2, -1.0)).astype(jnp.int32)
    return (min_d2, points[nxt]), nxt

  # The reference's loop as a scan that emits each index: no carried index buffer and no
  # scatter into it. (Under jax 0.12.1 a vmapped loop of any form fails on a batch sharded over
  # an Explicit mesh axis; the project's Auto mesh is fine.)
  init = (jnp.full((num,), jnp.inf, points.dtype), points[0])
  _, rest = lax.scan(step, init, length=n - 1)
  return jnp.concatenate([jnp.zeros((1,), jnp.int32), rest])


def ball_query_from_sq_dists(sq_dists: jax.Array, radius: float, k: int) -> jax.Array:
  """Ball query on precomputed squared distances (lets several radii share one matrix).

  The j-th hit of a row (0-based) is the first index where the running hit count reaches j + 1,
  found by binary search in the (non-decreasing) cumulative count. This is linear in N and
  sort-free. The search runs as a rolled loop (`searchsorted(method='scan')`): it compiles in
  about half the time of the unrolled search and runs as fast, and faster than a top-k over the
  hit indices or searchsorted's other methods, all with equal indices (docs/performance.md,
  "Measured choices inside the code"). Slots beyond the number of hits come out as N
  and are replaced by the first hit, or by 0 when there is no hit (the CUDA buffer is
  zero-initialised).

  Args:
    sq_dists: (S, N) squared distances from S centres to N points.
    radius: ball radius; a point is inside when d^2 < radius^2 (strict).
    k: neighbours per centre, a static int >= 1 (k > N is allowed: padding, as in CUDA).

  Returns:
    (S, k) int32 indices into the N points, hits in ascending index order.
  """
  if sq_dists.ndim != 2:
    raise ValueError(f"pointops.ball_query: `sq_dists` must be (S, N), got {sq_dists.shape}")
  num = sq_dists.shape[1]
  if k < 1:
    raise ValueError(f"pointops.ball_query: k={k} must be >= 1")
  if radius <= 0:
    raise ValueError(f"pointops.ball_query: radius must be positive, got {radius}")
  # radius^2 rounded in the working dtype, as the kernel's float `radius * radius`.
  r2 = jnp.square(jnp.asarray(radius, sq_dists.dtype))
  count = jnp.cumsum(sq_dists < r2, axis=1, dtype=jnp.int32)  # (S, N) hits so far
  targets = jnp.arange(1, k + 1, dtype=jnp.int32)
  first_reaching = jax.vmap(
    lambda row: jnp.searchsorted(row, targets, side="left", method="scan")
  )
  idx = first_reaching(count).astype(jnp.int32)  # N where the row has fewer hits
  idx = jnp.where(idx == num, idx[:, :1], idx)  # pad with the first hit
  return jnp.where(idx == num, 0, idx)  # no hit at all: index 0


def ball_query(points: jax.Array, centers: jax.Array, radius: float, k: int) -> jax.Array:
  """First k points (in index order) within `radius` of each centre, PointNet++ semantics.

  Args:
    points: (N, 3) points.
    centers: (S, 3) query centres.
    radius: ball radius (strict d^2 < radius^2).
    k: neighbours per centre, a static int >= 1.

  Returns:
    (S, k) int32 indices into `points`; see `ball_query_from_sq_dists` for the padding.
  """
  _check_points("ball_query", "points", points)
  _check_points("ball_query", "centers", centers)
  return ball_query_from_sq_dists(pairwise_sq_dists(centers, points), radius, k)


def knn_from_sq_dists(sq_dists: jax.Array, k: int) -> jax.Array:
  """k nearest neighbours on precomputed squared distances (lets several k share one matrix).

  Ties: equal distances keep index order (`lax.top_k` is stable), so the k nearest of a row
  are its first k in the order (distance, index), and the k1 nearest are a prefix of the k2
  nearest for k1 < k2: one call with the largest k serves every scale of a level.

  Args:
    sq_dists: (S, N) squared distances from S centres to N points.
    k: neighbours per centre, a static int in [1, N] (unlike a ball, no padding exists).

  Returns:
    (S, k) int32 indices into the N points, nearest first.
  """
  if sq_dists.ndim != 2:
    raise ValueError(f"pointops.knn: `sq_dists` must be (S, N), got {sq_dists.shape}")
  num = sq_dists.shape[1]
  if not 1 <= k <= num:
    raise ValueError(f"pointops.knn: k={k} must be in [1, N={num}]")
  _, idx = lax.top_k(-sq_dists, k)
  return idx.astype(jnp.int32)


def knn(points: jax.Array, queries: jax.Array, k: int) -> tuple[jax.Array, jax.Array]:
  """k nearest neighbours by brute force.

  Args:
    points: (N, 3) points.
    queries: (S, 3) query points.
    k: neighbours per query, a static int in [1, N].

  Returns:
    idx: (S, k) int32 indices into `points`, nearest first; equal distances keep index order
      (`lax.top_k` is stable).
    sq_dist: (S, k) their squared distances (from `pairwise_sq_dists`).
  """
  _check_points("knn", "points", points)
  _check_points("knn", "queries", queries)
  sq_dists = pairwise_sq_dists(queries, points)
  idx = knn_from_sq_dists(sq_dists, k)
  return idx, jnp.take_along_axis(sq_dists, idx, axis=1)


def group(values: jax.Array, idx: jax.Array) -> jax.Array:
  """Gathers per-point values at neighbour indices.

  Args:
    values: (N, C) per-point values.
    idx: (S, k) integer indices into the N points.

  Returns:
    (S, k, C) grouped values (NaN for an out-of-range index, never a clamped neighbour); the
    gradient scatters back to `values`.
  """
  if values.ndim != 2 or idx.ndim != 2:
    raise ValueError(
      f"pointops.group: need values (N, C), idx (S, k); got {values.shape}, {idx.shape}"
    )
  return jnp.take(values, idx, axis=0, mode="fill")


def three_nn_interpolate(known: jax.Array, known_feats: jax.Array, unknown: jax.Array) -> jax.Array:
  """Inverse-distance interpolation from the 3 nearest known points (PointNet++ FP).

  The neighbours are chosen on `pairwise_sq_dists`; their squared distances are then recomputed
  from direct differences, which are exactly 0 for coincident points (as in the CUDA kernel),
  whereas the |x|^2 + |y|^2 - 2xy expansion leaves ~|x|^2 * eps of noise there, and a 1e-4
  distance instead of 0 would blend the neighbours instead of copying the coincident one.
  Weights are 1 / (d + 1e-8) normalised to sum 1, with d the Euclidean distance through a
  gradient-safe sqrt (zero gradient at d = 0, where the true derivative does not exist). The
  reference passes no gradient to positions at all (three_nn has no backward); here positions
  get finite gradients and features get the exact ones.

  Args:
    known: (K, 3) points with features, K >= 3.
    known_feats: (K, C) their features.
    unknown: (U, 3) points to interpolate at.

  Returns:
    (U, C) interpolated features.
  """
  _check_points("three_nn_interpolate", "known", known)
  _check_points("three_nn_interpolate", "unknown", unknown)
  if known.shape[0] < 3 or known_feats.shape[:1] != known.shape[:1] or known_feats.ndim != 2:
    raise ValueError(
      "pointops.three_nn_interpolate: need known (K >= 3, 3) and known_feats (K, C); got "
      f"{known.shape}, {known_feats.shape}"
    )
  idx, _ = knn(known, unknown, 3)
  d2 = jnp.sum(jnp.square(unknown[:, None, :] - known[idx]), axis=-1)  # (U, 3)
  # Coincident points are the rule here (the coarse points are a subset of the fine ones), so
  # the safe sqrt is needed for finite gradients, not just for NaN hygiene.
  recip = 1.0 / (safe_sqrt(d2) + INTERPOLATION_EPS)
  weights = recip / jnp.sum(recip, axis=-1, keepdims=True)
  return jnp.einsum("uj,ujc->uc", weights, group(known_feats, idx))
