"""PointNet++ MSG (VI-Net's `PointNet2MSG`) and ColorPointNet++, in Flax NNX.

The layer table is VI-Net's (`model/module.py`, `lib/pointnet2/pointnet2_modules.py` in
JiehongLin/VI-Net): four multi-scale set-abstraction (SA) levels
and four feature-propagation (FP) levels, every layer a 1x1 convolution without bias (here a
bias-free Dense on the channel axis) + BatchNorm + ReLU, max-pooled over each neighbourhood.

ColorPointNet++ (the paper's SO(3)-invariant backbone) is `PointNet2MSG(3, use_xyz=False)` on
RGB: xyz then only drives sampling (FPS), grouping (kNN or ball query) and interpolation (3-NN),
all functions of distances, so for a rotation about the origin the features do not change (up
to floating-point ties). With `use_xyz=True` the neighbour-minus-centre offsets are features too
(VI-Net's t/s net, the paper's PointNet++ ablation) and the output is not invariant.

Parameter counts with the default table: in_features=3, use_xyz=False: 1,389,664;
in_features=3, use_xyz=True: 1,391,104 (BatchNorm scale and bias included; running statistics
are `nnx.BatchStat`, not parameters).

BatchNorm follows PyTorch's defaults (momentum 0.1, i.e. flax momentum 0.9; eps 1e-5) and
normalises over every axis but channels, so under a global-view `jit` over a sharded batch the
statistics are those of the global batch. One difference remains: PyTorch updates the running
variance with the unbiased batch variance, flax with the biased one (a factor n / (n - 1) with
n = B * S * k, i.e. below 1e-4 here). Train/eval mode: `model.train()` / `model.eval()`.

Grouping (`grouping`, config `model.pointnet2.grouping` / `model.tsnet.grouping`), the
neighbourhood and its layout:

* 'dense' and 'segment': ball query (the predecessors' CUDA kernel, `radii` per scale).
  'dense' runs the MLP on the padded (B, S, k) table and max-pools over k; 'segment' runs it on
  exact (centre, neighbour) pairs (`geometry.segment_groups`) and pools with `segment_max`, its
  BatchNorm weighting each pair by its multiplicity in the padded table. Both give the same
  outputs, batch statistics and gradients; the pairs fill the same S * k slots (the capacity
  must be static), so 'segment' does the same MLP work plus a scatter, slightly slower and with
  more temp memory on CPU (docs/performance.md, "Measured choices inside the code").
* 'knn' and 'knn_dense': the k nearest points of each centre, k = `nsamples` per scale (one
  `top_k` per level serves both scales: the 16 nearest are the first 16 of the 32 nearest);
  `radii` are not read. The paper's grouping ("given the kNN operation employed in the grouping
  and interpolation processes", its method section and its appendix on invariance), which
  needs no radius in the normalised frame. 'knn' packs the (centre, neighbour) pairs and pools
  them with `segment_max` (the design's segment-op grouping); 'knn_dense' gathers the (S, k)
  top-k table and takes a max over k. A kNN neighbourhood has exactly k distinct members, so
  the two layouts hold the same rows and give the same outputs, batch statistics and gradients
  (tests/test_pointnet2.py); which one is faster is measured in docs/performance_knn.md.
"""

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from sphere_jax.geometry import pointops, segment_groups

GROUPINGS = ("dense", "segment", "knn", "knn_dense")
KNN_GROUPINGS = ("knn", "knn_dense")  # k nearest neighbours; the others are ball queries

# PyTorch's `kaiming_normal_` (fan_in, gain sqrt(2), untruncated), which the reference's
# SharedMLP applies to every convolution; flax's `kaiming_normal` would truncate.
kaiming_normal = nnx.initializers.variance_scaling(2.0, "fan_in", "normal")


class ConvBNReLU(nnx.Module):
  """A stack of pointwise (1x1 conv) layers, each Dense (no bias) -> BatchNorm -> ReLU."""

  def __init__(self, in_features: int, widths: Sequence[int], *, rngs: nnx.Rngs):
    dims = (in_features, *widths)
    self.dense = nnx.List(
      [
        nnx.Linear(a, b, use_bias=False, kernel_init=kaiming_normal, rngs=rngs)
        for a, b in zip(dims[:-1], dims[1:])
      ]
    )
    # Two-pass variance (as PyTorch): E[x^2] - E[x]^2 cancels badly on post-ReLU inputs whose
    # mean is large against their spread.
    self.norm = nnx.List(
      [
        nnx.BatchNorm(b, momentum=0.9, epsilon=1e-5, use_fast_variance=False, rngs=rngs)
        for b in widths
      ]
    )

  def __call__(self, x: jax.Array, weight: jax.Array | None = None) -> jax.Array:
    """x: (..., in_features) -> (..., widths[-1]); BatchNorm reduces over all leading axes.

    weight: optional (...) per-row multiplicity for the batch statistics (the segment
    grouping's pairs); None weighs every row 1.
    """
    for dense, norm in zip(self.dense, self.norm):
      h = dense(x)
      x = jax.nn.relu(norm(h) if weight is None else _weighted_batch_norm(norm, h, weight))
    return x


