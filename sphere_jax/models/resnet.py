"""A trainable ResNet18 trunk: the paper's "ResNet18" image-feature ablation.

The paper replaces frozen DINOv2 with an end-to-end trained ResNet18 and reports 4.4 points lower
5°2cm. The reference's exact head is unknown, so this is the torchvision ResNet18 layout
(BasicBlocks, 3x3 convolutions without bias, BatchNorm, ReLU; 11,176,512 parameters without the
classifier) with one change made for dense features:

* Output stride 16: layer4 keeps stride 1 and dilates its 3x3 convolutions by 2 (the DeepLab
  "output_stride=16" trunk), so a 224 px crop gives a 14 x 14 x 512 map, the same granularity as
  DINOv2's 16 x 16 patch grid. Features are then upsampled to the crop and gathered per point
  exactly as DINOv2's tokens (`image_features.point_image_features`). No projection: the fusion
  MLP takes the 512 channels.

Random initialisation (torchvision's: He-normal fan-out convolutions, BatchNorm scale 1, offset 0);
no pretrained weights. BatchNorm uses batch statistics in training (`model.train()`) and running
averages in evaluation (`model.eval()`), momentum 0.1 in torch terms.
"""

import jax
from flax import nnx

OUT_CHANNELS = 512
OUTPUT_STRIDE = 16

_conv_init = nnx.initializers.variance_scaling(2.0, "fan_out", "normal")


def _conv(cin, cout, kernel, stride=1, dilation=1, *, dtype, rngs):
  pad = dilation * (kernel // 2)  # torch padding: keeps H / stride
  return nnx.Conv(
    cin,
    cout,
    kernel_size=(kernel, kernel),
    strides=(stride, stride),
    padding=((pad, pad), (pad, pad)),
    kernel_dilation=(dilation, dilation),
    use_bias=False,
    kernel_init=_conv_init,
    dtype=dtype,
    rngs=rngs,
  )


def _bn(channels, *, dtype, rngs):
  return nnx.BatchNorm(channels, momentum=0.9, epsilon=1e-5, dtype=dtype, rngs=rngs)


class BasicBlock(nnx.Module):
  """relu(bn2(conv2(relu(bn1(conv1(x))))) + shortcut(x)); 1x1 conv + BN shortcut on a shape
  change."""

  def __init__(self, cin: int, cout: int, stride: int, dilation: int, *, dtype, rngs: nnx.Rngs):
    self.conv1 = _conv(cin, cout, 3, stride, dilation, dtype=dtype, rngs=rngs)
    self.bn1 = _bn(cout, dtype=dtype, rngs=rngs)
    self.conv2 = _conv(cout, cout, 3, 1, dilation, dtype=dtype, rngs=rngs)
    self.bn2 = _bn(cout, dtype=dtype, rngs=rngs)
    if stride != 1 or cin != cout:
      self.down_conv = _conv(cin, cout, 1, stride, dtype=dtype, rngs=rngs)
      self.down_bn = _bn(cout, dtype=dtype, rngs=rngs)
    else:
      self.down_conv = self.down_bn = None

  def __call__(self, x: jax.Array) -> jax.Array:
    y = jax.nn.relu(self.bn1(self.conv1(x)))
    y = self.bn2(self.conv2(y))
    shortcut = x if self.down_conv is None else self.down_bn(self.down_conv(x))
    return jax.nn.relu(y + shortcut)


class ResNet18(nnx.Module):
  """ResNet18 trunk at output stride 16 (see the module docstring).

  Args:
    dtype: compute dtype (parameters float32).
    rngs: initialisation.
  """

  def __init__(self, *, dtype=None, rngs: nnx.Rngs):
    self.conv1 = _conv(3, 64, 7, 2, dtype=dtype, rngs=rngs)
    self.bn1 = _bn(64, dtype=dtype, rngs=rngs)
    # (channels, stride, dilation) of layer1..layer4, two BasicBlocks each.
    stages = ((64, 1, 1), (128, 2, 1), (256, 2, 1), (OUT_CHANNELS, 1, 2))
    blocks, cin = [], 64
    for cout, stride, dilation in stages:
      blocks.append(BasicBlock(cin, cout, stride, dilation, dtype=dtype, rngs=rngs))
      blocks.append(BasicBlock(cout, cout, 1, dilation, dtype=dtype, rngs=rngs))
      cin = cout
    self.blocks = nnx.List(blocks)

  def __call__(self, images: jax.Array) -> jax.Array:
    """Feature map of normalised images.

    Args:
      images: (B, H, W, 3) float, ImageNet-normalised.

    Returns:
      (B, ceil(H / 16), ceil(W / 16), 512).
    """
    if images.ndim != 4 or images.shape[-1] != 3:
      raise ValueError(f"images must be (B, H, W, 3), got shape {images.shape}")
    x = jax.nn.relu(self.bn1(self.conv1(images)))
    # torch MaxPool2d(3, 2, padding=1) pads with -inf.
    x = nnx.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
    for block in self.blocks:
      x = block(x)
    return x
