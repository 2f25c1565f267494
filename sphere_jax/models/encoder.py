"""The spherical Transformer encoder ("spherical attention", paper §3.3).

The M anchor features F (M, C) interact through L pre-LayerNorm Transformer layers. A learnable
position embedding E (M, C) is added to the queries and keys, not to the values, in every
layer (paper eq. for Q/K/V: Q = (F + E) W^Q, K = (F + E) W^K, V = F W^V), so the anchor identity
steers who attends to whom while the values carry only content. Empty cells enter as zero
features plus E; attention is what fills them.
"""

import jax
import jax.numpy as jnp
from flax import nnx

from sphere_jax.models import attention


class EncoderLayer(nnx.Module):
  """Pre-LN layer: x + MHA(LN(x)) with position embedding on q/k, then x + MLP(LN(x))."""

  def __init__(
    self,
    width: int,
    num_heads: int,
    mlp_ratio: int,
    attention_fn: attention.AttentionFn,
    *,
    dtype=jnp.float32,
    rngs: nnx.Rngs,
  ):
    if width % num_heads:
      raise ValueError(f"width={width} must be divisible by num_heads={num_heads}")
    self.num_heads = num_heads
    self.attention_fn = attention_fn
    dense = lambda i, o: nnx.Linear(i, o, dtype=dtype, rngs=rngs)
    self.norm1 = nnx.LayerNorm(width, dtype=dtype, rngs=rngs)
    self.query = dense(width, width)
    self.key = dense(width, width)
    self.value = dense(width, width)
    self.out = dense(width, width)
    self.norm2 = nnx.LayerNorm(width, dtype=dtype, rngs=rngs)
    self.mlp_in = dense(width, mlp_ratio * width)
    self.mlp_out = dense(mlp_ratio * width, width)

  def __call__(self, x: jax.Array, pos: jax.Array) -> jax.Array:
    """x: (B, M, C), pos: (M, C) -> (B, M, C)."""
    b, m, c = x.shape
    heads = lambda t: t.reshape(b, m, self.num_heads, c // self.num_heads)
    h = self.norm1(x)
    q = heads(self.query(h + pos))
    k = heads(self.key(h + pos))
    v = heads(self.value(h))
    attended = jax.vmap(self.attention_fn)(q, k, v).reshape(b, m, c)
    x = x + self.out(attended)
    return x + self.mlp_out(jax.nn.gelu(self.mlp_in(self.norm2(x))))


class SphericalEncoder(nnx.Module):
  """L encoder layers over the M anchors, a learnable (M, C) position embedding, a final LN."""

  def __init__(
    self,
    num_cells: int,
    width: int,
    num_layers: int,
    num_heads: int,
    mlp_ratio: int,
    *,
    attention_name: str = "softmax",
    attention_chunk: int = 512,
    attention_implementation: str = "",
    dtype=jnp.float32,
    rngs: nnx.Rngs,
  ):
    attention_fn = attention.get(
      attention_name, chunk=attention_chunk, implementation=attention_implementation
    )
    # ViT-style initialisation of the learnable embedding.
    init = jax.nn.initializers.truncated_normal(stddev=0.02)
    self.pos_embed = nnx.Param(init(rngs.params(), (num_cells, width), jnp.float32))
    self.layers = nnx.List(
      [
        EncoderLayer(width, num_heads, mlp_ratio, attention_fn, dtype=dtype, rngs=rngs)
        for _ in range(num_layers)
      ]
    )
    self.norm = nnx.LayerNorm(width, dtype=dtype, rngs=rngs)

  def __call__(self, x: jax.Array) -> jax.Array:
    """x: (B, M, C) anchor features -> (B, M, C)."""
    pos = self.pos_embed[...].astype(x.dtype)
    for layer in self.layers:
      x = layer(x, pos)
    return self.norm(x)
