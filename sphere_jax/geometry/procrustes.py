"""Umeyama similarity fit with a gradient that is exact at repeated singular values; RANSAC.

SpherePose solves the rotation at inference by "the Umeyama algorithm with RANSAC" over the
anchor <-> NOCS pairs (paper Sec. 3.2); the candidate utility is NOCS / SPD
`estimateSimilarityTransform` (docs/conventions.md#rotation-solve). There src = predicted NOCS
O (M, 3) and dst = anchors A (M, 3), since A = R O_gt.

Why a custom VJP: the backward of `jnp.linalg.svd` divides by s_i^2 - s_j^2, so the gradient of a
rotation built from it is NaN whenever two singular values coincide, which is exactly the case for
the identity rotation (H = I) and for any isotropic or axially symmetric covariance
(https://github.com/jax-ml/jax/issues/2311). The rotation itself is smooth there, so we give it a
`jax.custom_vjp` whose backward only ever divides by s'_i + s'_j (derivation in
`_special_procrustes_bwd`).

All functions act on ONE problem; callers `jax.vmap` over a batch. Static sizes (numbers of
points, hypotheses, samples) are Python ints.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

# Backward clamp (relative to the largest singular value) for s'_i + s'_j. The only way that sum
# reaches 0 is the genuinely non-unique case (see `_special_procrustes_bwd`).
_BACKWARD_RTOL = 1e-6
# A RANSAC hypothesis whose cross-covariance has s_2 <= _RANK_RTOL * s_1 (duplicate or collinear
# samples) does not determine a rotation; it is marked invalid and loses to every valid one.
_RANK_RTOL = 1e-4
# Point spread (RMS distance to the weighted centroid) below this many ulps of the coordinates'
# magnitude is rounding noise, not geometry: such a point set has no scale.
_SPREAD_ULPS = 64.0


class Similarity(NamedTuple):
  """dst ~ scale * rotation @ src + translation."""

  scale: jax.Array  # ()
  rotation: jax.Array  # (3, 3), in SO(3)
  translation: jax.Array  # (3,)


class RansacResult(NamedTuple):
  """A similarity fitted on the RANSAC inliers, and those inliers."""

  scale: jax.Array  # ()
  rotation: jax.Array  # (3, 3)
  translation: jax.Array  # (3,)
  inliers: jax.Array  # (N,) bool; all False when no hypothesis had an inlier


def _det3(m: jax.Array) -> jax.Array:
  """Determinant of a (3, 3) matrix as a triple product (no LU, exact sign for orthogonal m)."""
  return jnp.dot(m[:, 0], jnp.cross(m[:, 1], m[:, 2]))


def _proper_svd(h: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
  """h = u @ diag(s) @ v.T with det(u @ v.T) = +1 and s signed: (u (3,3), s (3,), v (3,3)).

  With the ordinary SVD h = U diag(s) V^T and d = sign(det(U V^T)), V' = V diag(1, 1, d) and
  s' = s * (1, 1, d) give the same h, and R = U V'^T is the rotation maximising tr(R^T h): the
  reflection correction of Umeyama (1991) flips the smallest singular direction.
  """
  u, s, vh = jnp.linalg.svd(h)
  d = jnp.where(_det3(u) * _det3(vh) < 0, -1.0, 1.0).astype(h.dtype)
  flip = jnp.stack([jnp.ones_like(d), jnp.ones_like(d), d])
  return u, s * flip, vh.T * flip[None, :]


@jax.custom_vjp
def special_procrustes(h: jax.Array) -> jax.Array:
  """The rotation R in SO(3) maximising tr(R^T h), i.e. the SO(3) polar factor of h.

  For correspondences dst_i ~ R src_i use h = sum_i dst_i src_i^T (centred). The gradient is exact
  at repeated singular values (h = I, h = diag(2, 2, 1), ...); see `_special_procrustes_bwd`.
  Reverse mode only (jax.grad / jax.vjp), as it is a `jax.custom_vjp`.

  Args:
    h: (3, 3) cross-covariance.

  Returns:
    (3, 3) rotation matrix.
  """
  u, _, v = _proper_svd(h)
  return u @ v.T


def _special_procrustes_fwd(h: jax.Array):
  u, s, v = _proper_svd(h)
  return u @ v.T, (u, s, v)


def _special_procrustes_bwd(residuals, g: jax.Array) -> tuple[jax.Array]:
  """h_bar = U K V'^T with K_ij = (M_ij - M_ji) / (s'_i + s'_j), M = U^T g V'.

  Derivation. Write h = R P with R = U V'^T and P = V' diag(s') V'^T symmetric. Then
  dh = dR P + R dP and dR = R Omega with Omega skew. The skew part of R^T dh kills dP:
  R^T dh - dh^T R = Omega P + P Omega. In the basis V' (Omega' = V'^T Omega V', X = U^T dh V')
  this reads Omega'_ij (s'_i + s'_j) = X_ij - X_ji, and dR = U Omega' V'^T. Pairing with the
  cotangent g: <g, dR> = <M, Omega'> = sum_ij X_ij (M_ij - M_ji) / (s'_i + s'_j) = <U K V'^T, dh>.
  Only sums of singular values appear, so repeated singular values (the identity rotation) are
  exact, not singular. The diagonal of K is zero (M_ii - M_ii).

  The one genuine singularity: s'_i + s'_j -> 0 happens only for s_2 = s_3 with d = -1 (a
  reflected configuration whose two smallest singular values tie) or s_2 = s_3 = 0 (rank <= 1,
  collinear points). There the rotation is not unique and its true derivative is unbounded. We
  clamp the denominator at _BACKWARD_RTOL * s_1, which caps the gradient at |M| / (1e-6 s_1)
  instead of returning inf / NaN; if h = 0 (s_1 = 0) the gradient is 0.
  """
  u, s, v = residuals
  m = u.T @ g @ v
  denom = jnp.maximum(s[:, None] + s[None, :], _BACKWARD_RTOL * s[0])
  ok = denom > 0  # False only when h == 0; double where keeps that branch NaN-free.
  k = jnp.where(ok, (m - m.T) / jnp.where(ok, denom, 1.0), 0.0)
  return (u @ k @ v.T,)


special_procrustes.defvjp(_special_procrustes_fwd, _special_procrustes_bwd)


def _check_points(src: jax.Array, dst: jax.Array, weights: jax.Array | None) -> None:
  if src.ndim != 2 or src.shape[-1] != 3:
    raise ValueError(f"procrustes: src must have shape (N, 3), got {src.shape}")
  if dst.shape != src.shape:
    raise ValueError(f"procrustes: dst must have the shape of src {src.shape}, got {dst.shape}")
  if src.shape[0] < 1:
    raise ValueError("procrustes: src and dst need at least one point")
  if weights is not None and weights.shape != src.shape[:1]:
    raise ValueError(f"procrustes: weights must have shape ({src.shape[0]},), got {weights.shape}")


def _spread_ok(x: jax.Array, w: jax.Array, var: jax.Array) -> jax.Array:
  """Whether the weighted variance of x is geometry rather than rounding noise."""
  eps = jnp.finfo(x.dtype).eps
  mean_sq = jnp.sum(w * jnp.sum(x * x, axis=-1))
  return var > (_SPREAD_ULPS * eps) ** 2 * mean_sq + jnp.finfo(x.dtype).tiny


def _fit(
  src: jax.Array, dst: jax.Array, weights: jax.Array | None, with_scale: bool
) -> tuple[Similarity, jax.Array]:
  """Weighted Umeyama fit and whether the problem determined it: (Similarity, valid ())."""
  dtype = jnp.result_type(src.dtype, dst.dtype, jnp.float32)
  src, dst = src.astype(dtype), dst.astype(dtype)
  w = jnp.ones(src.shape[:1], dtype) if weights is None else weights.astype(dtype)
  wsum = jnp.sum(w)
  has_weight = wsum > 0
  w = w / jnp.where(has_weight, wsum, 1.0)  # all-zero weights stay zero: no NaN

  src_mean, dst_mean = w @ src, w @ dst
  src_c, dst_c = src - src_mean, dst - dst_mean
  h = (dst_c * w[:, None]).T @ src_c  # (3, 3) = sum_i w_i dst_c,i src_c,i^T
  rotation = special_procrustes(h)

  src_var = jnp.sum(w * jnp.sum(src_c * src_c, axis=-1))
  src_ok = _spread_ok(src, w, src_var)
  if with_scale:
    # Umeyama Eq. 42: c = tr(D S) / sigma_src^2, and tr(D S) = sum_i s'_i = tr(R^T h). Autodiff of
    # tr(R^T h) is exact: its dR part, <h, dR> = <P, Omega>, vanishes (P sym., Omega skew).
    scale = jnp.where(src_ok, jnp.sum(rotation * h) / jnp.where(src_ok, src_var, 1.0), 1.0)
  else:
    scale = jnp.ones((), dtype)
  translation = dst_mean - scale * rotation @ src_mean

  dst_var = jnp.sum(w * jnp.sum(dst_c * dst_c, axis=-1))
  sv = jnp.linalg.svd(jax.lax.stop_gradient(h), compute_uv=False)
  valid = has_weight & src_ok & _spread_ok(dst, w, dst_var) & (sv[1] > _RANK_RTOL * sv[0])
  return Similarity(scale, rotation, translation), valid


def umeyama(
  src: jax.Array,
  dst: jax.Array,
  weights: jax.Array | None = None,
  with_scale: bool = True,
) -> Similarity:
  """Least-squares similarity dst ~ scale * R @ src + t (Umeyama 1991), R a proper rotation.

  Minimises sum_i w_i |dst_i - (scale R src_i + t)|^2. With det(covariance) < 0 the smallest
  singular direction is flipped, so R is always in SO(3). Differentiable, with a gradient that is
  finite and exact at repeated singular values (see `special_procrustes`).

  Degenerate input never gives NaN: all-zero weights fit nothing (R = I, scale 1, t = 0); a source
  without spread (all points equal) gets scale 1; rank <= 1 covariances (collinear points) give
  some rotation that fits, which is then not unique.

  Args:
    src: (N, 3) source points.
    dst: (N, 3) destination points.
    weights: optional (N,) non-negative weights; they need not sum to 1 (0/1 masks select points).
    with_scale: if False, fit a rigid transform (Kabsch) and return scale 1.

  Returns:
    Similarity(scale (), rotation (3, 3), translation (3,)).
  """
  src, dst = jnp.asarray(src), jnp.asarray(dst)
  weights = None if weights is None else jnp.asarray(weights)
  _check_points(src, dst, weights)
  return _fit(src, dst, weights, with_scale)[0]


def inlier_threshold_auto(src: jax.Array, valid: jax.Array | None = None) -> jax.Array:
  """NOCS `estimateSimilarityTransform` threshold: source diameter / 10, in source units.

  The diameter is 2 x the largest distance to the centroid (of all points, outliers included).

  Args:
    src: (N, 3) source points.
    valid: optional (N,) bool: only these points count (RANSAC passes the finite pairs; the
      others must hold finite placeholders). No valid point gives a threshold of 0.

  Returns:
    () threshold.
  """
  if valid is None:
    valid = jnp.ones(src.shape[:1], bool)
  w = valid.astype(src.dtype)
  src_c = src - (w @ src) / jnp.maximum(jnp.sum(w), 1.0)
  return 2.0 * jnp.sqrt(jnp.max(jnp.where(valid, jnp.sum(src_c * src_c, axis=-1), 0.0))) / 10.0


def ransac_umeyama(
  key: jax.Array,
  src: jax.Array,
  dst: jax.Array,
  num_hypotheses: int = 128,
  sample_size: int = 5,
  inlier_threshold: float | jax.Array | None = None,
  with_scale: bool = True,
) -> RansacResult:
  """RANSAC over Umeyama fits, as NOCS / SPD `estimateSimilarityTransform`, all hypotheses at once.

  Each hypothesis fits `sample_size` correspondences drawn uniformly WITH replacement (as NOCS).
  A pair is an inlier of a hypothesis (s, R, t) when |dst_i - (s R src_i + t)| < s * threshold:
  the threshold is in SOURCE units and the residual in destination units, exactly NOCS's
  `PassThreshold = Scale * InlierT` (for unit vectors s ~ 1, so the two agree). The best
  hypothesis has the most inliers (ties: the lowest hypothesis index, as NOCS's strict `>`
  update); the result is refitted on its inliers by weighted Umeyama with 0/1 weights (fixed
  shapes). Unlike NOCS there is no early stop (all hypotheses are evaluated, in parallel) and
  no `None` for an inlier ratio below 0.1: `inliers` is returned so a caller can apply that rule.

  Degenerate samples (duplicate or collinear points, src or dst without spread) are marked
  invalid and lose to every valid hypothesis. If no hypothesis has any inlier, the result is the
  plain Umeyama fit on all finite pairs and `inliers` is all False. Deterministic for a key;
  jit-able and vmap-able (vmap the key too).

  Non-finite pairs (NaN or inf in src or dst) never take part: they are never sampled (samples
  are drawn among the finite pairs only, so with all pairs finite the draws are those of plain
  uniform sampling), never inliers, and have zero weight in the threshold and the refit. So the
  result equals that of the finite pairs alone up to the random draws, and is never NaN. If no
  pair is finite the result is the identity, scale 1, translation 0, no inliers. Gradient safe:
  non-finite entries are replaced by 0 before any arithmetic (the first `where` of the
  double-where pattern), so no NaN reaches the result or flows back; their cotangent is 0.

  Args:
    key: PRNG key.
    src: (N, 3) source points (in SpherePose: the predicted NOCS O).
    dst: (N, 3) destination points (in SpherePose: the anchors A).
    num_hypotheses: number of hypotheses (NOCS: 128 iterations).
    sample_size: correspondences per hypothesis (NOCS: 5); at least 3.
    inlier_threshold: in source units; None = `inlier_threshold_auto(src)` (diameter / 10).
    with_scale: fit a similarity (True) or a rigid transform with scale 1.

  Returns:
    RansacResult(scale (), rotation (3, 3), translation (3,), inliers (N,) bool).
  """
  src, dst = jnp.asarray(src), jnp.asarray(dst)
  _check_points(src, dst, None)
  if not isinstance(num_hypotheses, int) or num_hypotheses < 1:
    raise ValueError(f"ransac_umeyama: num_hypotheses must be an int >= 1, got {num_hypotheses}")
  if not isinstance(sample_size, int) or sample_size < 3:
    raise ValueError(f"ransac_umeyama: sample_size must be an int >= 3, got {sample_size}")
  dtype = jnp.result_type(src.dtype, dst.dtype, jnp.float32)
  src, dst = src.astype(dtype), dst.astype(dtype)
  finite = jnp.all(jnp.isfinite(src), axis=-1) & jnp.all(jnp.isfinite(dst), axis=-1)  # (N,)
  src = jnp.where(finite[:, None], src, 0.0)
  dst = jnp.where(finite[:, None], dst, 0.0)

  # Uniform draws among the finite pairs: the k-th finite pair is order[k] (a stable sort keeps
  # their order). All finite: order = arange(N), the draws of randint(0, N) itself.
  order = jnp.argsort(~finite, stable=True)
  num_finite = jnp.sum(finite)
  draws = jax.random.randint(key, (num_hypotheses, sample_size), 0, jnp.maximum(num_finite, 1))
  idx = order[draws]
  hyp, valid = jax.vmap(lambda i: _fit(src[i], dst[i], None, with_scale))(idx)
  valid = valid & (num_finite > 0)

  if inlier_threshold is None:
    threshold = inlier_threshold_auto(src, finite)
  else:
    threshold = jnp.asarray(inlier_threshold, dtype)
  pred = hyp.scale[:, None, None] * jnp.einsum("hij,nj->hni", hyp.rotation, src)
  diff = dst[None] - (pred + hyp.translation[:, None, :])  # (H, N, 3)
  # Squared comparison: same test as NOCS's norm < s * T (both sides >= 0), no sqrt.
  pass_sq = (hyp.scale * threshold) ** 2
  inliers = (jnp.sum(diff * diff, axis=-1) < pass_sq[:, None]) & valid[:, None] & finite[None]
  counts = jnp.where(valid, jnp.sum(inliers, axis=-1), -1)
  best = jnp.argmax(counts)  # first maximum: ties go to the lowest hypothesis index
  found = counts[best] > 0
  best_inliers = inliers[best] & found

  weights = jnp.where(found, best_inliers, finite).astype(dtype)
  fit, _ = _fit(src, dst, weights, with_scale)
  return RansacResult(fit.scale, fit.rotation, fit.translation, best_inliers)