def _weighted_batch_norm(norm: nnx.BatchNorm, x: jax.Array, weight: jax.Array) -> jax.Array:
  """`norm(x)` with rows weighted by `weight` in the batch statistics (x (..., C), weight (...)).

  Training: mean and two-pass biased variance weighted by `weight`, the running statistics
  updated with flax's rule (momentum * old + (1 - momentum) * new); with integer multiplicities
  this equals `norm` on the table that repeats each row `weight` times. Eval: running statistics.
  """
  if norm.use_running_average is None:
    raise ValueError("pointnet2: BatchNorm mode unset; call model.train() or model.eval()")
  if norm.use_running_average:
    mean, var = norm.mean[...], norm.var[...]
  else:
    axes = tuple(range(x.ndim - 1))
    w = weight[..., None].astype(x.dtype)
    total = jnp.sum(w, axis=axes)
    mean = jnp.sum(w * x, axis=axes) / total
    var = jnp.sum(w * jnp.square(x - mean), axis=axes) / total
    m = norm.momentum
    norm.mean[...] = jax.lax.stop_gradient(m * norm.mean[...] + (1 - m) * mean)
    norm.var[...] = jax.lax.stop_gradient(m * norm.var[...] + (1 - m) * var)
  return (x - mean) * jax.lax.rsqrt(var + norm.epsilon) * norm.scale[...] + norm.bias[...]


