"""SpherePose: SO(3)-invariant point features -> sphere -> spherical attention -> NOCS.

`SpherePose` is the rotation network (paper §3, Fig. 2):
  point features [RGB 3, DINOv2 384, radius 1, ColorPointNet++ 256] -> Dense(C) + GELU
  -> project onto the spherical grid (each cell takes its largest-radius point, paper §3.2)
  -> spherical Transformer encoder (L layers) -> NOCS head Dense(C) + GELU + Dense(3)
  -> L2-normalised NOCS vectors O (M, 3), one per anchor; the target is O_gt = R^T A.
`PoseModel` pairs it with the translation/size network. Every ablation of the paper is a
config field (`sphere_jax/config.py`).

Modules take batched arrays (BatchNorm needs the batch); the per-example geometry inside is
vmapped.
"""

import functools

import jax
import jax.numpy as jnp
import ml_collections
from flax import nnx

from sphere_jax.geometry import grids, pointops, ppf, projection
from sphere_jax.models import image_features
from sphere_jax.models.encoder import SphericalEncoder
from sphere_jax.models.pointnet2 import PointNet2MSG
from sphere_jax.models.tsnet import TSNet

# The parameters that training leaves alone: the frozen DINOv2 backbone (paper §3.1).
FROZEN = nnx.All(nnx.Param, nnx.PathContains("dinov2"))
TRAINABLE = nnx.All(nnx.Param, nnx.Not(nnx.PathContains("dinov2")))

_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
POINT_BACKBONES = ("colorpointnet2", "pointnet2", "hp_ppf", "none")


@functools.cache
def grid_for(name: str, nside: int, nest: bool, equirect_shape: tuple, fibonacci_cells: int):
  """The spherical grid of a config (cached: its anchors are a NumPy constant)."""
  return grids.get(
    name,
    nside=nside,
    nest=nest,
    equirect_shape=equirect_shape,
    fibonacci_cells=fibonacci_cells,
  )


def grid_key(cfg: ml_collections.ConfigDict) -> tuple:
  """The hashable grid fields of a model config (`grid_for`'s arguments)."""
  return (cfg.grid, cfg.nside, cfg.nest, tuple(cfg.equirect_shape), cfg.fibonacci_cells)


def model_grid(cfg: ml_collections.ConfigDict) -> grids.SphericalGrid:
  return grid_for(*grid_key(cfg))


def _safe_normalize(x: jax.Array, eps: float = 1e-12) -> jax.Array:
  """x / ||x|| along the last axis; finite value and gradient at x = 0 (double where)."""
  sq = jnp.sum(x * x, axis=-1, keepdims=True)
  ok = sq > eps
  norm = jnp.sqrt(jnp.where(ok, sq, 1.0))
  return jnp.where(ok, x / norm, 0.0)


