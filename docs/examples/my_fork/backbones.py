"""A new image backbone in one file: one strided convolution over 8 x 8 pixel patches."""

import jax
from flax import nnx

from sphere_jax.models import image_features

WIDTH = 32  # D: the token width the fusion layer receives


class PatchConv(nnx.Module):
  """uint8 crops (B, S, S, 3) -> tokens (B, S / 8, S / 8, WIDTH)."""

  def __init__(self, *, rngs: nnx.Rngs):
    self.conv = nnx.Conv(3, WIDTH, kernel_size=(8, 8), strides=(8, 8), rngs=rngs)

  def __call__(self, image):
    return jax.nn.gelu(self.conv(image_features.normalize_image(image)))


@image_features.register_image_backbone("patch_conv")
def build_patch_conv(model_cfg, *, rngs):
  return PatchConv(rngs=rngs), WIDTH