class SetAbstractionMSG(nnx.Module):
  """Multi-scale set abstraction: FPS centres, groups per scale (ball or kNN), MLP, max-pool."""

  def __init__(
    self,
    in_features: int,
    *,
    npoint: int,
    radii: Sequence[float],
    nsamples: Sequence[int],
    mlp: Sequence[int],
    use_xyz: bool,
    fps_skip_sq_norm: float | None,
    grouping: str = "dense",
    rngs: nnx.Rngs,
  ):
    if grouping not in GROUPINGS:
      raise ValueError(f"pointnet2: grouping={grouping!r}: choose one of {', '.join(GROUPINGS)}")
    self.grouping = grouping
    if len(radii) != len(nsamples):
      raise ValueError(f"pointnet2: radii {radii} and nsamples {nsamples} differ in length")
    self.npoint = npoint
    self.radii = tuple(float(r) for r in radii)
    self.nsamples = tuple(int(k) for k in nsamples)
    self.use_xyz = use_xyz
    self.fps_skip_sq_norm = fps_skip_sq_norm
    c_in = in_features + (3 if use_xyz else 0)
    self.scales = nnx.List([ConvBNReLU(c_in, mlp, rngs=rngs) for _ in radii])
    self.out_features = mlp[-1] * len(radii)

  def __call__(self, xyz: jax.Array, features: jax.Array) -> tuple[jax.Array, jax.Array]:
    """xyz: (B, N, 3), features: (B, N, C) -> centres (B, npoint, 3), (B, npoint, out)."""
    k_max = max(self.nsamples)
    if self.grouping in KNN_GROUPINGS and k_max > xyz.shape[1]:
      raise ValueError(
        f"pointnet2: kNN grouping of {k_max} neighbours needs at least {k_max} points at this "
        f"level, got {xyz.shape[1]} (nsamples={self.nsamples})"
      )
    sample = functools.partial(
      pointops.farthest_point_sample, n=self.npoint, skip_sq_norm=self.fps_skip_sq_norm
    )
    centres = jnp.take_along_axis(xyz, jax.vmap(sample)(xyz)[..., None], axis=1)  # (B, S, 3)
    # One distance matrix per level, shared by both scales (the centres are the same).
    sq_dists = jax.vmap(pointops.pairwise_sq_dists)(centres, xyz)  # (B, S, N)
    if self.grouping in KNN_GROUPINGS:
      # Nearest first, ties in index order: each scale's k nearest are a prefix of these. The
      # barrier keeps XLA from fusing the top-k into each of its consumers (both scales' gathers
      # of features and offsets), which on XLA:CPU made the level several times slower than the
      # ball query's (docs/performance_knn.md).
      nearest = jax.vmap(lambda d: pointops.knn_from_sq_dists(d, k_max))(sq_dists)
      nearest = jax.lax.optimization_barrier(nearest)
    pooled = []
    for radius, k, mlp in zip(self.radii, self.nsamples, self.scales):
      if self.grouping == "segment":
        pooled.append(self._segment_scale(xyz, features, centres, sq_dists, radius, k, mlp))
        continue
      if self.grouping == "knn":
        pooled.append(self._knn_segment_scale(xyz, features, centres, nearest[..., :k], mlp))
        continue
      if self.grouping == "knn_dense":
        idx = nearest[..., :k]  # (B, S, k)
      else:
        query = functools.partial(pointops.ball_query_from_sq_dists, radius=radius, k=k)
        idx = jax.vmap(query)(sq_dists)  # (B, S, k)
      grouped = jax.vmap(pointops.group)(features, idx)  # (B, S, k, C)
      if self.use_xyz:
        # Reference QueryAndGroup order: [relative xyz, features]; offsets not divided by r.
        offsets = jax.vmap(pointops.group)(xyz, idx) - centres[:, :, None, :]
        grouped = jnp.concatenate([offsets, grouped], axis=-1)
      # Ball-query padding repeats the first hit, so a plain max is the neighbourhood max
      # (a kNN table has no padding).
      pooled.append(jnp.max(mlp(grouped), axis=2))
    return centres, jnp.concatenate(pooled, axis=-1)

  def _segment_scale(self, xyz, features, centres, sq_dists, radius, k, mlp) -> jax.Array:
    """One ball-query scale on exact (centre, neighbour) pairs: (B, S, out) as 'dense' gives."""
    s = centres.shape[1]
    pairs = jax.vmap(lambda d: segment_groups.ball_query_pairs(d, radius, k))(sq_dists)
    grouped = jnp.take_along_axis(features, pairs.neighbour[..., None], axis=1)  # (B, P, C)
    if self.use_xyz:
      # The centre of an unused slot (id S) is clamped: its row is dropped by the pooling.
      own_centre = jnp.take_along_axis(centres, pairs.centre[..., None], axis=1, mode="clip")
      offsets = jnp.take_along_axis(xyz, pairs.neighbour[..., None], axis=1) - own_centre
      grouped = jnp.concatenate([offsets, grouped], axis=-1)
    out = mlp(grouped, pairs.weight)  # (B, P, C')
    pool = lambda v, p: segment_groups.segment_max_pool(v, p, s)
    return jax.vmap(pool)(out, pairs)

  def _knn_segment_scale(self, xyz, features, centres, idx, mlp) -> jax.Array:
    """One kNN scale on packed pairs (idx (B, S, k)): (B, S, out) as 'knn_dense' gives."""
    s, k = idx.shape[1:]
    pairs = jax.vmap(segment_groups.knn_pairs)(idx)
    grouped = jnp.take_along_axis(features, pairs.neighbour[..., None], axis=1)  # (B, P, C)
    if self.use_xyz:
      offsets = jnp.take_along_axis(xyz, pairs.neighbour[..., None], axis=1)
      grouped = jnp.concatenate([offsets - jnp.repeat(centres, k, axis=1), grouped], axis=-1)
    # Every pair once, every weight 1: plain batch statistics over the P rows are the table's.
    out = mlp(grouped)  # (B, P, C')
    pool = lambda v, p: segment_groups.segment_max_pool(v, p, s, sorted_centres=True)
    return jax.vmap(pool)(out, pairs)


class FeaturePropagation(nnx.Module):
  """3-NN inverse-distance interpolation to the finer level, concat the skip, then the MLP."""

  def __init__(self, in_features: int, widths: Sequence[int], *, rngs: nnx.Rngs):
    self.mlp = ConvBNReLU(in_features, widths, rngs=rngs)

  def __call__(
    self, fine_xyz: jax.Array, coarse_xyz: jax.Array, skip: jax.Array, coarse: jax.Array
  ) -> jax.Array:
    """fine (B, U, 3), coarse (B, K, 3), skip (B, U, Cs), coarse feats (B, K, Cc) -> (B, U, out)."""
    interpolated = jax.vmap(pointops.three_nn_interpolate)(coarse_xyz, coarse, fine_xyz)
    # Reference order: [interpolated, skip].
    return self.mlp(jnp.concatenate([interpolated, skip], axis=-1))


