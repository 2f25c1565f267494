"""The image-feature path: crop -> backbone tokens -> one feature per point.

Following AG-Pose (`model/Net.py`, `provider/nocs_dataset.py`): the 224 x 224 crop is
ImageNet-normalised, the backbone gives a coarse token map (DINOv2 ViT-S/14: 16 x 16 x 384
`x_prenorm` tokens), the map is bilinearly upsampled to the crop (torch F.interpolate,
align_corners=False) and gathered at each point's remapped pixel. `point_image_features`
computes that gather directly from the 4 tokens around each pixel: the same numbers without
materialising a 224 x 224 x 384 map.

Backbones (config `model.image_features`): 'dinov2' (frozen, `dinov2.DinoV2` under the attribute
`dinov2`), 'resnet18' (trainable, the paper's ablation) and 'none'. Each backbone module maps
uint8 crops (B, S, S, 3) to tokens (B, h, w, D).
"""

import os

import jax
import jax.numpy as jnp
import ml_collections
from flax import nnx

from sphere_jax.models import dinov2, resnet
from sphere_jax.registry import Registry

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
BACKBONES = ("dinov2", "resnet18", "none")
# name -> build(model_cfg, *, rngs) -> (module, D): the built-ins (`BACKBONES`, registered
# below) first, then those research forks add with `register_image_backbone`.
_BUILDERS: Registry = Registry(
  "image backbone", field="model.image_features", decorator="image_features.register_image_backbone"
)

# The optimizer's parameter filter: everything except the frozen DINOv2. stop_gradient already
# zeroes its gradients, but Adam/weight decay must not touch those weights at all.
TRAINABLE = nnx.All(nnx.Param, nnx.Not(nnx.PathContains("dinov2")))


def normalize_image(image: jax.Array) -> jax.Array:
  """ImageNet normalisation of uint8 RGB, as torchvision ToTensor + Normalize.

  Args:
    image: (..., 3) uint8 RGB.

  Returns:
    (..., 3) float32 (x / 255 - mean) / std.
  """
  if image.dtype != jnp.uint8 or image.shape[-1] != 3:
    raise ValueError(f"image must be (..., 3) uint8 RGB, got {image.dtype} {image.shape}")
  mean = jnp.asarray(IMAGENET_MEAN, jnp.float32)
  std = jnp.asarray(IMAGENET_STD, jnp.float32)
  return (image.astype(jnp.float32) / 255.0 - mean) / std


def _source_taps(dst: jax.Array, in_size: int, out_size: int):
  """torch bilinear (align_corners=False) taps along one axis: (i0, i1, w0, w1) for each dst."""
  # aten: src = max(scale * (dst + 0.5) - 0.5, 0) with scale = in / out (float32); i1 stays at
  # i0 on the last row, which is border clamping.
  src = jnp.maximum((dst.astype(jnp.float32) + 0.5) * jnp.float32(in_size / out_size) - 0.5, 0.0)
  i0 = jnp.minimum(jnp.floor(src).astype(jnp.int32), in_size - 1)
  i1 = jnp.minimum(i0 + 1, in_size - 1)
  w1 = src - i0.astype(jnp.float32)
  return i0, i1, 1.0 - w1, w1


def point_image_features(tokens: jax.Array, pixel_index: jax.Array, crop_size: int = 224):
  """Token features at points, as bilinear upsampling to the crop followed by a gather.

  Equivalent to `F.interpolate(tokens, size=(crop_size, crop_size), mode='bilinear',
  align_corners=False)` then taking pixel `pixel_index` of the flat crop_size x crop_size map, but
  samples only the 4 neighbouring tokens of each point.

  Args:
    tokens: (h, w, D) one example's token map.
    pixel_index: (N,) int, row * crop_size + col in the crop (AG-Pose's remapped `choose`). The
      data pipeline guarantees 0 <= index < crop_size**2; out-of-range indices are clamped by
      the gather, not reported (this runs under jit).
    crop_size: side of the square crop the tokens cover (static).

  Returns:
    (N, D) in the tokens' dtype. Differentiable with respect to `tokens`.
  """
  if tokens.ndim != 3:
    raise ValueError(f"tokens must be (h, w, D) for one example, got shape {tokens.shape}")
  if pixel_index.ndim != 1:
    raise ValueError(f"pixel_index must be (N,), got shape {pixel_index.shape}")
  h, w, _ = tokens.shape
  row, col = pixel_index // crop_size, pixel_index % crop_size
  r0, r1, wr0, wr1 = _source_taps(row, h, crop_size)
  c0, c1, wc0, wc1 = _source_taps(col, w, crop_size)

  def tap(r, c):
    return tokens[r, c].astype(jnp.float32)

  # aten's order: h0lambda * (w0lambda * x00 + w1lambda * x01) + h1lambda * (...).
  wc0, wc1 = wc0[:, None], wc1[:, None]
  top = wc0 * tap(r0, c0) + wc1 * tap(r0, c1)
  bottom = wc0 * tap(r1, c0) + wc1 * tap(r1, c1)
  return (wr0[:, None] * top + wr1[:, None] * bottom).astype(tokens.dtype)


