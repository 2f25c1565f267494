"""The one map from a validated `config.model` section to the model constructors' arguments.

The config package has already validated the section where it was loaded (its strings are
known choices, its tables tuples: `sphere_jax.config.checks`, `files.migrate`), so this module
only translates: config names to keyword arguments, the point-backbone choice to a module,
`fps_skip_origin` to the FPS threshold. A string outside its table here means a config that
skipped validation, and is named as such. The modules (`SpherePose`, `TSNet`, `PointNet2MSG`)
take plain values and check nothing about configs. Parameters are drawn in the order the old
config-taking constructors drew them (image backbone, point backbone, fusion, encoder, heads,
then the t/s net), so a seed gives the same initial weights.
"""

import jax.numpy as jnp
import ml_collections
from flax import nnx

from sphere_jax.geometry import grids, pointops
from sphere_jax.models import image_features
from sphere_jax.models.pointnet2 import PointNet2MSG
from sphere_jax.models.spherepose import PoseModel, SpherePose, grid_for, grid_key
from sphere_jax.models.tsnet import TSNet

_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
# model.point_backbone -> (a PointNet++ module?, its use_xyz); HP-PPF and 'none' have no module.
_POINT_BACKBONES = {
  "colorpointnet2": (True, False),  # RGB in, no xyz in any feature: SO(3)-invariant
  "pointnet2": (True, True),  # the paper's ablation: relative xyz concatenated
  "hp_ppf": (False, False),
  "none": (False, False),
}
_PER_CLASS_HEAD = {"shared": False, "per_class": True}


def grid(m: ml_collections.ConfigDict) -> grids.SphericalGrid:
  """The spherical grid of `config.model` (its anchors are the NOCS targets' A), cached."""
  return grid_for(*grid_key(m))


def _pick(table: dict, m: ml_collections.ConfigDict, key: str):
  """table[m[key]]; a value outside it means the config skipped validation: say so."""
  try:
    return table[m[key]]
  except KeyError:
    raise ValueError(
      f"model.{key}={m[key]!r}: not one of {', '.join(table)}; configs are validated when "
      "loaded (sphere_jax.config.validate)"
    ) from None


def _fps_skip(skip_origin: bool) -> float | None:
  """FPS skips near-origin points: AG-Pose's / DPDN's pointnet2 kernel; None: VI-Net's."""
  return pointops.FPS_SKIP_SQ_NORM if skip_origin else None


def _pointnet_tables(net: ml_collections.ConfigDict) -> dict:
  """A PointNet++ section's level tables and grouping as `PointNet2MSG` keywords."""
  return dict(
    npoints=net.npoints,
    radii=net.radii,
    nsamples=net.nsamples,
    sa_mlps=net.sa_mlps,
    fp_mlps=net.fp_mlps,
    fps_skip_sq_norm=_fps_skip(net.fps_skip_origin),
    grouping=net.grouping,
  )


def point_backbone(m: ml_collections.ConfigDict, *, rngs: nnx.Rngs) -> PointNet2MSG | None:
  """ColorPointNet++ or PointNet++ (`_POINT_BACKBONES`); None for HP-PPF and 'none'."""
  is_module, use_xyz = _pick(_POINT_BACKBONES, m, "point_backbone")
  if not is_module:
    return None
  return PointNet2MSG(3, use_xyz=use_xyz, **_pointnet_tables(m.pointnet2), rngs=rngs)


def rotation_model(m: ml_collections.ConfigDict, *, rngs: nnx.Rngs) -> SpherePose:
  """The rotation network of `config.model` (parameters drawn in the order of its layers)."""
  image_backbone, image_dim = image_features.build_image_backbone(m.image_features, m, rngs=rngs)
  points = point_backbone(m, rngs=rngs)
  q = m.ppf
  ppf_spec = (q.num_points, q.normal_neighbors, q.rings) if m.point_backbone == "hp_ppf" else None
  return SpherePose(
    grid=m.grid,
    nside=m.nside,
    nest=m.nest,
    equirect_shape=m.equirect_shape,
    fibonacci_cells=m.fibonacci_cells,
    max_radius=m.max_radius,
    use_rgb=m.use_rgb,
    use_radius=m.use_radius,
    crop_size=m.crop_size,
    image_backbone=image_backbone,
    image_dim=image_dim,
    point_backbone=points,
    ppf_spec=ppf_spec,
    width=m.width,
    num_layers=m.num_layers,
    num_heads=m.num_heads,
    mlp_ratio=m.mlp_ratio,
    attention=m.attention,
    attention_chunk=m.attention_chunk,
    attention_implementation=m.attention_implementation,
    pos_embed_init=m.pos_embed_init,
    scan_layers=m.scan_layers,
    num_classes=m.num_classes,
    per_class_head=_pick(_PER_CLASS_HEAD, m, "nocs_head"),
    class_embedding=m.class_embedding,
    dtype=_pick(_DTYPES, m, "dtype"),
    rngs=rngs,
  )


def ts_model(m: ml_collections.ConfigDict, *, rngs: nnx.Rngs) -> TSNet:
  """The translation/size network of `config.model` (`model.tsnet`, metric units)."""
  t = m.tsnet
  return TSNet(
    m.num_classes,
    radii=t.radii,
    dropout=t.dropout,
    npoints=t.npoints,
    nsamples=t.nsamples,
    sa_mlps=t.sa_mlps,
    fp_mlps=t.fp_mlps,
    head_mlp=t.head_mlp,
    fps_skip_origin=t.fps_skip_origin,
    grouping=t.grouping,
    rngs=rngs,
  )


def pose_model(
  m: ml_collections.ConfigDict, *, rngs: nnx.Rngs, pretrained: bool = True, rotation: bool = True
) -> PoseModel:
  """The whole estimator of `config.model`, freshly initialised.

  pretrained=False skips reading `model.dinov2.checkpoint` (the ViT is randomly initialised):
  for a model whose every weight, the frozen DINOv2 included, is then restored from a training
  checkpoint, so a copied workdir needs no .pth. rotation=False builds the t/s network alone
  (`PoseModel.rotation` is None: a `train.stage = 'ts'` run); its weights are not those the
  same seed gives the t/s network of a whole model (the rotation network draws first).
  """
  if not pretrained and m.image_features == "dinov2" and m.dinov2.checkpoint:
    m = m.copy_and_resolve_references()
    m.dinov2.checkpoint = ""
  rotation_net = rotation_model(m, rngs=rngs) if rotation else None
  return PoseModel(rotation_net, ts_model(m, rngs=rngs))