class PointNet2MSG(nnx.Module):
  """PointNet++ MSG with per-point output features (VI-Net's layout).

  Attributes:
    out_features: width of the per-point output, fp_mlps[0][-1].
  """

  def __init__(
    self,
    in_features: int,
    *,
    use_xyz: bool,
    npoints: Sequence[int] = (512, 256, 128, 64),
    radii: Sequence[Sequence[float]] = ((0.01, 0.02), (0.02, 0.04), (0.04, 0.08), (0.08, 0.16)),
    nsamples: Sequence[int] = (16, 32),
    sa_mlps: Sequence[Sequence[int]] = ((16, 16, 32), (32, 32, 64), (64, 64, 128), (128, 128, 256)),
    fp_mlps: Sequence[Sequence[int]] = ((256, 256), (256, 256), (256, 256), (512, 512)),
    fps_skip_sq_norm: float | None = pointops.FPS_SKIP_SQ_NORM,
    grouping: str = "dense",
    rngs: nnx.Rngs,
  ):
    """Builds the network.

    Args:
      in_features: per-point input feature width (RGB: 3; VI-Net's t/s net: 6 = xyz + rgb).
      use_xyz: concatenate neighbour-minus-centre offsets to the grouped features.
      npoints: centres per SA level (FPS), non-increasing.
      radii: ball-query radii per SA level, one per scale (in the units of `xyz`); not read by
        the kNN groupings.
      nsamples: neighbours per scale, shared by all levels (kNN: k, at most the points of
        every level's input).
      sa_mlps: MLP widths per SA level (the same for each scale).
      fp_mlps: MLP widths per FP level, FP1 (to the input points) first.
      fps_skip_sq_norm: FPS never picks points with squared norm <= this (AG-Pose's / DPDN's
        kernel: 1e-3, in the units of `xyz`); None disables it (VI-Net's kernel, the one of
        this layer table; the paper configs' choice for both networks,
        `config.model.*.fps_skip_origin`); see `pointops.farthest_point_sample`.
      grouping: ball query as 'dense' (padded (S, k) table, max over k) or 'segment' (exact
        pairs, `segment_max`), the same function; kNN as 'knn' (pairs, `segment_max`) or
        'knn_dense' (top-k table, max over k), the same function. See the module docstring.
      rngs: parameter initialisation.
    """
    levels = len(npoints)
    if not (len(radii) == len(sa_mlps) == len(fp_mlps) == levels) or levels == 0:
      raise ValueError(
        "PointNet2MSG: npoints, radii, sa_mlps and fp_mlps need one entry per level; got "
        f"{len(npoints)}, {len(radii)}, {len(sa_mlps)}, {len(fp_mlps)}"
      )
    if any(a < b for a, b in zip(npoints[:-1], npoints[1:])):
      raise ValueError(f"PointNet2MSG: npoints must not increase, got {tuple(npoints)}")
    if in_features < 0 or in_features + 3 * use_xyz == 0:
      raise ValueError(
        f"PointNet2MSG: in_features={in_features}, use_xyz={use_xyz} leaves no input feature"
      )
    self.in_features = in_features
    self.npoints = tuple(npoints)
    widths = [in_features]  # per-point feature width at each level, input first
    sa = []
    for npoint, level_radii, mlp in zip(npoints, radii, sa_mlps):
      sa.append(
        SetAbstractionMSG(
          widths[-1],
          npoint=npoint,
          radii=level_radii,
          nsamples=nsamples,
          mlp=mlp,
          use_xyz=use_xyz,
          fps_skip_sq_norm=fps_skip_sq_norm,
          grouping=grouping,
          rngs=rngs,
        )
      )
      widths.append(sa[-1].out_features)
    self.sa = nnx.List(sa)
    # FP_i maps level i+1 onto level i; its coarse input is SA4's output for the deepest
    # level and FP_{i+1}'s output otherwise.
    fp = []
    for i, mlp in enumerate(fp_mlps):
      coarse = widths[i + 1] if i == levels - 1 else fp_mlps[i + 1][-1]
      fp.append(FeaturePropagation(coarse + widths[i], mlp, rngs=rngs))
    self.fp = nnx.List(fp)
    self.out_features = fp_mlps[0][-1]

  def __call__(self, xyz: jax.Array, features: jax.Array) -> jax.Array:
    """Per-point features.

    Args:
      xyz: (B, N, 3) point coordinates, N >= npoints[0].
      features: (B, N, in_features) per-point input features.

    Returns:
      (B, N, out_features) per-point features.
    """
    if xyz.ndim != 3 or xyz.shape[-1] != 3:
      raise ValueError(f"PointNet2MSG: `xyz` must be (B, N, 3), got {xyz.shape}")
    if features.shape != (*xyz.shape[:2], self.in_features):
      raise ValueError(
        f"PointNet2MSG: `features` must be {(*xyz.shape[:2], self.in_features)}, got "
        f"{features.shape}"
      )
    if xyz.shape[1] < self.npoints[0]:
      raise ValueError(f"PointNet2MSG: N={xyz.shape[1]} points < npoints[0]={self.npoints[0]}")
    level_xyz, level_feats = [xyz], [features]
    for sa in self.sa:
      centres, feats = sa(level_xyz[-1], level_feats[-1])
      level_xyz.append(centres)
      level_feats.append(feats)
    coarse = level_feats[-1]
    for i in reversed(range(len(self.fp))):
      coarse = self.fp[i](level_xyz[i], level_xyz[i + 1], level_feats[i], coarse)
    return coarse