class FrozenDinoV2(nnx.Module):
  """uint8 crops -> frozen DINOv2 x_prenorm patch tokens (B, S/14, S/14, D)."""

  def __init__(self, *, embed_dim: int, depth: int, num_heads: int, dtype, rngs: nnx.Rngs):
    # The attribute name is the optimizer filter's key (TRAINABLE); keep it 'dinov2'.
    self.dinov2 = dinov2.DinoV2(
      embed_dim=embed_dim, depth=depth, num_heads=num_heads, dtype=dtype, rngs=rngs
    )

  def __call__(self, images: jax.Array) -> jax.Array:
    return self.dinov2(normalize_image(images))


class ResNet18Backbone(nnx.Module):
  """uint8 crops -> trainable ResNet18 features (B, S/16, S/16, 512)."""

  def __init__(self, *, dtype, rngs: nnx.Rngs):
    self.resnet = resnet.ResNet18(dtype=dtype, rngs=rngs)

  def __call__(self, images: jax.Array) -> jax.Array:
    return self.resnet(normalize_image(images))


class PretrainedWeightsError(ValueError):
  """A config would train with random DINOv2 weights without saying so."""


OFFICIAL_DINOV2_FILES = (
  "dinov2_vits14_pretrain.pth (the official DINOv2 torch-hub release, "
  "https://dl.fbaipublicfiles.com/dinov2/dinov2_vits14/dinov2_vits14_pretrain.pth)",
  "model.safetensors of Hugging Face facebook/dinov2-small",
)


def require_pretrained(config: ml_collections.ConfigDict) -> None:
  """Refuses a training config that would use a randomly initialised DINOv2.

  The paper's image features are the frozen *pretrained* DINOv2 (§3.1, §4.1); a ViT left at its
  random initialisation trains without error and silently gives another method. Training
  calls this before anything else (data preparation included).

  Raises:
    PretrainedWeightsError: `model.image_features` is 'dinov2', `model.dinov2.checkpoint` is
      empty and `model.dinov2.allow_random` is not set; the message names the flag and the two
      official files it takes.
    FileNotFoundError: the checkpoint path does not exist.
  """
  m = config.model
  if m.image_features != "dinov2":
    return
  path = m.dinov2.checkpoint
  if path:
    if not os.path.isfile(path):
      raise FileNotFoundError(f"--config.model.dinov2.checkpoint={path!r}: no such file")
    return
  if m.dinov2.get("allow_random", False):
    return
  raise PretrainedWeightsError(
    "model.image_features='dinov2' needs the pretrained weights: pass "
    "--config.model.dinov2.checkpoint=PATH to one of "
    + " or ".join(OFFICIAL_DINOV2_FILES)
    + ". To train with random ViT weights on purpose (tests, benchmarks), set "
    "--config.model.dinov2.allow_random=True."
  )


def register_image_backbone(name: str):
  """Decorator: makes `build(model_cfg, *, rngs) -> (module, D)` the `model.image_features = name`.

  The module maps uint8 crops (B, S, S, 3) to tokens (B, h, w, D), as the built-in ones; its
  parameters are trained unless its attribute path contains 'dinov2' (`TRAINABLE`). A taken
  name (built-in or registered) is a ValueError.
  """
  return _BUILDERS.register(name)


def backbone_names() -> tuple[str, ...]:
  """The built-in backbone names, then the registered ones."""
  return _BUILDERS.names()


@register_image_backbone("dinov2")
def _build_dinov2(model_cfg: ml_collections.ConfigDict, *, rngs: nnx.Rngs):
  cfg, dtype = model_cfg.dinov2, jnp.dtype(model_cfg.get("dtype", "float32"))

  def make(rngs):
    return FrozenDinoV2(
      embed_dim=cfg.embed_dim, depth=cfg.depth, num_heads=cfg.num_heads, dtype=dtype, rngs=rngs
    )

  if not cfg.checkpoint:
    return make(rngs), cfg.embed_dim
  # Every weight comes from the file: build abstractly, skipping the random init.
  module = nnx.eval_shape(lambda: make(nnx.Rngs(0)))
  dinov2.load_pretrained(module.dinov2, cfg.checkpoint)
  return module, cfg.embed_dim


@register_image_backbone("resnet18")
def _build_resnet18(model_cfg: ml_collections.ConfigDict, *, rngs: nnx.Rngs):
  dtype = jnp.dtype(model_cfg.get("dtype", "float32"))
  return ResNet18Backbone(dtype=dtype, rngs=rngs), resnet.OUT_CHANNELS


@register_image_backbone("none")
def _build_none(model_cfg: ml_collections.ConfigDict, *, rngs: nnx.Rngs):
  del model_cfg, rngs
  return None, 0


def build_image_backbone(
  name: str, model_cfg: ml_collections.ConfigDict, *, rngs: nnx.Rngs
) -> tuple[nnx.Module | None, int]:
  """The image backbone named by `model.image_features`, and its token width.

  Args:
    name: 'dinov2' | 'resnet18' | 'none', or a name added with `register_image_backbone`.
    model_cfg: the `model` config (reads `dtype` and `dinov2.{checkpoint, depth, embed_dim,
      num_heads}`). An empty `dinov2.checkpoint` means random init (training refuses that
      unless `dinov2.allow_random`: `require_pretrained`).
    rngs: initialisation.

  Returns:
    (module, D): module maps uint8 (B, S, S, 3) to (B, h, w, D); (None, 0) for 'none'.

  Raises:
    ValueError: for an unknown name, listing the choices.
    dinov2_weights.CheckpointError: if the checkpoint does not fit the configured shape.
  """
  return _BUILDERS.get(name)(model_cfg, rngs=rngs)
