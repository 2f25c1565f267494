"""SpherePose: SO(3)-invariant point features -> sphere -> spherical attention -> NOCS.

`SpherePose` is the rotation network (paper §3, Fig. 2):
  point features [RGB 3, DINOv2 384, radius 1, ColorPointNet++ 256] -> Dense(C) + GELU
  -> project onto the spherical grid (each cell takes its largest-radius point, paper §3.2)
  -> spherical Transformer encoder (L layers) -> NOCS head Dense(C) + GELU + Dense(3)
  -> L2-normalised NOCS vectors O (M, 3), one per anchor; the target is O_gt = R^T A.
`PoseModel` pairs it with the translation/size network. Every ablation of the paper is a
config field (`sphere_jax/config/schema.py`); `sphere_jax/models/build.py` maps the validated
`config.model` onto these constructors' keyword arguments.

Modules take batched arrays (BatchNorm needs the batch); the per-example geometry inside is
vmapped.
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
from flax import nnx

from sphere_jax.geometry import grids, ppf, projection
from sphere_jax.geometry.safe_norm import safe_normalize
from sphere_jax.models import image_features
from sphere_jax.models.encoder import SphericalEncoder
from sphere_jax.models.pointnet2 import PointNet2MSG
from sphere_jax.models.tsnet import TSNet

# The parameters that training leaves alone: the frozen DINOv2 backbone (paper §3.1).
FROZEN = nnx.All(nnx.Param, nnx.PathContains("dinov2"))
TRAINABLE = nnx.All(nnx.Param, nnx.Not(nnx.PathContains("dinov2")))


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


def _backbone_name(module: nnx.Module) -> str:
  """'colorpointnet2' / 'pointnet2' for PointNet++ (by its use_xyz), else the class name."""
  if isinstance(module, PointNet2MSG):
    return "pointnet2" if module.sa[0].use_xyz else "colorpointnet2"
  return type(module).__name__.lower()


class SpherePose(nnx.Module):
  """The rotation network: normalised points -> per-anchor unit NOCS vectors.

  Built from a validated `config.model` by `sphere_jax.models.build.rotation_model`, which
  makes the two feature backbones and passes every other value through unchanged; nothing here
  checks a config string.
  """

  def __init__(
    self,
    *,
    grid: str,
    nside: int,
    nest: bool,
    equirect_shape: tuple[int, int],
    fibonacci_cells: int,
    max_radius: float,
    use_rgb: bool,
    use_radius: bool,
    crop_size: int,
    image_backbone: nnx.Module | None,
    image_dim: int,
    point_backbone: PointNet2MSG | None,
    ppf_spec: tuple[int, int, tuple[int, ...]] | None,
    width: int,
    num_layers: int,
    num_heads: int,
    mlp_ratio: int,
    attention: str,
    attention_chunk: int,
    attention_implementation: str,
    pos_embed_init: str,
    scan_layers: bool,
    num_classes: int,
    per_class_head: bool,
    class_embedding: bool,
    dtype: jnp.dtype,
    rngs: nnx.Rngs,
  ):
    """Builds the network around its two (already built) feature backbones.

    Args:
      grid, nside, nest, equirect_shape, fibonacci_cells: the spherical grid (`grid_for`).
      max_radius: cells take points up to this normalised radius (VI-Net's cut-off).
      use_rgb, use_radius: the RGB and radius point features.
      crop_size: S of the S x S image crop the pixel indices point into.
      image_backbone, image_dim: uint8 crop -> (B, h, w, image_dim) tokens, or (None, 0).
        Its weights sit under an 'image_backbone' path; DINOv2's under 'dinov2' (`FROZEN`).
      point_backbone: (points, rgb) -> (B, N, out_features) per-point features, or None.
      ppf_spec: HP-PPF's (num_points, normal_neighbors, rings) (`ppf.hp_ppf`), or None.
      width .. scan_layers: the spherical Transformer (`SphericalEncoder`; `scan_layers`
        is its `scan`).
      num_classes: categories (class ids index the per-class head and the class embedding).
      per_class_head: 3 NOCS outputs per category, gathered by class id (AG-Pose / DPDN),
        else one head for all.
      class_embedding: add a learned class embedding to every cell token.
      dtype: compute dtype (parameters stay float32).
      rngs: initialisation.
    """
    self.grid_key = (grid, nside, nest, tuple(equirect_shape), fibonacci_cells)
    self.num_cells = grid_for(*self.grid_key).num_cells
    self.max_radius = max_radius
    self.use_rgb = use_rgb
    self.use_radius = use_radius
    self.crop_size = crop_size

    # Image features: frozen DINOv2, a trainable ResNet18 (the paper's ablation), or none.
    self.image_backbone = image_backbone
    in_dim = 3 * use_rgb + use_radius + image_dim
    # Point backbone: ColorPointNet++ / PointNet++ (a module), HP-PPF (SecondPose's
    # parameter-free point-pair features, geometry/ppf.py: static values, not module state),
    # or none.
    self.ppf = ppf_spec
    if ppf_spec is not None:
      in_dim += 4 * len(ppf_spec[2])
    self.point_backbone = point_backbone
    if point_backbone is not None:
      in_dim += point_backbone.out_features
    if in_dim == 0:
      raise ValueError("SpherePose: every point feature is switched off (rgb, radius, ...)")

    c = width
    self.fuse = nnx.Linear(in_dim, c, dtype=dtype, rngs=rngs)
    self.encoder = SphericalEncoder(
      self.num_cells,
      c,
      num_layers,
      num_heads,
      mlp_ratio,
      attention_name=attention,
      attention_chunk=attention_chunk,
      attention_implementation=attention_implementation,
      pos_embed_init=pos_embed_init,
      anchors=self.grid.anchors,
      dtype=dtype,
      scan=scan_layers,
      rngs=rngs,
    )
    # NOCS head: one for all categories (the paper's category-agnostic rotation network), or
    # per class, 3 outputs per category gathered by the instance's class id (AG-Pose / DPDN).
    self.num_classes = num_classes
    self.num_head_classes = num_classes if per_class_head else 1
    # Optional learned class embedding added to every cell token (empty cells included) before
    # the encoder, so attention itself can depend on the category.
    self.class_embed = (
      nnx.Embed(num_classes, c, dtype=dtype, rngs=rngs) if class_embedding else None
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

  def point_feature_groups(self, points, rgb, pixel_index, image) -> dict[str, jax.Array]:
    """The per-point features before fusion, by name, in the order the fusion layer reads them.

    Names: 'rgb' (B, N, 3), 'image' (B, N, D), 'radius' (B, N, 1), 'colorpointnet2' or
    'pointnet2' (B, N, D), 'hp_ppf' (B, N, 4 x rings): those the config switches on. Every one
    but 'pointnet2' (relative xyz in its features) is a function of rotation-invariant inputs
    (colours, the image, distances), which `tests/test_equivariance_properties.py` checks.
    Arguments as `point_features`.
    """
    groups = {}
    if self.use_rgb:
      groups["rgb"] = rgb
    if self.image_backbone is not None:
      tokens = self.image_backbone(image)  # (B, h, w, D)
      sample = functools.partial(image_features.point_image_features, crop_size=self.crop_size)
      groups["image"] = jax.vmap(sample)(tokens, pixel_index).astype(points.dtype)
    if self.use_radius:
      groups["radius"] = jnp.linalg.norm(points, axis=-1, keepdims=True)
    if self.point_backbone is not None:
      groups[_backbone_name(self.point_backbone)] = self.point_backbone(points, rgb)
    if self.ppf is not None:
      num, neighbors, rings = self.ppf
      hp_ppf = functools.partial(
        ppf.hp_ppf, num_points=num, normal_neighbors=neighbors, rings=rings
      )
      # At least float32 (eigh has no bfloat16 kernel), float64 kept (the invariance tests).
      ppf_dtype = jnp.promote_types(points.dtype, jnp.float32)
      groups["hp_ppf"] = jax.vmap(hp_ppf)(points.astype(ppf_dtype)).astype(points.dtype)
    return groups

  def point_features(self, points, rgb, pixel_index, image) -> jax.Array:
    """The fused per-point features (B, N, C) before projection.

    Args:
      points: (B, N, 3) normalised points (p - t) / ||s||.
      rgb: (B, N, 3) colours in [0, 1].
      pixel_index: (B, N) int32 flat pixel index in the S x S crop.
      image: (B, S, S, 3) uint8 crop.
    """
    groups = self.point_feature_groups(points, rgb, pixel_index, image)
    return jax.nn.gelu(self.fuse(jnp.concatenate(list(groups.values()), axis=-1)))

  @property
  def uses_category(self) -> bool:
    return self.num_head_classes > 1 or self.class_embed is not None

  def __call__(self, points, rgb, pixel_index, image, category=None) -> jax.Array:
    """Returns the predicted unit NOCS vectors O: (B, M, 3).

    Arguments as `point_features`; category: (B,) int 0-based class ids, needed by the
    per-class head and the class embedding (`uses_category`); an id outside
    [0, num_classes) then gives NaN, not another class's NOCS.
    """
    return self.stages(points, rgb, pixel_index, image, category).nocs

  def stages(self, points, rgb, pixel_index, image, category=None) -> "RotationStages":
    """`__call__` with its intermediate arrays (the equivariance measurements read them)."""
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
    cells, occupied = jax.vmap(project)(points, feats, cell_ids)
    x = cells
    if self.uses_category:
      valid = (category >= 0) & (category < self.num_classes)
      category = jnp.clip(category, 0, self.num_classes - 1)  # in range; NaN marks it below
    if self.class_embed is not None:
      x = x + self.class_embed(category)[:, None, :]
    x = self.encoder(x)
    nocs = self.head_out(jax.nn.gelu(self.head_hidden(x)))  # (B, M, 3 K)
    if self.num_head_classes > 1:
      index = category[:, None, None, None]
      nocs = nocs.reshape(*nocs.shape[:2], self.num_head_classes, 3)
      nocs = jnp.take_along_axis(nocs, index, axis=2)[:, :, 0]
    nocs = safe_normalize(nocs.astype(jnp.float32))
    if self.uses_category:
      # NaN after the normalisation (which would turn it into 0); where() keeps the gradient
      # of valid rows clean.
      nocs = jnp.where(valid[:, None, None], nocs, jnp.nan)
    return RotationStages(feats, cells, occupied, x, nocs)


class RotationStages(NamedTuple):
  """The rotation network's arrays on the way from points to NOCS (`SpherePose.stages`)."""

  point_features: jax.Array  # (B, N, C) fused per-point features
  cells: jax.Array  # (B, M, C) projected cell features, 0 in empty cells (no class embedding)
  occupied: jax.Array  # (B, M) bool
  encoded: jax.Array  # (B, M, C) the encoder's output
  nocs: jax.Array  # (B, M, 3) unit NOCS vectors (NaN rows for an out-of-range class id)


class PoseModel(nnx.Module):
  """The whole estimator: the rotation network and the translation/size network.

  `sphere_jax.models.build.pose_model(config.model, rngs=...)` builds both from a config;
  `rotation` is None in a t/s-only run (`train.stage = 'ts'`).
  """

  def __init__(self, rotation: SpherePose | None, ts: TSNet):
    self.rotation = rotation
    self.ts = ts


def count_params(module: nnx.Module, which=nnx.Param) -> int:
  """Number of parameters (BatchNorm running statistics excluded)."""
  return sum(x.size for x in jax.tree.leaves(nnx.state(module, which)))
