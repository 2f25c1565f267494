"""The spherical Transformer encoder ("spherical attention", paper §3.3).

The M anchor features F (M, C) interact through L pre-LayerNorm Transformer layers. A learnable
position embedding E (M, C) is added to the queries and keys, not to the values, in every
layer (paper eq. for Q/K/V: Q = (F + E) W^Q, K = (F + E) W^K, V = F W^V), so the anchor identity
steers who attends to whom while the values carry only content. Empty cells enter as zero
features plus E; attention is what fills them.

The L layers have identical shapes, so with `scan=True` (config `model.scan_layers`) their
parameters are stored stacked along a leading layer axis (one `EncoderLayer` created under
`nnx.vmap`) and applied with `jax.lax.scan`: XLA compiles one layer body instead of L copies, and
the optimizer sees 1/L as many leaves. On XLA:CPU that did not shorten the compile, and the
scan's backward copies the stacked residuals (more temp memory; docs/performance.md, "Measured
choices inside the code"). `scan=False` keeps one module per layer (`layers[i]`), the
layout of checkpoints written before the switch existed; `stack_layer_states` converts one into
the other. Both compute the same function of the same weights.
"""

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from sphere_jax.models import attention

POS_EMBED_INITS = ("trunc_normal", "anchor_fourier")


def anchor_fourier_embedding(key: jax.Array, anchors: np.ndarray, width: int) -> jax.Array:
  """Random Fourier features of the anchor directions, (M, 3) -> (M, C), unit variance.

  E_m = sqrt(2) [sin(W a_m + b), cos(W a_m + b)], W (C/2, 3) with rows of random direction and
  norms spread over 1..8 rad per unit chord, so that E_m . E_k is a sum of smooth kernels of
  the anchors' distance at several scales (Rahimi & Recht 2007). Used only to initialise the
  learnable embedding: neighbouring anchors start with similar embeddings, so what attention
  learns for one cell carries over to its neighbours instead of being learnt M times.
  """
  if width % 2:
    raise ValueError(f"anchor_fourier position embedding needs an even width, got {width}")
  k_dir, k_norm, k_phase = jax.random.split(key, 3)
  half = width // 2
  direction = jax.random.normal(k_dir, (half, 3))
  direction /= jnp.linalg.norm(direction, axis=-1, keepdims=True)
  norm = jnp.exp(jax.random.uniform(k_norm, (half, 1), minval=0.0, maxval=jnp.log(8.0)))
  phase = jax.random.uniform(k_phase, (half,), maxval=2 * jnp.pi)
  angle = jnp.asarray(anchors, jnp.float32) @ (direction * norm).T + phase  # (M, C/2)
  # A sinusoid of uniform phase has variance 1/2: sqrt(2) x gives each channel unit variance,
  # the scale of the LayerNormed features it is added to.
  return jnp.sqrt(2.0) * jnp.concatenate([jnp.sin(angle), jnp.cos(angle)], axis=-1)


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
    pos_embed_init: str = "trunc_normal",
    anchors: np.ndarray | None = None,
    dtype=jnp.float32,
    scan: bool = False,
    rngs: nnx.Rngs,
  ):
    """Builds the encoder.

    pos_embed_init: 'trunc_normal' (ViT-style, std 0.02: the embedding starts blind to the
      grid) or 'anchor_fourier' (`anchor_fourier_embedding` of `anchors`, (M, 3)); either way
      the (M, C) embedding is a free parameter afterwards.
    scan: store the layers stacked and run them with `jax.lax.scan` (compiled once), else
      unrolled as `layers[0..L-1]`. The model builder passes `config.model.scan_layers`.
    """
    attention_fn = attention.get(
      attention_name, chunk=attention_chunk, implementation=attention_implementation
    )
    if pos_embed_init == "trunc_normal":
      init = jax.nn.initializers.truncated_normal(stddev=0.02)
      pos = init(rngs.params(), (num_cells, width), jnp.float32)
    elif pos_embed_init == "anchor_fourier":
      if anchors is None or np.shape(anchors) != (num_cells, 3):
        raise ValueError(
          f"pos_embed_init='anchor_fourier' needs anchors of shape ({num_cells}, 3), got "
          f"{None if anchors is None else np.shape(anchors)}"
        )
      pos = anchor_fourier_embedding(rngs.params(), anchors, width)
    else:
      raise ValueError(
        f"pos_embed_init={pos_embed_init!r}: choose one of {', '.join(POS_EMBED_INITS)}"
      )
    self.pos_embed = nnx.Param(pos)

    def make_layer(layer_rngs: nnx.Rngs) -> EncoderLayer:
      return EncoderLayer(width, num_heads, mlp_ratio, attention_fn, dtype=dtype, rngs=layer_rngs)

    self.scan = bool(scan) and num_layers > 0  # lax.scan needs at least one layer
    self.num_layers = num_layers
    if self.scan:
      # One layer created per split key under vmap: every parameter gets a leading (L,) axis.
      stacked = nnx.split_rngs(splits=num_layers)(nnx.vmap(make_layer, in_axes=0, out_axes=0))
      self.layers = stacked(rngs)
    else:
      self.layers = nnx.List([make_layer(rngs) for _ in range(num_layers)])
    self.norm = nnx.LayerNorm(width, dtype=dtype, rngs=rngs)

  def __call__(self, x: jax.Array) -> jax.Array:
    """x: (B, M, C) anchor features -> (B, M, C)."""
    pos = self.pos_embed[...].astype(x.dtype)
    if self.scan:
      # The layers hold no mutable state (no BatchNorm, no dropout), so nothing is written back.
      graphdef, stacked = nnx.split(self.layers)

      def body(h, layer_state):
        return nnx.merge(graphdef, layer_state)(h, pos), None

      x, _ = jax.lax.scan(body, x, stacked)
    else:
      for layer in self.layers:
        x = layer(x, pos)
    return self.norm(x)


def stack_layer_states(layers: nnx.List) -> nnx.State:
  """The state of unrolled layers (`scan=False`) in the stacked layout of `scan=True`.

  Args:
    layers: `SphericalEncoder(scan=False).layers`, L modules of equal shapes.

  Returns:
    One layer's state tree with every leaf stacked to (L, ...), for `nnx.update` on
    `SphericalEncoder(scan=True).layers`.
  """
  states = [nnx.state(layer) for layer in layers]
  return jax.tree.map(lambda *leaves: jnp.stack(leaves), *states)