class SpherePose(nnx.Module):
  """The rotation network: normalised points -> per-anchor unit NOCS vectors."""

  def __init__(self, cfg: ml_collections.ConfigDict, *, rngs: nnx.Rngs):
    self.grid_key = grid_key(cfg)
    self.num_cells = grid_for(*self.grid_key).num_cells
    self.max_radius = float(cfg.max_radius)
    self.use_rgb = bool(cfg.use_rgb)
    self.use_radius = bool(cfg.use_radius)
    self.crop_size = int(cfg.crop_size)
    dtype = _DTYPES[cfg.dtype]

    in_dim = 3 * self.use_rgb + self.use_radius
    # Image features: frozen DINOv2 (its weights sit under a 'dinov2' path, which is how
    # FROZEN finds them), a trainable ResNet18 (the paper's ablation), or none.
    self.image_backbone, image_dim = image_features.build_image_backbone(
      cfg.image_features, cfg, rngs=rngs
    )
    in_dim += image_dim

    # Point backbone: ColorPointNet++ (RGB in, no xyz in any feature: SO(3)-invariant),
    # PointNet++ (the ablation: relative xyz concatenated), HP-PPF (the other ablation:
    # SecondPose's parameter-free point-pair features, geometry/ppf.py), or none.
    if cfg.point_backbone not in POINT_BACKBONES:
      raise ValueError(
        f"config.model.point_backbone={cfg.point_backbone!r}: choose one of {POINT_BACKBONES}"
      )
    point_backbone = None
    self.ppf = None
    if cfg.point_backbone == "hp_ppf":
      q = cfg.ppf
      # (num_points, normal_neighbors, rings): static Python values, not module state.
      self.ppf = (int(q.num_points), int(q.normal_neighbors), tuple(int(r) for r in q.rings))
      in_dim += 4 * len(self.ppf[2])
    elif cfg.point_backbone != "none":
      p = cfg.pointnet2
      point_backbone = PointNet2MSG(
        3,
        use_xyz=cfg.point_backbone == "pointnet2",
        npoints=tuple(p.npoints),
        radii=tuple(tuple(r) for r in p.radii),
        nsamples=tuple(p.nsamples),
        sa_mlps=tuple(tuple(m) for m in p.sa_mlps),
        fp_mlps=tuple(tuple(m) for m in p.fp_mlps),
        # AG-Pose / DPDN kernel: skip near-origin points (older configs lack the field).
        fps_skip_sq_norm=pointops.FPS_SKIP_SQ_NORM if p.get("fps_skip_origin", True) else None,
        rngs=rngs,
      )
      in_dim += p.fp_mlps[0][-1]
    self.point_backbone = point_backbone
    if in_dim == 0:
      raise ValueError("config.model: every point feature is switched off (rgb, radius, ...)")

    c = cfg.width
    self.fuse = nnx.Linear(in_dim, c, dtype=dtype, rngs=rngs)
    self.encoder = SphericalEncoder(
      self.num_cells,
      c,
      cfg.num_layers,
      cfg.num_heads,
      cfg.mlp_ratio,
      attention_name=cfg.attention,
      attention_chunk=cfg.attention_chunk,
      attention_implementation=cfg.attention_implementation,
      pos_embed_init=cfg.pos_embed_init,
      anchors=self.grid.anchors,
      dtype=dtype,
      rngs=rngs,
    )
    # NOCS head: one for all categories (the paper's category-agnostic rotation network), or
    # per class, 3 outputs per category gathered by the instance's class id (AG-Pose / DPDN).
    if cfg.nocs_head not in ("shared", "per_class"):
      raise ValueError(f"config.model.nocs_head={cfg.nocs_head!r}: choose one of shared, per_class")
    self.num_classes = int(cfg.num_classes)
    self.num_head_classes = self.num_classes if cfg.nocs_head == "per_class" else 1
    # Optional learned class embedding added to every cell token (empty cells included) before
    # the encoder, so attention itself can depend on the category.
    self.class_embed = (
      nnx.Embed(self.num_classes, c, dtype=dtype, rngs=rngs) if cfg.class_embedding else None
    )
    self.head_hidden = nnx.Linear(c, c, dtype=dtype, rngs=rngs)
    self.head_out = nnx.Linear(c, 3 * self.num_head_classes, dtype=dtype, rngs=rngs)

  @property
  def grid(self) -> grids.SphericalGrid:
    return grid_for(*self.grid_key)

  @property
  def anchors(self) -> jax.Array:
    """(M, 3) unit anchor directions A."""
    return jnp.asarray(self.grid.anchors)

  def point_features(self, points, rgb, pixel_index, image) -> jax.Array:
    """The fused per-point features (B, N, C) before projection.

    Args:
      points: (B, N, 3) normalised points (p - t) / ||s||.
      rgb: (B, N, 3) colours in [0, 1].
      pixel_index: (B, N) int32 flat pixel index in the S x S crop.
      image: (B, S, S, 3) uint8 crop.
    """
    feats = []
    if self.use_rgb:
      feats.append(rgb)
    if self.image_backbone is not None:
      tokens = self.image_backbone(image)  # (B, h, w, D)
      sample = functools.partial(image_features.point_image_features, crop_size=self.crop_size)
      feats.append(jax.vmap(sample)(tokens, pixel_index).astype(points.dtype))
    if self.use_radius:
      feats.append(jnp.linalg.norm(points, axis=-1, keepdims=True))
    if self.point_backbone is not None:
      feats.append(self.point_backbone(points, rgb))
    if self.ppf is not None:
      num, neighbors, rings = self.ppf
      hp_ppf = functools.partial(
        ppf.hp_ppf, num_points=num, normal_neighbors=neighbors, rings=rings
      )
      feats.append(jax.vmap(hp_ppf)(points.astype(jnp.float32)).astype(points.dtype))
    return jax.nn.gelu(self.fuse(jnp.concatenate(feats, axis=-1)))

  @property
  def uses_category(self) -> bool:
    return self.num_head_classes > 1 or self.class_embed is not None

  def __call__(self, points, rgb, pixel_index, image, category=None) -> jax.Array:
    """Returns the predicted unit NOCS vectors O: (B, M, 3).

    Arguments as `point_features`; category: (B,) int 0-based class ids, needed by the
    per-class head and the class embedding (`uses_category`); an id outside
    [0, num_classes) then gives NaN, not another class's NOCS.
    """
    if self.uses_category and category is None:
      raise ValueError(
        "SpherePose: the per_class NOCS head and the class embedding need the instances' "
        "category ids"
      )
    feats = self.point_features(points, rgb, pixel_index, image)
    cell_ids = jax.vmap(self.grid.cell_of)(points)
    project = functools.partial(
      projection.project_to_cells, num_cells=self.num_cells, max_radius=self.max_radius
    )
    cells, _ = jax.vmap(project)(points, feats, cell_ids)
    if self.uses_category:
      valid = (category >= 0) & (category < self.num_classes)
      category = jnp.clip(category, 0, self.num_classes - 1)  # in range; NaN marks it below
    if self.class_embed is not None:
      cells = cells + self.class_embed(category)[:, None, :]
    x = self.encoder(cells)
    nocs = self.head_out(jax.nn.gelu(self.head_hidden(x)))  # (B, M, 3 K)
    if self.num_head_classes > 1:
      index = category[:, None, None, None]
      nocs = nocs.reshape(*nocs.shape[:2], self.num_head_classes, 3)
      nocs = jnp.take_along_axis(nocs, index, axis=2)[:, :, 0]
    nocs = _safe_normalize(nocs.astype(jnp.float32))
    if not self.uses_category:
      return nocs
    # NaN after the normalisation (which would turn it into 0); where() keeps the gradient of
    # valid rows clean.
    return jnp.where(valid[:, None, None], nocs, jnp.nan)


class PoseModel(nnx.Module):
  """The whole estimator: the rotation network and the translation/size network."""

  def __init__(self, cfg: ml_collections.ConfigDict, *, rngs: nnx.Rngs):
    self.rotation = SpherePose(cfg, rngs=rngs)
    t = cfg.tsnet
    self.ts = TSNet(
      cfg.num_classes,
      radii=tuple(tuple(r) for r in t.radii),
      dropout=t.dropout,
      npoints=tuple(t.npoints),
      nsamples=tuple(t.nsamples),
      sa_mlps=tuple(tuple(m) for m in t.sa_mlps),
      fp_mlps=tuple(tuple(m) for m in t.fp_mlps),
      head_mlp=tuple(t.head_mlp),
      fps_skip_origin=bool(t.get("fps_skip_origin", False)),
      rngs=rngs,
    )


def count_params(module: nnx.Module, which=nnx.Param) -> int:
  """Number of parameters (BatchNorm running statistics excluded)."""
  return sum(x.size for x in jax.tree.leaves(nnx.state(module, which)))
