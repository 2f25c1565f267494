"""DINOv2 ViT (facebookresearch/dinov2 `DinoVisionTransformer`) as a frozen feature extractor.

The torch-hub `dinov2_vits14` is `vit_small(patch_size=14, img_size=518, init_values=1.0,
block_chunks=0)`: 384 wide, 12 blocks of 6 heads, LayerScale, no register tokens, 22,056,576
parameters. SpherePose (like AG-Pose) reads `forward_features(x)['x_prenorm'][:, 1:]`: the patch
tokens after the last block and BEFORE the final LayerNorm (AG-Pose `model/Net.py`). So `norm`
exists (it is in the checkpoint and the parameter count) but is never applied.

Frozen: the output goes through `jax.lax.stop_gradient`, so no gradient reaches these parameters.
That alone does not keep an optimizer's weight decay or moment updates off them: training must
also leave every parameter whose module path contains 'dinov2' out of the optimizer (see
`image_features.TRAINABLE`).

Position embeddings are learned on the 37x37 grid of 518 px inputs. For other grids the official
code interpolates them with torch's `F.interpolate(mode='bicubic', scale_factor=(g + 0.1) / 37,
align_corners=False, antialias=False)` (the 0.1 is a historical float-safety offset that also
shifts the sampling positions). `bicubic_matrix` reproduces that kernel exactly as two small
constant matrices; timm and transformers interpolate differently and are not the reference.
"""

import functools
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from sphere_jax.models import dinov2_weights

LAYERNORM_EPS = 1e-6  # official norm_layer = partial(nn.LayerNorm, eps=1e-6)
BICUBIC_A = -0.75  # torch's cubic convolution constant
POS_INTERP_OFFSET = 0.1  # official interpolate_offset


def _cubic_coefficients(t: float) -> tuple[float, float, float, float]:
  """Weights of the taps at floor(x) - 1 .. floor(x) + 2 for fraction t (torch, A = -0.75)."""

  def near(x):  # |x| <= 1
    return ((BICUBIC_A + 2) * x - (BICUBIC_A + 3)) * x * x + 1

  def far(x):  # 1 < |x| < 2
    return ((BICUBIC_A * x - 5 * BICUBIC_A) * x + 8 * BICUBIC_A) * x - 4 * BICUBIC_A

  return far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)


@functools.cache
def bicubic_matrix(in_size: int, scale_factor: float) -> np.ndarray:
  """torch's 1-D bicubic resampling (align_corners=False, no antialias) as a matrix.

  Mirrors aten's upsample_bicubic2d: out_size = floor(in_size * scale_factor); source coordinate
  x = (i + 0.5) / scale_factor - 0.5 (the given scale factor, not in/out, maps coordinates);
  base index min(floor(x), in - 1), fraction clamped to [0, 1]; taps outside the input clamp to
  the border (replicate padding).

  Args:
    in_size: input length.
    scale_factor: the `scale_factor` passed to F.interpolate for this axis.

  Returns:
    (out_size, in_size) float64 W, so that resampled = W @ x along this axis. Read-only (cached).
  """
  out_size = math.floor(in_size * scale_factor)
  w = np.zeros((out_size, in_size))
  for i in range(out_size):
    x = (i + 0.5) / scale_factor - 0.5
    base = min(math.floor(x), in_size - 1)
    t = min(max(x - base, 0.0), 1.0)
    for k, c in enumerate(_cubic_coefficients(t)):
      w[i, min(max(base - 1 + k, 0), in_size - 1)] += c
  w.flags.writeable = False
  return w


class LayerScale(nnx.Module):
  """Per-channel residual scale (official `LayerScale`, parameter `gamma`)."""

  def __init__(self, dim: int, init_values: float):
    self.gamma = nnx.Param(jnp.full((dim,), init_values, jnp.float32))

  def __call__(self, x: jax.Array) -> jax.Array:
    return x * self.gamma[...].astype(x.dtype)


class Attention(nnx.Module):
  """Multi-head self-attention with a fused qkv projection (official `Attention`)."""

  def __init__(self, dim: int, num_heads: int, *, dtype, rngs: nnx.Rngs):
    if dim % num_heads:
      raise ValueError(f"embed_dim {dim} is not divisible by num_heads {num_heads}")
    self.num_heads = num_heads
    init = nnx.initializers.truncated_normal(0.02)
    self.qkv = nnx.Linear(dim, 3 * dim, kernel_init=init, dtype=dtype, rngs=rngs)
    self.proj = nnx.Linear(dim, dim, kernel_init=init, dtype=dtype, rngs=rngs)

  def __call__(self, x: jax.Array) -> jax.Array:
    b, t, d = x.shape
    # The fused output is ordered (q | k | v) x heads x head_dim, as torch's reshape(B,N,3,H,hd).
    qkv = self.qkv(x).reshape(b, t, 3, self.num_heads, d // self.num_heads)
    q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
    out = jax.nn.dot_product_attention(q, k, v)  # softmax(q k^T / sqrt(head_dim)) v
    return self.proj(out.reshape(b, t, d))


class Mlp(nnx.Module):
  """fc1 -> exact (erf) GELU, as torch nn.GELU() -> fc2."""

  def __init__(self, dim: int, hidden: int, *, dtype, rngs: nnx.Rngs):
    init = nnx.initializers.truncated_normal(0.02)
    self.fc1 = nnx.Linear(dim, hidden, kernel_init=init, dtype=dtype, rngs=rngs)
    self.fc2 = nnx.Linear(hidden, dim, kernel_init=init, dtype=dtype, rngs=rngs)

  def __call__(self, x: jax.Array) -> jax.Array:
    return self.fc2(jax.nn.gelu(self.fc1(x), approximate=False))


def _layer_norm(dim: int, dtype, rngs: nnx.Rngs) -> nnx.LayerNorm:
  # Two-pass variance: x_prenorm tokens can have large means, where E[x^2] - E[x]^2 cancels.
  return nnx.LayerNorm(dim, epsilon=LAYERNORM_EPS, use_fast_variance=False, dtype=dtype, rngs=rngs)


class Block(nnx.Module):
  """Pre-norm transformer block: x + ls1(attn(norm1(x))), then x + ls2(mlp(norm2(x)))."""

  def __init__(self, dim, num_heads, mlp_ratio, init_values, *, dtype, rngs: nnx.Rngs):
    self.norm1 = _layer_norm(dim, dtype, rngs)
    self.attn = Attention(dim, num_heads, dtype=dtype, rngs=rngs)
    self.ls1 = LayerScale(dim, init_values)
    self.norm2 = _layer_norm(dim, dtype, rngs)
    self.mlp = Mlp(dim, int(dim * mlp_ratio), dtype=dtype, rngs=rngs)
    self.ls2 = LayerScale(dim, init_values)

  def __call__(self, x: jax.Array) -> jax.Array:
    x = x + self.ls1(self.attn(self.norm1(x)))
    return x + self.ls2(self.mlp(self.norm2(x)))


class DinoV2(nnx.Module):
  """The DINOv2 ViT; defaults are ViT-S/14 (torch-hub `dinov2_vits14`).

  Args:
    embed_dim, depth, num_heads, patch_size, mlp_ratio: the ViT's shape.
    pos_grid: side of the learned position-embedding grid (518 / 14 = 37 for the checkpoints).
    layerscale: LayerScale init value (the checkpoint overwrites it).
    dtype: compute dtype; parameters stay float32 and the position-embedding interpolation runs
      in float32, as the official code.
    scan: run the blocks as one `jax.lax.scan` over their weights, stacked at call time, so XLA
      compiles one block instead of `depth`; the parameters stay one module per block
      (`blocks[i]`, the layout the checkpoint import maps onto). The same function either way.
      Off by default: on XLA:CPU (jax 0.12.1) the ViT-S/14 forward compiled in 1.6-1.9 s
      scanned against 1.7-2.0 s unrolled, no gain worth the per-call weight copy.
    rngs: initialisation (random init is for tests and synthetic runs; load real weights with
      `load_pretrained`).
  """

  def __init__(
    self,
    *,
    embed_dim: int = 384,
    depth: int = 12,
    num_heads: int = 6,
    patch_size: int = 14,
    mlp_ratio: float = 4,
    pos_grid: int = 37,
    layerscale: float = 1.0,
    dtype=jnp.float32,
    scan: bool = False,
    rngs: nnx.Rngs,
  ):
    self.patch_size = patch_size
    self.scan = scan
    self.pos_grid = pos_grid
    self.dtype = dtype
    self.patch_embed = nnx.Conv(
      3,
      embed_dim,
      kernel_size=(patch_size, patch_size),
      strides=(patch_size, patch_size),
      padding="VALID",
      dtype=dtype,
      rngs=rngs,
    )
    self.cls_token = nnx.Param(1e-6 * jax.random.normal(rngs.params(), (1, 1, embed_dim)))
    self.pos_embed = nnx.Param(
      nnx.initializers.truncated_normal(0.02)(rngs.params(), (1, 1 + pos_grid**2, embed_dim))
    )
    self.mask_token = nnx.Param(jnp.zeros((1, embed_dim)))  # only used for iBOT masking
    self.blocks = nnx.List(
      [
        Block(embed_dim, num_heads, mlp_ratio, layerscale, dtype=dtype, rngs=rngs)
        for _ in range(depth)
      ]
    )
    self.norm = _layer_norm(embed_dim, dtype, rngs)  # in the checkpoint; not applied (x_prenorm)

  def interpolated_pos_embed(self, grid_h: int, grid_w: int) -> jax.Array:
    """Patch position embeddings for a grid_h x grid_w token grid: (grid_h, grid_w, D) float32.

    As the official `interpolate_pos_encoding`: unchanged when the grid is the learned square
    grid, else bicubic with scale factor (g + 0.1) / pos_grid per axis.
    """
    g = self.pos_grid
    patch = self.pos_embed[...][0, 1:].astype(jnp.float32).reshape(g, g, -1)
    if grid_h == grid_w == g:
      return patch
    rows = bicubic_matrix(g, (grid_h + POS_INTERP_OFFSET) / g)
    cols = bicubic_matrix(g, (grid_w + POS_INTERP_OFFSET) / g)
    if rows.shape[0] != grid_h or cols.shape[0] != grid_w:  # the official code asserts this too
      raise ValueError(f"bicubic resampling of the {g}x{g} grid gave {rows.shape[0]} rows")
    rows, cols = jnp.asarray(rows, jnp.float32), jnp.asarray(cols, jnp.float32)
    hp = jax.lax.Precision.HIGHEST  # a constant-sized resample; keep full float32 on GPUs
    out = jnp.einsum("ij,jkd->ikd", rows, patch, precision=hp)
    return jnp.einsum("lk,ikd->ild", cols, out, precision=hp)

  def __call__(self, images: jax.Array) -> jax.Array:
    """Patch tokens of the last block before the final LayerNorm (`x_prenorm`, CLS dropped).

    Args:
      images: (B, H, W, 3) float, already ImageNet-normalised (`image_features.normalize_image`);
        H and W multiples of the patch size (224 -> a 16 x 16 grid).

    Returns:
      (B, H / patch, W / patch, D) in the compute dtype, gradient-stopped (frozen backbone).
    """
    if images.ndim != 4 or images.shape[-1] != 3:
      raise ValueError(f"images must be (B, H, W, 3), got shape {images.shape}")
    if not jnp.issubdtype(images.dtype, jnp.floating):
      raise ValueError(
        f"images must be ImageNet-normalised floats, got {images.dtype}; use normalize_image"
      )
    b, h, w, _ = images.shape
    p = self.patch_size
    if h % p or w % p:
      raise ValueError(f"image size {h}x{w} is not a multiple of the patch size {p}")
    gh, gw = h // p, w // p
    x = self.patch_embed(images.astype(self.dtype))  # (B, gh, gw, D)
    d = x.shape[-1]
    pos = self.interpolated_pos_embed(gh, gw).reshape(gh * gw, d)
    cls = self.cls_token[...][0] + self.pos_embed[...][0, :1]
    x = x.reshape(b, gh * gw, d) + pos.astype(x.dtype)
    x = jnp.concatenate([jnp.broadcast_to(cls.astype(x.dtype), (b, 1, d)), x], axis=1)
    x = self._blocks(x)
    return jax.lax.stop_gradient(x[:, 1:].reshape(b, gh, gw, d))

  def _blocks(self, x: jax.Array) -> jax.Array:
    """All blocks on (B, T, D) tokens."""
    if not self.scan or len(self.blocks) < 2:
      for block in self.blocks:
        x = block(x)
      return x
    # Stacking copies the block weights once per call (85 MB for ViT-S/14, frozen), a small
    # price for compiling one block body instead of twelve.
    graphdef, _ = nnx.split(self.blocks[0])
    stacked = jax.tree.map(lambda *w: jnp.stack(w), *(nnx.state(blk) for blk in self.blocks))

    def body(h, block_state):
      return nnx.merge(graphdef, block_state)(h), None

    x, _ = jax.lax.scan(body, x, stacked)
    return x


def load_pretrained(model: DinoV2, path: str | os.PathLike) -> None:
  """Loads official torch-hub (.pth) or Hugging Face (.safetensors) weights into `model`.

  Every parameter is replaced, so `model` may be abstract (`nnx.eval_shape(lambda:
  DinoV2(...))`), which skips the random initialisation of 22M parameters.

  Args:
    model: a DinoV2 whose shape (depth, width, position grid) matches the checkpoint.
    path: `dinov2_vits14_pretrain.pth` or `facebook/dinov2-small` `model.safetensors`.

  Raises:
    dinov2_weights.CheckpointError: naming the file and every missing, unexpected or
      mis-shaped parameter (with its official checkpoint key).
  """
  path = os.fspath(path)
  weights = dinov2_weights.load_dinov2_weights(path)
  state = nnx.state(model, nnx.Param)
  expected = {p: v.shape for p, v in nnx.to_flat_state(state)}

  def name(p):
    return f"'{dinov2_weights.official_key(p)}' ({'/'.join(map(str, p))})"

  problems = [f"missing {name(p)}" for p in expected if p not in weights]
  problems += [f"unexpected {name(p)}" for p in weights if p not in expected]
  problems += [
    f"mis-shaped {name(p)}: checkpoint {weights[p].shape} (in our layout), model {shape}"
    for p, shape in expected.items()
    if p in weights and weights[p].shape != tuple(shape)
  ]
  if problems:
    raise dinov2_weights.CheckpointError(
      f"{path} does not fit DinoV2(depth={len(model.blocks)}, "
      f"embed_dim={model.norm.scale.shape[0]}, pos_grid={model.pos_grid}): " + "; ".join(problems)
    )
  nnx.update(model, nnx.from_flat_state({p: jnp.asarray(a) for p, a in weights.items()}))
